//! Lipschitz bounds of the equilibrium map b -> x*(b), x* = Psi(W x* + b), for one W: for
//! all b, b', ||x*(b) - x*(b')||_2 <= L ||b - b'||_2. Two bounds, both proven; [`bound`]
//! reports the smaller.
//!
//! # From the contraction certificate
//!
//! If x <- D_b(x) = (1 - a) x + a Psi(W x + b) contracts with factor gamma in ||x||_P =
//! ||r x||_2 ([`crate::solver::Contraction`]), then with x = x*(b), x' = x*(b'):
//! ||x - x'||_P = ||D_b(x) - D_b'(x')||_P <= ||D_b(x) - D_b(x')||_P + ||D_b(x') - D_b'(x')||_P
//! <= gamma ||x - x'||_P + a ||r J (b - b')||_2 with J diagonal in [0, I] (MONE), so
//!
//! ```text
//! ||x - x'||_2 <= ||r^-1||_2 ||x - x'||_P <= a ||r||_2 ||r^-1||_2 / (1 - gamma) ||b - b'||_2.
//! ```
//!
//! # From Lyapunov diagonal stability (the paper's Proposition "Local Lipschitz continuity
//! of the equilibrium map")
//!
//! If Q = diag(q) > 0 and delta > 0 satisfy Q - (Q W + W^T Q) / 2 >= delta I (W - I is
//! Lyapunov diagonally stable), the MONE multiplier gives ||x - x'||_Q^2 <= (x - x')^T Q
//! (W (x - x') + (b - b')), hence delta ||x - x'||^2 <= (x - x')^T Q (b - b') and
//! L = max_i q_i / delta. The best such bound is a small SDP: maximize delta over
//! 0 <= q <= 1 (the crate-private `sdp`); the delta of its answer is then proven by the rule of
//! [`crate::certificates::definite`] (a lower bound of the smallest eigenvalue that
//! accounts for rounding), so the solver's tolerance never makes the bound smaller than
//! proven, and a W - I that is not proven diagonally stable gets no bound.
//!
//! For n = 1 and W = w < 1 the true constant is 1 / (1 - w) (relu, b > 0): the diagonal
//! stability bound equals it up to rounding for every such w; the contraction bound
//! a / (1 - gamma) does only for w >= 0 (for w < 0, gamma = |w| and it is 1 / (1 - |w|)). `tests/lipschitz.rs`
//! measures how tight they are on random and trained models.

use faer::{Mat, MatRef};

use crate::certificates::definite::{self, Definiteness};
use crate::certificates::enclosure::{inflate, sub_down};
use crate::certificates::Enclosure;

use crate::error::{Error, Result};
use crate::sdp::{maximize, Sdp};

/// The two bounds of the module docs for one W (row-major n x n) and its contraction.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LipschitzBound {
    /// From the contraction certificate: a ||r|| ||r^-1|| / (1 - gamma).
    pub contraction: f64,
    /// From Lyapunov diagonal stability (None: W - I is not diagonally stable).
    pub diagonal_stability: Option<f64>,
}

impl LipschitzBound {
    /// The smaller of the two.
    pub fn bound(&self) -> f64 {
        self.diagonal_stability
            .map_or(self.contraction, |d| d.min(self.contraction))
    }
}

/// a ||r||_2 ||r^-1||_2 / (1 - gamma) for the metric factor r (row-major n x n), proven:
/// ||r||_2^2 = lambda_max(P) and ||r^-1||_2^-2 = lambda_min(P) for P = r^T r, each bounded by
/// the rule of [`crate::certificates::definite`]; infinite when P > 0 is not proven.
pub fn contraction_bound(r: &[f64], n: usize, step: f64, factor: f64) -> Result<f64> {
    if r.len() != n * n {
        return Err(Error::LinAlg("contraction bound: r must be n x n".into()));
    }
    let p = Enclosure::gram(MatRef::from_row_major_slice(r, n, n));
    let lo = definite::positive_definite(&p)?;
    if !lo.proven() || !(factor < 1.0) {
        return Ok(f64::INFINITY);
    }
    let hi = definite::largest_eigenvalue_upper(&p)?;
    let one_minus = sub_down(1.0, factor);
    if !(one_minus > 0.0) {
        return Ok(f64::INFINITY);
    }
    Ok(inflate(step * (hi / lo.lower).sqrt() / one_minus, 6))
}

/// The rule's proof for diag(q) - (diag(q) W + W^T diag(q)) / 2 (W row-major, q exact):
/// `lower` is the proven delta, `estimate` the computed smallest eigenvalue.
fn lds_margin(w: &[f64], n: usize, q: &[f64]) -> Result<Definiteness> {
    let qe = Enclosure::diagonal(q);
    let qw = qe.matmul(&Enclosure::exact(MatRef::from_row_major_slice(w, n, n)));
    let m = qe.sub(&qw.add(&qw.transpose()).scale(0.5));
    definite::positive_definite(&m)
}

/// The paper's bound max q / delta with the best diagonal Q (an SDP in q and delta, then an
/// exact recheck of delta); None when W - I is not diagonally stable.
pub fn diagonal_stability_bound(w: &[f64], n: usize) -> Result<Option<f64>> {
    if w.len() != n * n || !w.iter().all(|v| v.is_finite()) {
        return Err(Error::LinAlg(
            "diagonal stability: W must be n x n and finite".into(),
        ));
    }
    // Variables (q_1..q_n, delta); S = diag(q) - sym(diag(q) W) - delta I. With e_i the
    // unit vectors and a_i = W^T e_i (row i of W), A_i = e_i e_i^T - (e_i a_i^T + a_i e_i^T) / 2
    // and A_delta = -I = -sum e_i e_i^T. Basis: e_0..e_{n-1}, then a_0..a_{n-1}.
    use crate::sdp::Term;
    let basis = Mat::<f64>::from_fn(n, 2 * n, |r, c| {
        if c < n {
            if r == c {
                1.0
            } else {
                0.0
            }
        } else {
            w[(c - n) * n + r]
        }
    });
    let mut a: Vec<Vec<Term>> = (0..n)
        .map(|i| {
            vec![
                Term { c: 1.0, u: i, v: i },
                Term {
                    c: -1.0,
                    u: i,
                    v: n + i,
                },
            ]
        })
        .collect();
    a.push(
        (0..n)
            .map(|i| Term {
                c: -1.0,
                u: i,
                v: i,
            })
            .collect(),
    );
    let a0 = Mat::<f64>::zeros(n, n);
    let mut c = vec![0.0; n + 1];
    c[n] = 1.0;
    let mut lower = vec![0.0; n + 1];
    let mut upper = vec![1.0; n + 1];
    lower[n] = f64::NEG_INFINITY;
    upper[n] = f64::INFINITY;
    let q0 = vec![0.5; n];
    let start = lds_margin(w, n, &q0)?.estimate - 1.0;
    let mut x0 = q0;
    x0.push(start);
    let sol = maximize(
        &Sdp {
            c: &c,
            a0: &a0,
            basis: &basis,
            a: &a,
            lower: &lower,
            upper: &upper,
        },
        &x0,
        1e-4,
        400,
    )?;
    // A point short of the optimum still gives a valid (larger) bound after the recheck.
    let _ = (sol.status, sol.newton_steps);
    let q = &sol.x[..n];
    let delta = lds_margin(w, n, q)?;
    if !delta.proven() {
        return Ok(None);
    }
    let qmax = q.iter().cloned().fold(0.0, f64::max);
    Ok(Some(inflate(qmax / delta.lower, 1)))
}

/// Both bounds for W (row-major n x n) whose damped iteration with `step` contracts with
/// `factor` in the norm of the metric factor `r`.
pub fn bound(w: &[f64], r: &[f64], n: usize, step: f64, factor: f64) -> Result<LipschitzBound> {
    Ok(LipschitzBound {
        contraction: contraction_bound(r, n, step, factor)?,
        diagonal_stability: diagonal_stability_bound(w, n)?,
    })
}
