//! A small semidefinite-program solver written for certificate problems: maximize c^T x
//! subject to one linear matrix inequality S(x) = A0 + sum_i x_i A_i >= 0 and bounds
//! l <= x <= u, by a primal log-barrier method (Newton steps on
//! phi_t(x) = -t c^T x - log det S(x) - sum log(x - l) - sum log(u - x), t multiplied by 32
//! until the barrier's duality-gap bound m / t falls below the tolerance).
//!
//! The matrices of certificate LMIs are sums of a few rank-one pieces over a handful of
//! vectors (unit vectors, rows of W), so each A_i is given as such terms over a shared
//! basis of vectors ([`Sdp::basis`]): A_i = sum_p c_p (b_u b_v^T + b_v b_u^T) / 2. Then a
//! Newton step needs V = S^-1 and the Gram matrix G = B^T V B only, and every gradient entry
//! tr(V A_i) and Hessian entry tr(V A_i V A_j) is a sum of products of entries of G:
//! O(k^3 + k^2 nb + (terms)^2) per step instead of O(n k^3 + n^2 k^2) for dense A_i.
//!
//! It needs a strictly feasible start (the callers build one). Every answer is to be
//! re-checked by an exact eigenvalue test by its caller: the barrier's tolerance bounds
//! the gap to the optimum, it is never the certificate.

use faer::{Mat, Side};

use crate::error::{Error, Result};

/// How the solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SdpStatus {
    /// The duality-gap bound reached the tolerance.
    Optimal,
    /// The iteration budget ran out first (the point is feasible, not optimal).
    MaxIter,
}

/// One symmetric rank-two piece c (b_u b_v^T + b_v b_u^T) / 2 (u = v: c b_u b_u^T).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Term {
    /// Coefficient.
    pub c: f64,
    /// Index of the first basis vector.
    pub u: usize,
    /// Index of the second basis vector.
    pub v: usize,
}

/// An SDP: maximize c^T x s.t. A0 + sum x_i A_i >= 0, lower <= x <= upper (infinite: none).
pub struct Sdp<'a> {
    /// The objective.
    pub c: &'a [f64],
    /// The constant term of the matrix inequality (symmetric, k x k).
    pub a0: &'a Mat<f64>,
    /// The basis vectors, one per column (k x nb).
    pub basis: &'a Mat<f64>,
    /// The pieces of each A_i.
    pub a: &'a [Vec<Term>],
    /// Lower bounds (f64::NEG_INFINITY: none).
    pub lower: &'a [f64],
    /// Upper bounds (f64::INFINITY: none).
    pub upper: &'a [f64],
}

/// The result: the point, the status and the Newton steps taken.
#[derive(Debug, Clone)]
pub struct SdpSolution {
    /// The last (strictly feasible) point.
    pub x: Vec<f64>,
    /// How it ended.
    pub status: SdpStatus,
    /// Newton steps in all.
    pub newton_steps: usize,
}

impl Sdp<'_> {
    /// S(x).
    pub fn matrix(&self, x: &[f64]) -> Mat<f64> {
        let k = self.a0.nrows();
        let mut s = self.a0.clone();
        let b = self.basis;
        for (xi, terms) in x.iter().zip(self.a) {
            for t in terms {
                let w = 0.5 * xi * t.c;
                for r in 0..k {
                    let (bur, bvr) = (b[(r, t.u)], b[(r, t.v)]);
                    for q in 0..k {
                        s[(r, q)] += w * (bur * b[(q, t.v)] + bvr * b[(q, t.u)]);
                    }
                }
            }
        }
        s
    }

    fn in_bounds(&self, x: &[f64]) -> bool {
        x.iter()
            .zip(self.lower.iter().zip(self.upper))
            .all(|(v, (l, u))| v > l && v < u)
    }

    fn barrier(&self, x: &[f64], t: f64) -> Option<f64> {
        if !self.in_bounds(x) {
            return None;
        }
        let s = self.matrix(x);
        let llt = s.llt(Side::Lower).ok()?;
        let l = llt.L();
        let logdet: f64 = (0..s.nrows()).map(|i| 2.0 * l[(i, i)].ln()).sum();
        let mut v = -t * dot(x, self.c) - logdet;
        for (xi, (lo, up)) in x.iter().zip(self.lower.iter().zip(self.upper)) {
            if lo.is_finite() {
                v -= (xi - lo).ln();
            }
            if up.is_finite() {
                v -= (up - xi).ln();
            }
        }
        Some(v)
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// tr(V A_i) for A_i's terms, from G = B^T V B.
fn trace_term(g: &Mat<f64>, terms: &[Term]) -> f64 {
    terms.iter().map(|t| t.c * g[(t.u, t.v)]).sum()
}

/// tr(V A_i V A_j) from G: for pieces (u1 v1^T + v1 u1^T) / 2 and (u2 v2^T + v2 u2^T) / 2,
/// tr(V x y^T V z w^T) = G(y, z) G(w, x), summed over the four combinations.
fn hessian_term(g: &Mat<f64>, ti: &[Term], tj: &[Term]) -> f64 {
    let mut h = 0.0;
    for p in ti {
        for q in tj {
            let (a, b, c, d) = (p.u, p.v, q.u, q.v);
            h += 0.25
                * p.c
                * q.c
                * (g[(b, c)] * g[(d, a)]
                    + g[(b, d)] * g[(c, a)]
                    + g[(a, c)] * g[(d, b)]
                    + g[(a, d)] * g[(c, b)]);
        }
    }
    h
}

/// Solves `p` from the strictly feasible `x0`: stops when the duality-gap bound m / t is
/// below `tol` (1 + |c^T x|) (relative for large objectives, absolute for small ones).
pub fn maximize(p: &Sdp<'_>, x0: &[f64], tol: f64, max_newton: usize) -> Result<SdpSolution> {
    let n = p.c.len();
    if p.a.len() != n || p.lower.len() != n || p.upper.len() != n || x0.len() != n {
        return Err(Error::LinAlg(
            "SDP: the numbers of variables disagree".into(),
        ));
    }
    let k = p.a0.nrows();
    if p.basis.nrows() != k
        || p.a
            .iter()
            .flatten()
            .any(|t| t.u >= p.basis.ncols() || t.v >= p.basis.ncols())
    {
        return Err(Error::LinAlg(
            "SDP: a term names a basis vector that is not there".into(),
        ));
    }
    let mut x = x0.to_vec();
    if p.barrier(&x, 1.0).is_none() {
        return Err(Error::LinAlg(
            "SDP: the starting point is not strictly feasible".into(),
        ));
    }
    let bounds = p.lower.iter().filter(|v| v.is_finite()).count()
        + p.upper.iter().filter(|v| v.is_finite()).count();
    let m = (k + bounds) as f64;
    let mut t = 1.0;
    let mut steps = 0;
    let eye = Mat::<f64>::identity(k, k);
    loop {
        loop {
            if steps >= max_newton {
                return Ok(finish(x, SdpStatus::MaxIter, steps));
            }
            let s = p.matrix(&x);
            let llt = s
                .llt(Side::Lower)
                .map_err(|_| Error::LinAlg("SDP: lost feasibility".into()))?;
            let v = faer::linalg::solvers::Solve::solve(&llt, &eye);
            let g_basis = p.basis.transpose() * &v * p.basis;
            let mut g = vec![0.0; n];
            let mut h = Mat::<f64>::zeros(n, n);
            for i in 0..n {
                g[i] = -t * p.c[i] - trace_term(&g_basis, &p.a[i]);
                for j in 0..=i {
                    let e = hessian_term(&g_basis, &p.a[i], &p.a[j]);
                    h[(i, j)] = e;
                    h[(j, i)] = e;
                }
                let (lo, up) = (p.lower[i], p.upper[i]);
                if lo.is_finite() {
                    g[i] -= 1.0 / (x[i] - lo);
                    h[(i, i)] += 1.0 / (x[i] - lo).powi(2);
                }
                if up.is_finite() {
                    g[i] += 1.0 / (up - x[i]);
                    h[(i, i)] += 1.0 / (up - x[i]).powi(2);
                }
            }
            let gm = Mat::<f64>::from_fn(n, 1, |i, _| -g[i]);
            let dx = match h.llt(Side::Lower) {
                Ok(llt) => faer::linalg::solvers::Solve::solve(&llt, &gm),
                Err(_) => faer::linalg::solvers::Solve::solve(&h.partial_piv_lu(), &gm),
            };
            let dec: f64 = (0..n).map(|i| -g[i] * dx[(i, 0)]).sum();
            steps += 1;
            if !(dec > 1e-10) {
                break;
            }
            // Backtracking line search that keeps S(x) > 0 and the bounds (Armijo).
            let f0 = p.barrier(&x, t).expect("the iterate is feasible");
            let mut step = 1.0;
            let mut moved = false;
            for _ in 0..60 {
                let cand: Vec<f64> = (0..n).map(|i| x[i] + step * dx[(i, 0)]).collect();
                if let Some(f) = p.barrier(&cand, t) {
                    if f <= f0 - 0.25 * step * dec {
                        x = cand;
                        moved = true;
                        break;
                    }
                }
                step *= 0.5;
            }
            if !moved {
                break;
            }
        }
        if m / t < tol * (1.0 + dot(&x, p.c).abs()) {
            return Ok(finish(x, SdpStatus::Optimal, steps));
        }
        t *= 32.0;
    }
}

fn finish(x: Vec<f64>, status: SdpStatus, newton_steps: usize) -> SdpSolution {
    SdpSolution {
        x,
        status,
        newton_steps,
    }
}
