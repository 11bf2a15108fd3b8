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
//! 0 <= q <= 1 ([`crate::sdp`]); the delta of its answer is then recomputed as an exact
//! smallest eigenvalue (f64), so the solver's tolerance never makes the bound smaller than
//! proven, and a W - I that is not diagonally stable gets no bound.
//!
//! For n = 1 and W = w < 1 both are exact (1 / (1 - w) for b > 0); `tests/lipschitz.rs`
//! measures how tight they are on random and trained models.

use faer::{Mat, MatRef, Side};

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

/// a ||r||_2 ||r^-1||_2 / (1 - gamma) for the metric factor r (row-major n x n), rounded up.
pub fn contraction_bound(r: &[f64], n: usize, step: f64, factor: f64) -> Result<f64> {
    let rm = MatRef::from_row_major_slice(r, n, n);
    let s = rm
        .singular_values()
        .map_err(|e| Error::LinAlg(format!("singular values of r: {e:?}")))?;
    let (hi, lo) = (
        s.iter().cloned().fold(0.0, f64::max),
        s.iter().cloned().fold(f64::INFINITY, f64::min),
    );
    if !(lo > 0.0) || !(factor < 1.0) {
        return Ok(f64::INFINITY);
    }
    Ok(step * hi / lo / (1.0 - factor) * (1.0 + 1e-12))
}

/// The smallest eigenvalue of diag(q) - (diag(q) W + W^T diag(q)) / 2.
fn lds_margin(w: &[f64], n: usize, q: &[f64]) -> Result<f64> {
    let m = Mat::<f64>::from_fn(n, n, |i, j| {
        let d = if i == j { q[i] } else { 0.0 };
        d - 0.5 * (q[i] * w[i * n + j] + q[j] * w[j * n + i])
    });
    let e = m
        .self_adjoint_eigenvalues(Side::Lower)
        .map_err(|e| Error::LinAlg(format!("eigenvalues: {e:?}")))?;
    let norm = e.iter().map(|v| v.abs()).fold(0.0, f64::max);
    // Rounded down by a bound on the eigensolver's error.
    Ok(e.iter().cloned().fold(f64::INFINITY, f64::min) - 64.0 * f64::EPSILON * n as f64 * norm)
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
    let start = lds_margin(w, n, &q0)? - 1.0;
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
    if !(delta > 0.0) {
        return Ok(None);
    }
    let qmax = q.iter().cloned().fold(0.0, f64::max);
    Ok(Some(qmax / delta * (1.0 + 1e-12)))
}

/// Both bounds for W (row-major n x n) whose damped iteration with `step` contracts with
/// `factor` in the norm of the metric factor `r`.
pub fn bound(w: &[f64], r: &[f64], n: usize, step: f64, factor: f64) -> Result<LipschitzBound> {
    Ok(LipschitzBound {
        contraction: contraction_bound(r, n, step, factor)?,
        diagonal_stability: diagonal_stability_bound(w, n)?,
    })
}
