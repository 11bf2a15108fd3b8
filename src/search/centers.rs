//! The method of centers for one generalized-eigenvalue problem over a symmetric P and a
//! diagonal Q = diag(q):
//!
//! ```text
//! minimize lambda  subject to  S(x, lambda) = lambda B(x) + C(x) > 0,  0 < q < 1,  P < kappa I,
//! ```
//!
//! with B(x) >= 0 and C(x) linear in x = (P, q). Every condition of Table I has this form
//! (lambda = 2 (1 - c) or rho^2, see [`super::lmi`]); for fixed lambda the set of x is
//! convex and it shrinks as lambda does, so the problem is quasi-convex.
//!
//! The method (Boyd and El Ghaoui, "Method of centers for minimizing generalized
//! eigenvalues", 1993): from lambda_k, Newton's method finds the analytic center x_k of
//! {x : S(x, lambda_k) > 0, bounds} (the minimizer of -log det S - sum log(1 - q_i) -
//! log det(kappa I - P)), then lambda_min(x_k), the smallest lambda at which x_k is
//! feasible, is computed exactly, and lambda_{k+1} = (1 - theta) lambda_min(x_k) +
//! theta lambda_k. x_k stays strictly feasible for lambda_{k+1}, so each center starts from
//! the last one. It stops when lambda_k - lambda_min(x_k) is below the tolerance. One
//! addition: the centers lie on a smooth path, and a point extrapolated from the last two,
//! x_k + beta (x_k - x_{k-1}), is often feasible at a much lower level than x_k; the largest
//! beta in {16, 8, 4, 2, 1} that lowers lambda_min replaces x_k in the level update (this
//! and a start chosen among P = t I, measured on trained MNIST W: 523 Newton steps to 127
//! for the same rate).
//!
//! lambda_min(x): with S_k = S(x, lambda_k) = L L^T > 0 and Y = L^-1 B(x) L^-T >= 0,
//! S(x, lambda) = L (I - (lambda_k - lambda) Y) L^T, which is positive definite exactly when
//! lambda > lambda_k - 1 / lambda_max(Y). B may be singular (it is diag(P, 0) in Table I).
//!
//! The constraint is a sum of pieces F X G^T + G X F^T (X = P or diag(q), F a fixed k x n
//! "frame", G a combination of frames whose coefficients may be multiples of lambda). The
//! Newton system is formed from the n x n products F^T V G (V = S^-1): with dS_u the
//! derivative along variable u, the Hessian of -log det S is tr(V dS_u V dS_v) =
//! sum over pieces a, b of 2 [tr(X_u A1 X_v B1) + tr(X_u A2 X_v B2)] with A1 = G_a^T V F_b,
//! B1 = G_b^T V F_a, A2 = G_a^T V G_b, B2 = F_b^T V F_a, and tr(E_ab A E_cd B) = A_bc B_da.
//! That is O(n^4) for the P-P block instead of the O(n^6) of dense constraint matrices;
//! the Newton solve itself is a Cholesky of n (n + 1) / 2 + n unknowns.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::{Accum, Mat, MatRef, Par, Side};

use crate::error::{Error, Result};

/// Which matrix a piece multiplies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Var {
    /// The symmetric n x n P (packed upper triangle).
    P,
    /// The diagonal Q = diag(q).
    Q,
}

/// F X G^T + G X F^T with F = frames[f] and G = sum_j (a_j + b_j lambda) frames[g_j].
#[derive(Debug, Clone)]
pub(crate) struct Piece {
    pub var: Var,
    pub f: usize,
    /// (constant coefficient, coefficient of lambda, frame).
    pub g: Vec<(f64, f64, usize)>,
}

/// One generalized-eigenvalue problem.
#[derive(Debug, Clone)]
pub(crate) struct Problem {
    /// Size of P and Q.
    pub n: usize,
    /// k x n frames.
    pub frames: Vec<Mat<f64>>,
    pub pieces: Vec<Piece>,
    /// Whether there is a P (else only q).
    pub has_p: bool,
    /// P < p_bound I (keeps the feasible set bounded when W is singular).
    pub p_bound: f64,
    /// The Newton system and its factor, reused from center to center.
    pub buffers: std::cell::RefCell<(Vec<f64>, Vec<f64>)>,
}

/// Newton decrement (squared) at which a center is close enough: a rough center keeps
/// lambda_min(x_k) valid (x_k is feasible) and saves Newton steps. Measured on 16 trained
/// MNIST W(u) (fr_cts_mone, tol 1e-4): 0.05 took 136 steps a search, 0.25 112, 0.5 106, with
/// the same mean rate (0.7246) for 0.05 and 0.25 and a slightly lower one (0.72457) for 0.5.
const CENTER_TOL: f64 = 0.25;
/// The level update's theta (0.1 .. 0.35 measured within 10% of each other).
const THETA: f64 = 0.2;

/// How a search ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CentersStatus {
    /// lambda_k - lambda_min(x_k) fell below the tolerance.
    Converged,
    /// The Newton budget ran out first (the point found is still valid, the rate not the
    /// sharpest).
    MaxIter,
    /// The linear bound ([`super::rate_bound`]) rules contraction out: nothing searched.
    RuledOut,
}

/// The result: a strictly feasible point and its levels.
#[derive(Debug, Clone)]
pub(crate) struct Centers {
    /// P (n x n; empty when the problem has none).
    pub p: Mat<f64>,
    pub q: Vec<f64>,
    /// The smallest lambda at which the point is feasible.
    pub lambda_min: f64,
    /// The level of the last center: S(x, lambda) > 0 for lambda in (lambda_min, lambda_level].
    pub lambda_level: f64,
    pub status: CentersStatus,
    pub newton_steps: usize,
}

/// A piece with its G evaluated at one lambda.
struct Eff<'a> {
    var: Var,
    f: &'a Mat<f64>,
    g: Mat<f64>,
}

fn packed_len(n: usize) -> usize {
    n * (n + 1) / 2
}

/// The packed upper triangle, row by row: (i, j) with i <= j.
fn packed_pairs(n: usize) -> Vec<(usize, usize)> {
    let mut v = Vec::with_capacity(packed_len(n));
    for i in 0..n {
        for j in i..n {
            v.push((i, j));
        }
    }
    v
}

fn row_major(m: &Mat<f64>) -> Vec<f64> {
    let (r, c) = (m.nrows(), m.ncols());
    let mut v = vec![0.0; r * c];
    for i in 0..r {
        for j in 0..c {
            v[i * c + j] = m[(i, j)];
        }
    }
    v
}

impl Problem {
    fn k(&self) -> usize {
        self.frames[0].nrows()
    }

    fn nvars(&self) -> usize {
        if self.has_p {
            packed_len(self.n) + self.n
        } else {
            self.n
        }
    }

    fn unpack(&self, x: &[f64]) -> (Mat<f64>, Vec<f64>) {
        let n = self.n;
        if !self.has_p {
            return (Mat::zeros(0, 0), x.to_vec());
        }
        let mut p = Mat::<f64>::zeros(n, n);
        for (idx, (i, j)) in packed_pairs(n).into_iter().enumerate() {
            p[(i, j)] = x[idx];
            p[(j, i)] = x[idx];
        }
        (p, x[packed_len(n)..].to_vec())
    }

    fn effective(&self, lambda: f64, lambda_part: bool) -> Vec<Eff<'_>> {
        let (k, n) = (self.k(), self.n);
        self.pieces
            .iter()
            .filter_map(|piece| {
                let mut g = Mat::<f64>::zeros(k, n);
                let mut any = false;
                for &(a, b, j) in &piece.g {
                    let coef = if lambda_part { b } else { a + b * lambda };
                    if coef != 0.0 {
                        any = true;
                        g += coef * &self.frames[j];
                    }
                }
                any.then_some(Eff {
                    var: piece.var,
                    f: &self.frames[piece.f],
                    g,
                })
            })
            .collect()
    }

    fn assemble(&self, eff: &[Eff<'_>], p: &Mat<f64>, q: &[f64]) -> Mat<f64> {
        let k = self.k();
        let mut s = Mat::<f64>::zeros(k, k);
        for e in eff {
            // F X (k x n), then (F X) G^T + G (F X)^T since X is symmetric.
            let fx = match e.var {
                Var::P => mul(e.f.as_ref(), p.as_ref()),
                Var::Q => Mat::from_fn(k, self.n, |r, c| e.f[(r, c)] * q[c]),
            };
            let t = mul(fx.as_ref(), e.g.transpose());
            s += &t;
            s += t.transpose();
        }
        s
    }

    /// The barrier -log det S - sum log(1 - q) - log det(kappa I - P); None outside.
    fn barrier(&self, eff: &[Eff<'_>], x: &[f64]) -> Option<f64> {
        let (p, q) = self.unpack(x);
        if q.iter().any(|&v| !(v < 1.0)) {
            return None;
        }
        let mut phi = -log_det(&self.assemble(eff, &p, &q))?;
        phi -= q.iter().map(|v| (1.0 - v).ln()).sum::<f64>();
        if self.has_p {
            let bound = Mat::<f64>::identity(self.n, self.n) * self.p_bound - &p;
            phi -= log_det(&bound)?;
        }
        Some(phi)
    }

    /// Newton's method for the analytic center at `lambda`, from the strictly feasible `x`.
    fn center(&self, x: &mut [f64], lambda: f64, budget: usize) -> Result<usize> {
        let eff = self.effective(lambda, false);
        let n = self.n;
        let np = if self.has_p { packed_len(n) } else { 0 };
        let m = self.nvars();
        let pairs = if self.has_p {
            packed_pairs(n)
        } else {
            Vec::new()
        };
        let k = self.k();
        let eye = Mat::<f64>::identity(k, k);
        // The Hessian's upper triangle row by row, which is its lower triangle column by
        // column: what the in-place Cholesky reads. Allocated once per problem.
        let mut buffers = self.buffers.borrow_mut();
        let (h, l) = &mut *buffers;
        h.resize(m * m, 0.0);
        l.resize(m * m, 0.0);
        let mut mem = MemBuffer::new(
            faer::linalg::cholesky::llt::factor::cholesky_in_place_scratch::<f64>(
                m,
                Par::Seq,
                Default::default(),
            ),
        );
        let mut steps = 0;
        while steps < budget {
            let (p, q) = self.unpack(x);
            let s = self.assemble(&eff, &p, &q);
            let ls = cholesky(&s)
                .ok_or_else(|| Error::LinAlg("certificate search: lost feasibility".into()))?;
            let v = chol_solve(&ls, &eye);
            let vf: Vec<Mat<f64>> = eff.iter().map(|e| mul(v.as_ref(), e.f.as_ref())).collect();
            let vg: Vec<Mat<f64>> = eff.iter().map(|e| mul(v.as_ref(), e.g.as_ref())).collect();
            let mut g = vec![0.0; m];
            // add_pp assigns the P-P block; the rows' P-Q part and the Q rows are summed into.
            for u in 0..np {
                h[u * m + np..(u + 1) * m].iter_mut().for_each(|v| *v = 0.0);
            }
            h[np * m..].iter_mut().for_each(|v| *v = 0.0);
            // Gradient of -log det S: -2 tr(X_u G_a^T V F_a).
            for (a, e) in eff.iter().enumerate() {
                let mga = row_major(&mul(e.g.transpose(), vf[a].as_ref()));
                match e.var {
                    Var::P => {
                        for (u, &(i, j)) in pairs.iter().enumerate() {
                            let t = if i == j {
                                mga[i * n + i]
                            } else {
                                mga[j * n + i] + mga[i * n + j]
                            };
                            g[u] -= 2.0 * t;
                        }
                    }
                    Var::Q => {
                        for i in 0..n {
                            g[np + i] -= 2.0 * mga[i * n + i];
                        }
                    }
                }
            }
            // Hessian: sum over ordered pairs of pieces (the P-P products gathered for one
            // pass).
            let mut pp: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
            for (a, ea) in eff.iter().enumerate() {
                for (b, eb) in eff.iter().enumerate() {
                    if ea.var == Var::Q && eb.var == Var::P {
                        continue; // the P-Q block is mirrored from (P, Q) pairs
                    }
                    let a1 = row_major(&mul(ea.g.transpose(), vf[b].as_ref()));
                    let b1 = row_major(&mul(eb.g.transpose(), vf[a].as_ref()));
                    let a2 = row_major(&mul(ea.g.transpose(), vg[b].as_ref()));
                    let b2 = row_major(&mul(eb.f.transpose(), vf[a].as_ref()));
                    if ea.var == Var::P && eb.var == Var::P {
                        pp.push((scaled(&a1, 2.0), transposed(&b1, n)));
                        pp.push((scaled(&a2, 2.0), transposed(&b2, n)));
                        continue;
                    }
                    for (am, bm) in [(&a1, &b1), (&a2, &b2)] {
                        add_block(h, ea.var, eb.var, am, bm, 2.0, n, np, &pairs);
                    }
                }
            }
            for i in 0..n {
                let d = 1.0 - q[i];
                g[np + i] += 1.0 / d;
                h[(np + i) * m + np + i] += 1.0 / (d * d);
            }
            if self.has_p {
                let bound = Mat::<f64>::identity(n, n) * self.p_bound - &p;
                let bl = cholesky(&bound).ok_or_else(|| {
                    Error::LinAlg("certificate search: lost feasibility (P bound)".into())
                })?;
                let z = chol_solve(&bl, &Mat::<f64>::identity(n, n));
                let zr = row_major(&z);
                for (u, &(i, j)) in pairs.iter().enumerate() {
                    g[u] += if i == j {
                        zr[i * n + i]
                    } else {
                        2.0 * zr[i * n + j]
                    };
                }
                pp.push((zr.clone(), zr));
            }
            if self.has_p {
                add_pp(h, &pp, n, m);
            }
            let mut dx: Vec<f64> = g.iter().map(|v| -v).collect();
            l.copy_from_slice(h);
            let lm = faer::MatMut::from_column_major_slice_mut(l, m, m);
            if faer::linalg::cholesky::llt::factor::cholesky_in_place(
                lm,
                Default::default(),
                Par::Seq,
                MemStack::new(&mut mem),
                Default::default(),
            )
            .is_ok()
            {
                faer::linalg::cholesky::llt::solve::solve_in_place(
                    MatRef::from_column_major_slice(l, m, m),
                    faer::MatMut::from_column_major_slice_mut(&mut dx, m, 1),
                    Par::Seq,
                    MemStack::new(&mut MemBuffer::new(StackReq::EMPTY)),
                );
            } else {
                let full = Mat::<f64>::from_fn(m, m, |r, c| h[r.min(c) * m + r.max(c)]);
                let b = Mat::<f64>::from_fn(m, 1, |i, _| -g[i]);
                let x = faer::linalg::solvers::Solve::solve(&full.partial_piv_lu(), &b);
                dx = (0..m).map(|i| x[(i, 0)]).collect();
            }
            let dec: f64 = (0..m).map(|i| -g[i] * dx[i]).sum();
            steps += 1;
            if !(dec > 1e-9) {
                break;
            }
            let f0 = self
                .barrier(&eff, x)
                .ok_or_else(|| Error::LinAlg("certificate search: lost feasibility".into()))?;
            let mut t = 1.0;
            let mut moved = false;
            for _ in 0..50 {
                let cand: Vec<f64> = (0..m).map(|i| x[i] + t * dx[i]).collect();
                if let Some(f) = self.barrier(&eff, &cand) {
                    if f <= f0 - 0.25 * t * dec {
                        x.copy_from_slice(&cand);
                        moved = true;
                        break;
                    }
                }
                t *= 0.5;
            }
            if !moved || dec < CENTER_TOL {
                break;
            }
        }
        Ok(steps)
    }

    /// A level at which `x` is strictly feasible (S = lambda B + C grows with lambda) and
    /// its lambda_min there; None if there is none up to 2^80. The first feasible level of
    /// 1, 16, 256, ... gives lambda_min, recomputed at a level just above it where the
    /// subtraction `level - 1 / top` of [`Problem::lambda_min`] keeps its digits.
    pub fn level_of(&self, x: &[f64]) -> Result<Option<(f64, f64)>> {
        let mut level = 1.0;
        for _ in 0..=20 {
            if self.barrier(&self.effective(level, false), x).is_some() {
                let lmin = self.lambda_min(x, level)?;
                let near = lmin + lmin.abs().max(1.0);
                if near < level && self.barrier(&self.effective(near, false), x).is_some() {
                    return Ok(Some((near, self.lambda_min(x, near)?)));
                }
                return Ok(Some((level, lmin)));
            }
            level *= 16.0;
        }
        Ok(None)
    }

    /// The smallest lambda at which `x` is strictly feasible, given it is at `level`.
    fn lambda_min(&self, x: &[f64], level: f64) -> Result<f64> {
        let (p, q) = self.unpack(x);
        let s = self.assemble(&self.effective(level, false), &p, &q);
        let b = self.assemble(&self.effective(level, true), &p, &q);
        let lf = cholesky(&s)
            .ok_or_else(|| Error::LinAlg("certificate search: point not feasible".into()))?;
        let l = lf.as_ref();
        // Y = L^-1 B L^-T.
        let mut y = b.clone();
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, y.as_mut(), Par::Seq);
        let mut yt = y.transpose().to_owned();
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, yt.as_mut(), Par::Seq);
        let ys = Mat::<f64>::from_fn(yt.nrows(), yt.ncols(), |i, j| {
            0.5 * (yt[(i, j)] + yt[(j, i)])
        });
        let e = ys
            .self_adjoint_eigenvalues(Side::Lower)
            .map_err(|e| Error::LinAlg(format!("certificate search: eigenvalues: {e:?}")))?;
        let top = e.iter().cloned().fold(0.0, f64::max);
        if !(top > 0.0) {
            return Err(Error::LinAlg(
                "certificate search: the rate does not enter the condition".into(),
            ));
        }
        Ok(level - 1.0 / top)
    }

    /// Method of centers from the strictly feasible start `x0` (any level above its
    /// lambda_min works). `tol` is relative: stop when lambda_k - lambda_min(x_k) <=
    /// tol (lambda_min + tol).
    pub fn solve(&self, x0: &[f64], tol: f64, max_newton: usize) -> Result<Centers> {
        if x0.len() != self.nvars() {
            return Err(Error::LinAlg(
                "certificate search: wrong number of start values".into(),
            ));
        }
        let mut x = x0.to_vec();
        let theta = THETA;
        let (first, mut lmin) = self.level_of(&x)?.ok_or_else(|| {
            Error::LinAlg("certificate search: the start is not feasible at any level".into())
        })?;
        let mut level = lmin + 0.5 * (first - lmin);
        let mut newton = 0;
        let mut previous: Option<Vec<f64>> = None;
        let status = loop {
            if newton >= max_newton {
                break CentersStatus::MaxIter;
            }
            newton += self.center(&mut x, level, (max_newton - newton).min(50))?;
            lmin = self.lambda_min(&x, level)?;
            if level - lmin <= tol * (lmin.abs() + tol) {
                break CentersStatus::Converged;
            }
            // The centers move along a smooth path as the level falls: a point extrapolated
            // from the last two is often feasible at a much lower level than the center
            // itself, which the level update then uses (the largest step that helps).
            let center = x.clone();
            let mut next = lmin;
            if let Some(prev) = &previous {
                let eff = self.effective(level, false);
                for beta in [16.0, 8.0, 4.0, 2.0, 1.0] {
                    let xe: Vec<f64> = center
                        .iter()
                        .zip(prev)
                        .map(|(c, p)| c + beta * (c - p))
                        .collect();
                    if self.barrier(&eff, &xe).is_some() {
                        let le = self.lambda_min(&xe, level)?;
                        if le < next {
                            next = le;
                            x = xe;
                            break;
                        }
                    }
                }
            }
            previous = Some(center);
            level = (1.0 - theta) * next + theta * level;
        };
        let (p, q) = self.unpack(&x);
        Ok(Centers {
            p,
            q,
            lambda_min: lmin,
            lambda_level: level,
            status,
            newton_steps: newton,
        })
    }
}

// Sequential dense kernels: a search is one task of many run side by side (one per sample),
// and faer's default thread pool costs more than it saves on these sizes.

/// A B.
fn mul(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut c = Mat::<f64>::zeros(a.nrows(), b.ncols());
    faer::linalg::matmul::matmul(c.as_mut(), Accum::Replace, a, b, 1.0, Par::Seq);
    c
}

/// The lower Cholesky factor of a symmetric positive definite matrix; None otherwise.
fn cholesky(a: &Mat<f64>) -> Option<Mat<f64>> {
    use faer::linalg::cholesky::llt::factor;
    let n = a.nrows();
    let mut l = a.clone();
    let mut mem = MemBuffer::new(factor::cholesky_in_place_scratch::<f64>(
        n,
        Par::Seq,
        Default::default(),
    ));
    factor::cholesky_in_place(
        l.as_mut(),
        Default::default(),
        Par::Seq,
        MemStack::new(&mut mem),
        Default::default(),
    )
    .ok()?;
    for j in 0..n {
        for i in 0..j {
            l[(i, j)] = 0.0;
        }
    }
    Some(l)
}

/// A^-1 B from the Cholesky factor L of A.
fn chol_solve(l: &Mat<f64>, b: &Mat<f64>) -> Mat<f64> {
    let mut x = b.clone();
    let mut mem = MemBuffer::new(StackReq::EMPTY);
    faer::linalg::cholesky::llt::solve::solve_in_place(
        l.as_ref(),
        x.as_mut(),
        Par::Seq,
        MemStack::new(&mut mem),
    );
    x
}

impl Problem {
    /// The analytic center at `level` (>= c.lambda_min), from the point of `c`: a point
    /// with more margin, for a certificate that the exact check can resolve.
    pub fn recenter(&self, c: &Centers, level: f64) -> Result<Centers> {
        let mut x = Vec::with_capacity(self.nvars());
        if self.has_p {
            for (i, j) in packed_pairs(self.n) {
                x.push(c.p[(i, j)]);
            }
        }
        x.extend_from_slice(&c.q);
        let steps = self.center(&mut x, level, 100)?;
        let lambda_min = self.lambda_min(&x, level)?;
        let (p, q) = self.unpack(&x);
        Ok(Centers {
            p,
            q,
            lambda_min,
            lambda_level: level,
            status: c.status,
            newton_steps: c.newton_steps + steps,
        })
    }
}

fn log_det(s: &Mat<f64>) -> Option<f64> {
    let l = cholesky(s)?;
    Some((0..s.nrows()).map(|i| 2.0 * l[(i, i)].ln()).sum())
}

fn scaled(a: &[f64], c: f64) -> Vec<f64> {
    a.iter().map(|v| c * v).collect()
}

fn transposed(b: &[f64], n: usize) -> Vec<f64> {
    let mut t = vec![0.0; n * n];
    for r in 0..n {
        for c in 0..n {
            t[c * n + r] = b[r * n + c];
        }
    }
    t
}

/// The P-P block: h[u, v] = sum over products p of tr(X_u A_p X_v B_p), from (A_p, B_p^T)
/// (assigned: every P-P term is among the products). For u = (i, j):
/// tr(E_ab A E_cd B) = A_bc B_da, so with
/// X_u[k, l] = sum_p A_p[j, k] B_p^T[i, l] + A_p[i, k] B_p^T[j, l] (one term for i = j),
/// h[u, (k, l)] = X_u[k, l] + X_u[l, k] (k < l) and X_u[k, k] (k = l). With the n^2 x n
/// matrix T_i[(j, r), c] = sum_p A_p[j, r] B_p^T[i, c] + B_p^T[j, r] A_p[i, c], one product
/// [vec A_p .. vec B_p^T ..] [B_p^T[i, :] ..; A_p[i, :] ..] for each i,
/// X_u[k, l] + X_u[l, k] = T_i[(j, k), l] + T_i[(j, l), k] (halved for i = j): the whole
/// block in n products of (n^2 x 2p) (2p x n), rows j >= i only.
fn add_pp(h: &mut [f64], pp: &[(Vec<f64>, Vec<f64>)], n: usize, m: usize) {
    let nn = n * n;
    let c = pp.len();
    let mut left = vec![0.0; nn * 2 * c];
    for (p, (a, bt)) in pp.iter().enumerate() {
        left[p * nn..(p + 1) * nn].copy_from_slice(a);
        left[(c + p) * nn..(c + p + 1) * nn].copy_from_slice(bt);
    }
    let mut right = Mat::<f64>::zeros(2 * c, n);
    let mut t = vec![0.0; nn * n];
    let mut u = 0;
    for i in 0..n {
        for (p, (a, bt)) in pp.iter().enumerate() {
            for l in 0..n {
                right[(p, l)] = bt[i * n + l];
                right[(c + p, l)] = a[i * n + l];
            }
        }
        let rows = nn - i * n;
        let lhs = MatRef::from_column_major_slice_with_stride(&left[i * n..], rows, 2 * c, nn);
        faer::linalg::matmul::matmul(
            faer::MatMut::from_column_major_slice_mut(&mut t[..rows * n], rows, n),
            Accum::Replace,
            lhs,
            right.as_ref(),
            1.0,
            Par::Seq,
        );
        let at = |r: usize, col: usize| t[col * rows + r];
        for j in i..n {
            let half = if j == i { 0.5 } else { 1.0 };
            let base = (j - i) * n;
            let row = &mut h[u * m..u * m + packed_len(n)];
            // v = (k, l) >= (i, j) in the packed order; (k, k) starts at k n - k (k - 1) / 2.
            for k in i..n {
                let first = if k == i { j } else { k };
                let vk = k * n - k * k.saturating_sub(1) / 2 - k;
                for l in first..n {
                    row[vk + l] = half
                        * if k == l {
                            at(base + k, k)
                        } else {
                            at(base + k, l) + at(base + l, k)
                        };
                }
            }
            u += 1;
        }
    }
}

/// h[u, v] += coef tr(X_u A X_v B) for u of `va`, v of `vb` (A, B row-major n x n); only
/// u <= v within a diagonal block (mirrored later).
#[allow(clippy::too_many_arguments)]
fn add_block(
    h: &mut [f64],
    va: Var,
    vb: Var,
    a: &[f64],
    b: &[f64],
    coef: f64,
    n: usize,
    np: usize,
    pairs: &[(usize, usize)],
) {
    let m = np + n;
    match (va, vb) {
        (Var::P, Var::Q) => {
            for (u, &(i, j)) in pairs.iter().enumerate() {
                for kk in 0..n {
                    let mut t = a[j * n + kk] * b[kk * n + i];
                    if i != j {
                        t += a[i * n + kk] * b[kk * n + j];
                    }
                    h[u * m + np + kk] += coef * t;
                }
            }
        }
        (Var::Q, Var::Q) => {
            for kk in 0..n {
                for l in kk..n {
                    h[(np + kk) * m + np + l] += coef * a[kk * n + l] * b[l * n + kk];
                }
            }
        }
        (Var::P, Var::P) | (Var::Q, Var::P) => {
            unreachable!("P-P products go to add_pp, the Q-P block is mirrored")
        }
    }
}

/// The largest singular value of a square matrix.
pub(crate) fn spectral_norm(w: MatRef<'_, f64>) -> Result<f64> {
    let s = w
        .singular_values()
        .map_err(|e| Error::LinAlg(format!("singular values: {e:?}")))?;
    Ok(s.iter().cloned().fold(0.0, f64::max))
}
