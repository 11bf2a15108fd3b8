//! The Hopfield MONE conditions: the firing-rate ones of the same W (a theorem of this crate).
//!
//! For invertible W, h_cts_mone (resp. h_disc_mone) holds for W with (W^-T P W^-1, Q) at
//! rate c (factor rho) iff fr_cts_mone (fr_disc_mone) holds for W with (P, Q) at the same
//! rate. So the two have the same sharpest rate, and one search gives both.
//!
//! *Proof.* The networks are conjugate: if y solves the firing-rate network of W
//! (y' = -y + Psi(W y + b), resp. y+ = Psi(W y + b)), then x = W y + b solves the Hopfield
//! network of the same W (x' = -x + W Psi(x) + b, resp. x+ = W Psi(x) + b), and the LMIs
//! follow the change of variables dx = W dy. In both, the multiplier acts on the same
//! dphi = Psi(W y + b) - Psi(W y' + b) = Psi(x) - Psi(x') with the same sector term
//! dphi^T Q (W dy - dphi) = dphi^T Q (dx - dphi). With T = diag(W, I) and P~ = W^-T P W^-1
//! (so W^T P~ W = P), the congruence of the Hopfield matrices of [`lmi`] is
//!
//! ```text
//! continuous: T^T [[lambda P~, -P~ W - Q], [-W^T P~ - Q, 2 Q]] T
//!               = [[lambda P, -P - W^T Q], [-P - Q W, 2 Q]]          (fr_cts_mone),
//! discrete:   T^T [[lambda P~, -Q], [-Q, 2 Q - W^T P~ W]] T
//!               = [[lambda P, -W^T Q], [-Q W, 2 Q - P]]              (fr_disc_mone),
//! ```
//!
//! and T is invertible, so one is positive definite iff the other is (Sylvester's law of
//! inertia), at every lambda. (Before this map the empirical observation was that the
//! firing-rate rates of W and W^T agree; with the duality below it is now a corollary.)
//!
//! [`search_conditions`](super::search_conditions) therefore searches the firing-rate condition of W once and maps its
//! certificate, re-checked exactly on the Hopfield LMI of W. For a W that is singular or too
//! ill-conditioned for the map to survive rounding, it falls back to duality:
//!
//! h_cts_mone for W holds with (P, Q) at rate c iff fr_cts_mone holds for W^T with
//! (P^-1, Q^-1) at the same c, and h_disc_mone for W with (P, Q) at factor rho iff
//! fr_disc_mone holds for W^T with (rho^-2 P^-1, Q^-1):
//!
//! ```text
//! continuous: congruence of fr_cts_mone(W^T; P, Q) = [[lambda P, -P - W Q], [-P - Q W^T, 2 Q]]
//!             with diag(P^-1, Q^-1) is [[lambda P^-1, -Q^-1 - P^-1 W], [., 2 Q^-1]],
//!             which is h_cts_mone(W; P^-1, Q^-1) = [[lambda P~, -P~ W - Q~], [., 2 Q~]].
//! discrete:   h_disc_mone(W; P~, Q~) = [[rho^2 P~, -Q~], [-Q~, 2 Q~ - W^T P~ W]] with
//!             P~ = rho^-2 P^-1, Q~ = Q^-1 has the Schur complement (of P^-1 > 0)
//!             2 Q^-1 - rho^-2 W^T P^-1 W - Q^-1 P Q^-1, congruent (with Q) to
//!             2 Q - P - rho^-2 Q W^T P^-1 W Q: the Schur complement (of rho^2 P > 0) of
//!             fr_disc_mone(W^T; P, Q) = [[rho^2 P, -W Q], [-Q W^T, 2 Q - P]].
//! ```
//!
//! (the firing-rate search of W^T, mapped and re-checked; if rounding defeats that too, the
//! Hopfield LMI is searched directly). Searching a firing-rate form is the point of both
//! routes: there the LMI bounds P by Q (lambda P >= (P + W^T Q) (2 Q)^-1 (P + Q W) >= 0,
//! resp. P <= 2 Q), while in the Hopfield form P is held only through W (P W Q^-1 W^T P,
//! W^T P W), so along directions W^T nearly annihilates the analytic centers drift to the
//! bound on P. On trained MNIST W(u) the direct Hopfield search ended with P's eigenvalues
//! spanning 1e-4 to the bound 1e6 and stopped short (rates 0.55-0.72 where the firing-rate
//! search certifies 0.61-0.78, depending on the start); [`search_lmi`](super::search_lmi) keeps the direct
//! search, which the tests compare.
//!

use std::time::Instant;

use faer::linalg::solvers::Solve;
use faer::{Mat, MatRef};

use super::{check_w, recheck, search_lmi, Condition, SearchConfig, SearchResult};
use crate::certificates::{Certificate, Model, Time};
use crate::error::{Error, Result};

/// A Hopfield MONE condition of W from the firing-rate one of W^T (module docs).
pub(super) fn by_duality(
    w: MatRef<'_, f64>,
    condition: Condition,
    cfg: &SearchConfig,
) -> Result<SearchResult> {
    let start = Instant::now();
    check_w(w)?;
    let wt = w.transpose().to_owned();
    let firing_rate = Condition {
        model: Model::FiringRate,
        ..condition
    };
    let dual = search_lmi(wt.as_ref(), firing_rate, cfg)?;
    let mut certified = None;
    if let Some(f) = &dual.certified {
        let n = f.p.nrows();
        let pinv =
            f.p.llt(faer::Side::Lower)
                .map_err(|e| Error::LinAlg(format!("certificate search: P^-1: {e:?}")))?
                .solve(Mat::<f64>::identity(n, n));
        let qinv: Vec<f64> = f.q.iter().map(|v| 1.0 / v).collect();
        // Homogeneous in (P, Q): scaled to max q = 1 like the searched ones.
        let scale = 1.0 / qinv.iter().cloned().fold(0.0, f64::max);
        let p_scale = match f.certificate.time {
            Time::Continuous { .. } => scale,
            Time::Discrete { rho } => scale / (rho * rho),
        };
        let p = symmetric_part(&pinv, p_scale);
        let q = qinv.iter().map(|v| v * scale).collect();
        let cert = Certificate {
            model: Model::Hopfield,
            ..f.certificate
        };
        certified = recheck(w, cert, p, q)?;
        if certified.is_none() {
            return search_lmi(w, condition, cfg);
        }
    }
    Ok(SearchResult {
        condition,
        certified,
        seconds: start.elapsed().as_secs_f64(),
        ..dual
    })
}

/// s (A + A^T) / 2.
fn symmetric_part(a: &Mat<f64>, s: f64) -> Mat<f64> {
    Mat::<f64>::from_fn(a.nrows(), a.ncols(), |i, j| {
        s * 0.5 * (a[(i, j)] + a[(j, i)])
    })
}

/// Below this reciprocal condition number W is treated as singular by the conjugacy map.
const INVERTIBLE_RCOND: f64 = 1e-10;

/// A Hopfield MONE condition of W from the firing-rate one of the same W, `firing_rate`
/// (module docs): P~ = W^-T P W^-1, the same Q and rate.
/// None when W is (numerically) singular or the mapped certificate fails its exact check.
pub(super) fn by_conjugacy(
    w: MatRef<'_, f64>,
    condition: Condition,
    firing_rate: &SearchResult,
    start: Instant,
) -> Result<Option<SearchResult>> {
    let n = check_w(w)?;
    let s = w
        .singular_values()
        .map_err(|e| Error::LinAlg(format!("singular values of W: {e:?}")))?;
    let (smax, smin) = (
        s.iter().cloned().fold(0.0, f64::max),
        s.iter().cloned().fold(f64::INFINITY, f64::min),
    );
    if !(smin > INVERTIBLE_RCOND * smax) {
        return Ok(None);
    }
    let mut certified = None;
    if let Some(f) = &firing_rate.certified {
        let winv = w.partial_piv_lu().solve(Mat::<f64>::identity(n, n));
        let pt = winv.transpose() * &f.p * &winv;
        // Homogeneous in (P, Q): P~ scaled to trace n, so that its size does not follow W's.
        let trace: f64 = (0..n).map(|i| pt[(i, i)]).sum();
        if !(trace > 0.0 && trace.is_finite()) {
            return Ok(None);
        }
        let scale = n as f64 / trace;
        let p = symmetric_part(&pt, scale);
        let q = f.q.iter().map(|v| v * scale).collect();
        let cert = Certificate {
            model: Model::Hopfield,
            ..f.certificate
        };
        certified = recheck(w, cert, p, q)?;
        if certified.is_none() {
            return Ok(None);
        }
    }
    Ok(Some(SearchResult {
        condition,
        certified,
        seconds: start.elapsed().as_secs_f64(),
        ..firing_rate.clone()
    }))
}
