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

use super::centers::Centers;
use super::riccati;
use super::{check_w, lmi, recheck, search_lmi, Condition, Found, SearchConfig, SearchResult};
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
///
/// The map multiplies the LMI's margin by as little as 1 / sigma_max(W)^2 and its norm by
/// as much as 1 / sigma_min(W)^2: for the ill-conditioned W(u) of trained models
/// (sigma_min / sigma_max down to 1e-6) the firing-rate point, just feasible at its rate,
/// maps to a Hopfield matrix whose margin (1e-13 of its norm) f64 cannot prove. That point
/// is still feasible (or nearly) for the Hopfield problem at a level a little above, so it
/// is recentered there (Newton steps of the Hopfield problem, at [`RECENTER`] above the
/// firing-rate lambda), which moves it off the boundary, and checked at the midpoint of
/// its levels as a searched point is. Its rate is then within that margin of the
/// firing-rate one (and may be sharper: the recentered point's lambda_min can be lower).
/// Before recentering, P is solved for directly with the firing-rate Q at the firing-rate
/// rate from a Riccati equation ([`riccati`]): no Newton steps, and it needs no W^-1, so it is
/// also the route for a (numerically) singular W. `newton_steps` counts the recentering only.
/// None when neither W^-1 nor the Riccati route gives a certificate that passes its exact
/// check.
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
    let invertible = smin > INVERTIBLE_RCOND * smax;
    let mut certified = None;
    let mut newton_steps = 0;
    if let Some(f) = &firing_rate.certified {
        if !invertible {
            // The map needs W^-1; the Riccati route does not.
            return Ok(by_riccati(w, condition, f)?.map(|found| SearchResult {
                condition,
                certified: Some(found),
                newton_steps: 0,
                seconds: start.elapsed().as_secs_f64(),
                ..firing_rate.clone()
            }));
        }
        let winv = w.partial_piv_lu().solve(Mat::<f64>::identity(n, n));
        let pt = winv.transpose() * &f.p * &winv;
        // Homogeneous in (P, Q): P~ scaled to trace n, so that its size does not follow W's.
        let trace: f64 = (0..n).map(|i| pt[(i, i)]).sum();
        if !(trace > 0.0 && trace.is_finite()) {
            return Ok(None);
        }
        let scale = n as f64 / trace;
        let p = symmetric_part(&pt, scale);
        let q: Vec<f64> = f.q.iter().map(|v| v * scale).collect();
        let cert = Certificate {
            model: Model::Hopfield,
            ..f.certificate
        };
        certified = recheck(w, cert, p.clone(), q.clone())?;
        if certified.is_none() {
            certified = by_riccati(w, condition, f)?;
        }
        if certified.is_none() {
            let (found, steps) = recentered(w, condition, firing_rate.status, cert, p, q)?;
            certified = found;
            newton_steps = steps;
        }
        if certified.is_none() {
            return Ok(None);
        }
    }
    Ok(Some(SearchResult {
        condition,
        certified,
        newton_steps,
        seconds: start.elapsed().as_secs_f64(),
        ..firing_rate.clone()
    }))
}

/// h_cts_mone at the firing-rate certificate's rate with its Q, P from the Riccati
/// equation of [`riccati`] (module docs there): the first candidate proven. None for the
/// discrete-time condition, or when no candidate passes.
fn by_riccati(w: MatRef<'_, f64>, condition: Condition, f: &Found) -> Result<Option<Found>> {
    let Time::Continuous { c } = f.certificate.time else {
        return Ok(None);
    };
    let cert = Certificate {
        model: Model::Hopfield,
        ..f.certificate
    };
    debug_assert_eq!(condition.model, Model::Hopfield);
    for p in riccati::hopfield_cts_candidates(w, &f.q, 2.0 * (1.0 - c)) {
        if let Some(found) = recheck(w, cert, p, f.q.clone())? {
            return Ok(Some(found));
        }
    }
    Ok(None)
}

/// The levels, relative to the firing-rate lambda, at which [`by_conjugacy`] recenters a
/// mapped point that its check cannot resolve. Measured on trained MNIST W(u): about half
/// of the points that fail at the rate itself pass at 1e-4 after 3 to 20 Newton steps,
/// most of the rest at 1e-3.
const RECENTER: [f64; 2] = [1e-4, 1e-3];

/// The mapped point (p, q) of `cert`, recentered in the Hopfield problem at each of
/// [`RECENTER`] above its lambda and checked at the midpoint of its levels: the first
/// certificate proven, with the Newton steps taken.
fn recentered(
    w: MatRef<'_, f64>,
    condition: Condition,
    status: super::SearchStatus,
    cert: Certificate,
    p: Mat<f64>,
    q: Vec<f64>,
) -> Result<(Option<Found>, usize)> {
    let n = w.nrows();
    let lambda = match cert.time {
        Time::Continuous { c } => 2.0 * (1.0 - c),
        Time::Discrete { rho } => rho * rho,
    };
    // The problem's normalization: mean(q) < 1 (here max q = 1/2), and a bound on tr P far
    // above the mapped P~'s.
    let half = 0.5 / q.iter().cloned().fold(0.0, f64::max);
    let problem = lmi::condition_problem(
        w,
        Model::Hopfield,
        condition.nonlinearity,
        condition.time,
        4.0 * n as f64 * half,
    );
    let mut point = Centers {
        p: &p * half,
        q: q.iter().map(|v| v * half).collect(),
        lambda_min: lambda,
        lambda_level: lambda,
        status,
        newton_steps: 0,
    };
    for margin in RECENTER {
        // The mapped point may be infeasible in f64 even at the higher level: then no
        // certificate from it.
        let Ok(c) = problem.recenter(&point, lambda * (1.0 + margin)) else {
            break;
        };
        // The midpoint of its levels, as a searched point; then the level of the center
        // itself, where its margin is the largest.
        let mid = c.lambda_min + 0.5 * (c.lambda_level - c.lambda_min);
        for at in [mid, c.lambda_level] {
            if condition.contracting(condition.rate(at)) {
                if let Some(found) = recheck(w, condition.at(at), c.p.clone(), c.q.clone())? {
                    return Ok((Some(found), c.newton_steps));
                }
            }
        }
        point = c;
    }
    Ok((None, point.newton_steps))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::certificates::Nonlinearity;
    use crate::search::Domain;

    /// The trained W(u) of `tests/fixtures/search/mnist-w.bin` (test samples 0, 3, 1).
    fn trained_ws() -> Vec<Mat<f64>> {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/search/mnist-w.bin"
        );
        let bytes = std::fs::read(path).unwrap();
        bytes
            .chunks_exact(32 * 32 * 8)
            .map(|m| {
                let v: Vec<f64> = m
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                    .collect();
                Mat::from_fn(32, 32, |i, j| v[i * 32 + j])
            })
            .collect()
    }

    #[test]
    fn the_routes_behind_the_riccati_solution_still_prove_trained_w() {
        // The search now takes the map or the Riccati solution on these W(u) (tests/search.rs);
        // the recentering and the duality search stay as fallbacks and must still work:
        // recentered from the mapped point of sample 3 (a few Newton steps), the duality
        // search of sample 1 (a search's worth), each proven on the Hopfield LMI of W and
        // within 1e-3 lambda of the firing-rate rate.
        let cfg = SearchConfig::default();
        let fr_cond = Condition {
            model: Model::FiringRate,
            nonlinearity: Nonlinearity::Mone,
            time: Domain::Continuous,
        };
        let h_cond = Condition {
            model: Model::Hopfield,
            ..fr_cond
        };
        let ws = trained_ws();
        let close = |fr: &Found, h: &Found| {
            let (Time::Continuous { c: a }, Time::Continuous { c: b }) =
                (fr.certificate.time, h.certificate.time)
            else {
                panic!("continuous")
            };
            (a - b).abs() <= 1e-3 * 2.0 * (1.0 - a)
        };
        // Recentering.
        let w = &ws[1];
        let fr = search_lmi(w.as_ref(), fr_cond, &cfg).unwrap();
        let f = fr.certified.as_ref().unwrap();
        let winv = w.partial_piv_lu().solve(Mat::<f64>::identity(32, 32));
        let pt = winv.transpose() * &f.p * &winv;
        let scale = 32.0 / (0..32).map(|i| pt[(i, i)]).sum::<f64>();
        let cert = Certificate {
            model: Model::Hopfield,
            ..f.certificate
        };
        let q: Vec<f64> = f.q.iter().map(|v| v * scale).collect();
        let p = symmetric_part(&pt, scale);
        assert!(recheck(w.as_ref(), cert, p.clone(), q.clone())
            .unwrap()
            .is_none());
        let (found, steps) = recentered(w.as_ref(), h_cond, fr.status, cert, p, q).unwrap();
        let found = found.expect("recentered");
        assert!(found.report.certified() && close(f, &found));
        assert!(steps > 0 && steps < 40, "{steps}");
        // Duality.
        let w = &ws[2];
        let fr = search_lmi(w.as_ref(), fr_cond, &cfg).unwrap();
        let h = by_duality(w.as_ref(), h_cond, &cfg).unwrap();
        let found = h.certified.as_ref().expect("by duality");
        assert_eq!(found.certificate.model, Model::Hopfield);
        assert!(found.report.certified() && close(fr.certified.as_ref().unwrap(), found));
        assert!(h.newton_steps >= 40, "{}", h.newton_steps);
    }
}
