//! The method of centers for one generalized-eigenvalue problem over a symmetric P and a
//! diagonal Q = diag(q):
//!
//! ```text
//! minimize lambda  subject to  S(x, lambda) = lambda B(x) + C(x) > 0,
//!                  mean(q) < 1,  tr P < n kappa,
//! ```
//!
//! with B(x) >= 0 and C(x) linear in x = (P, q). Every condition of Table I has this form
//! (lambda = 2 (1 - c) or rho^2, see [`super::lmi`]); for fixed lambda the set of x is
//! convex and it shrinks as lambda does, so the problem is quasi-convex. S is homogeneous
//! in x, so the bounds only normalize (S > 0 gives q > 0 and P > 0 in every problem: the
//! bound on P keeps the set bounded when W is singular). One bound on the mean of q rather
//! than one on each q_i: the separate bounds pull each q_i toward the middle of (0, 1)
//! where the sharpest certificates spread q over decades. Measured on 40 trained MNIST W(u)
//! (fr_cts_mone, tolerance 1e-4): 3946 Newton steps and 27,911 conjugate-gradient
//! iterations with q_i < 1, 2684 and 14,453 with mean(q) < 1, mean rate 0.723192 to
//! 0.723280 (0.723302 at tolerance 1e-5 with the separate bounds). The bound on P is on its
//! trace for the same reason and because its barrier term then costs O(n) (P < kappa I
//! took a Cholesky, an inverse and two n x n products in every Hessian product): 2696
//! steps, the same mean rate to 2e-7.
//!
//! The method (Boyd and El Ghaoui, "Method of centers for minimizing generalized
//! eigenvalues", 1993): from lambda_k, Newton's method finds the analytic center x_k of
//! {x : S(x, lambda_k) > 0, bounds} (the minimizer of -log det S - n log(1 - mean(q)) -
//! n log(1 - tr P / (n kappa))), then lambda_min(x_k), the smallest lambda at which x_k is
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
//! lambda > lambda_k - 1 / lambda_max(Y). B may be singular (it is diag(P, 0) in Table I);
//! where it is beta F X F^T (every condition of Table I) lambda_max(Y) is that of an n x n
//! matrix ([`Problem::low_rank_top`]).
//!
//! The constraint is a sum of pieces F X G^T + G X F^T (X = P or diag(q), F a fixed k x n
//! "frame" made of blocks a I + b W^T (`frame.rs`), G a combination of frames whose
//! coefficients may be multiples of lambda); the
//! Newton step of the analytic centering is formed (or solved by conjugate gradients) in
//! `newton.rs`.

mod frame;
mod newton;

pub(crate) use frame::{Blocks, Frame};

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
    /// k x n frames, made of W's blocks.
    pub frames: Vec<Frame>,
    /// W and W^T.
    pub blocks: Blocks,
    pub pieces: Vec<Piece>,
    /// Whether there is a P (else only q).
    pub has_p: bool,
    /// tr P < n p_bound (keeps the feasible set bounded when W is singular).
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CentersStatus {
    /// lambda_k - lambda_min(x_k) fell below the tolerance.
    Converged,
    /// The Newton budget ran out first (the point found is still valid, the rate not the
    /// sharpest).
    MaxIter,
    /// The eigenvalue bound ([`super::rate_bound`]) rules contraction out: nothing searched.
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
#[derive(Clone)]
struct Eff {
    var: Var,
    f: Frame,
    g: Frame,
}

fn packed_len(n: usize) -> usize {
    n * (n + 1) / 2
}

/// The packed upper triangle, row by row: (i, j) with i <= j (without allocating).
fn packed(n: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..n).flat_map(move |i| (i..n).map(move |j| (i, j)))
}

/// [`packed`] as a vector.
fn packed_pairs(n: usize) -> Vec<(usize, usize)> {
    packed(n).collect()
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
        self.frames[0].0.len() * self.n
    }

    fn nvars(&self) -> usize {
        if self.has_p {
            packed_len(self.n) + self.n
        } else {
            self.n
        }
    }

    /// The point (P, q) in the problem's variables (P's packed upper triangle, then q): the
    /// inverse of [`Problem::unpack`].
    pub fn pack(&self, p: &Mat<f64>, q: &[f64]) -> Vec<f64> {
        let mut x = Vec::with_capacity(self.nvars());
        if self.has_p {
            x.extend(packed(self.n).map(|(i, j)| p[(i, j)]));
        }
        x.extend_from_slice(q);
        x
    }

    fn unpack(&self, x: &[f64]) -> (Mat<f64>, Vec<f64>) {
        let n = self.n;
        if !self.has_p {
            return (Mat::zeros(0, 0), x.to_vec());
        }
        let mut p = Mat::<f64>::zeros(n, n);
        for (idx, (i, j)) in packed(n).enumerate() {
            p[(i, j)] = x[idx];
            p[(j, i)] = x[idx];
        }
        (p, x[packed_len(n)..].to_vec())
    }

    /// The pieces the Newton step is formed from at `lambda`: `eff` with its P pieces
    /// merged into one, where [`Problem::merged_p`] can (then conjugate gradients apply).
    /// The barrier, the levels and the proof keep `eff`, evaluated as the pieces are given.
    fn newton_pieces(&self, eff: &[Eff], lambda: f64) -> Option<Vec<Eff>> {
        let merged = self.merged_p(lambda)?;
        Some(
            std::iter::once(merged)
                .chain(eff.iter().filter(|e| e.var != Var::P).cloned())
                .collect(),
        )
    }

    /// The P part of S as one piece, where the P pieces (two or more) use two frames E1,
    /// E2 only: then it is sum_ij C_ij E_i P E_j^T = (C kron P) in the basis (E1, E2), and
    /// a symmetric 2 x 2 C with eigenvalues s1 >= 0 >= s2 is f g^T + g f^T with
    /// f = a e1 + b e2, g = a e1 - b e2, a = sqrt(s1 / 2), b = sqrt(-s2 / 2): the one piece
    /// F P G^T + G P F^T with F = f1 E1 + f2 E2, G = g1 E1 + g2 E2. The discrete-time
    /// firing-rate MONE condition (C = diag(lambda, -1)) and the damped iteration
    /// (det C = -a^2 lambda) are of this form, and their Newton steps then take conjugate
    /// gradients ([`newton`]) instead of a factored system of n (n + 1) / 2 + n unknowns.
    fn merged_p(&self, lambda: f64) -> Option<Eff> {
        let p_pieces: Vec<&Piece> = self.pieces.iter().filter(|p| p.var == Var::P).collect();
        if p_pieces.len() < 2 {
            return None;
        }
        let mut frames: Vec<usize> = Vec::new();
        for piece in &p_pieces {
            for j in std::iter::once(piece.f).chain(piece.g.iter().map(|g| g.2)) {
                if !frames.contains(&j) {
                    frames.push(j);
                }
            }
        }
        if frames.len() != 2 {
            return None;
        }
        let at = |j: usize| frames.iter().position(|&f| f == j).expect("collected");
        let mut c = [[0.0f64; 2]; 2];
        for piece in &p_pieces {
            let i = at(piece.f);
            for &(a, b, j) in &piece.g {
                let coef = a + b * lambda;
                let j = at(j);
                c[i][j] += coef;
                c[j][i] += coef;
            }
        }
        // Eigenvalues and vectors of the symmetric 2 x 2 C, each without cancellation: the
        // larger-magnitude eigenvalue from mean +- radius, the other from the determinant.
        let (p, q, r) = (c[0][0], c[0][1], c[1][1]);
        let (mean, half) = (0.5 * (p + r), 0.5 * (p - r));
        let radius = half.hypot(q);
        let det = p * r - q * q;
        let (s1, s2) = if mean >= 0.0 {
            let s1 = mean + radius;
            (s1, if s1 > 0.0 { det / s1 } else { 0.0 })
        } else {
            let s2 = mean - radius;
            (det / s2, s2)
        };
        // Merged, the blocks are evaluated with errors relative to |C| (products a b of
        // the two scales): kept to s1 / |s2| <= 1e6 (the first, large levels of a search
        // are not merged).
        if !(s1 >= 0.0 && s2 <= 0.0 && s1.is_finite() && s2.is_finite())
            || s1 > 1e6 * -s2
            || -s2 > 1e6 * s1
        {
            return None;
        }
        // e1 for s1: (s1 - r, q) = (half + radius, q) when p >= r, else (q, radius - half).
        let (u, v) = if half >= 0.0 {
            (half + radius, q)
        } else {
            (q, radius - half)
        };
        let len = u.hypot(v);
        let e1 = if len > 0.0 {
            [u / len, v / len]
        } else {
            [1.0, 0.0]
        };
        let e2 = [-e1[1], e1[0]];
        let (a, b) = ((0.5 * s1).sqrt(), (-0.5 * s2).sqrt());
        let f = [a * e1[0] + b * e2[0], a * e1[1] + b * e2[1]];
        let g = [a * e1[0] - b * e2[0], a * e1[1] - b * e2[1]];
        let (e_1, e_2) = (&self.frames[frames[0]], &self.frames[frames[1]]);
        Some(Eff {
            var: Var::P,
            f: Frame::combination([(f[0], e_1), (f[1], e_2)]),
            g: Frame::combination([(g[0], e_1), (g[1], e_2)]),
        })
    }

    /// The pieces at `lambda` (or only their lambda coefficients).
    fn effective(&self, lambda: f64, lambda_part: bool) -> Vec<Eff> {
        self.pieces
            .iter()
            .filter_map(|piece| {
                let terms: Vec<(f64, &Frame)> = piece
                    .g
                    .iter()
                    .map(|&(a, b, j)| {
                        (
                            if lambda_part { b } else { a + b * lambda },
                            &self.frames[j],
                        )
                    })
                    .filter(|&(coef, _)| coef != 0.0)
                    .collect();
                let any = !terms.is_empty();
                let g = Frame::combination(terms);
                any.then_some(Eff {
                    var: piece.var,
                    f: self.frames[piece.f].clone(),
                    g,
                })
            })
            .collect()
    }

    fn assemble(&self, eff: &[Eff], p: &Mat<f64>, q: &[f64]) -> Mat<f64> {
        let k = self.k();
        let mut s = Mat::<f64>::zeros(k, k);
        for e in eff {
            // F X (k x n), then G (F X)^T + (F X) G^T since X is symmetric.
            let fx = match e.var {
                Var::P => self.blocks.frame_times(&e.f, p.as_ref()),
                Var::Q => self.blocks.frame_times_diag(&e.f, q),
            };
            let t = self.blocks.frame_times(&e.g, fx.transpose());
            s += &t;
            s += t.transpose();
        }
        s
    }

    /// 1 - tr P / (n kappa), the slack of the bound on P; None outside it.
    fn p_slack(&self, p: &Mat<f64>) -> Option<f64> {
        let trace: f64 = (0..self.n).map(|i| p[(i, i)]).sum();
        let slack = 1.0 - trace / (self.n as f64 * self.p_bound);
        (slack > 0.0).then_some(slack)
    }

    /// The barrier -log det S - n log(1 - mean(q)) - n log(1 - tr P / (n kappa)); None
    /// outside.
    fn barrier(&self, eff: &[Eff], x: &[f64]) -> Option<f64> {
        let (p, q) = self.unpack(x);
        let slack = q_slack(&q)?;
        let mut phi = -log_det(&self.assemble(eff, &p, &q))?;
        phi -= self.n as f64 * slack.ln();
        if self.has_p {
            phi -= self.n as f64 * self.p_slack(&p)?.ln();
        }
        Some(phi)
    }

    /// Newton's method for the analytic center at `lambda`, from the strictly feasible `x`.
    fn center(&self, x: &mut [f64], lambda: f64, budget: usize) -> Result<usize> {
        let eff = self.effective(lambda, false);
        let merged = self.newton_pieces(&eff, lambda);
        let m = self.nvars();
        let mut steps = 0;
        let mut value: Option<f64> = None;
        while steps < budget {
            // The merged pieces where their S factors, else the pieces as given.
            let nt = match merged.as_deref().map(|m| self.newton_system(m, x)) {
                Some(Ok(nt)) => nt,
                _ => self.newton_system(&eff, x)?,
            };
            let dx = match self.pcg_direction(&nt, newton::PCG_TOL)? {
                Some(dx) => dx,
                None => self.dense_direction(&nt)?,
            };
            let g = &nt.g;
            let dec: f64 = (0..m).map(|i| -g[i] * dx[i]).sum();
            steps += 1;
            if !(dec > 1e-9) {
                break;
            }
            // The barrier at x: the accepted candidate's value from the step before.
            let f0 = match value {
                Some(f) => f,
                None => self
                    .barrier(&eff, x)
                    .ok_or_else(|| Error::LinAlg("certificate search: lost feasibility".into()))?,
            };
            let mut t = 1.0;
            let mut moved = false;
            for _ in 0..50 {
                let cand: Vec<f64> = (0..m).map(|i| x[i] + t * dx[i]).collect();
                if let Some(f) = self.barrier(&eff, &cand) {
                    if f <= f0 - 0.25 * t * dec {
                        x.copy_from_slice(&cand);
                        value = Some(f);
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
        let Some((level, lmin)) = self.first_level(x)? else {
            return Ok(None);
        };
        let near = lmin + lmin.abs().max(1.0);
        if near < level && self.barrier(&self.effective(near, false), x).is_some() {
            return Ok(Some((near, self.lambda_min(x, near)?)));
        }
        Ok(Some((level, lmin)))
    }

    /// The first feasible level of 1, 16, 256, ... and lambda_min computed there (good to
    /// the digits the subtraction leaves: enough to rank starts).
    pub fn first_level(&self, x: &[f64]) -> Result<Option<(f64, f64)>> {
        let mut level = 1.0;
        for _ in 0..=20 {
            if self.barrier(&self.effective(level, false), x).is_some() {
                return Ok(Some((level, self.lambda_min(x, level)?)));
            }
            level *= 16.0;
        }
        Ok(None)
    }

    /// The smallest lambda at which `x` is strictly feasible, given it is at `level`.
    fn lambda_min(&self, x: &[f64], level: f64) -> Result<f64> {
        let (p, q) = self.unpack(x);
        let s = self.assemble(&self.effective(level, false), &p, &q);
        let lf = cholesky(&s)
            .ok_or_else(|| Error::LinAlg("certificate search: point not feasible".into()))?;
        let top = match self.low_rank_top(lf.as_ref(), &p, &q) {
            Some(top) => top,
            None => self.dense_top(
                lf.as_ref(),
                &self.assemble(&self.effective(level, true), &p, &q),
            )?,
        };
        if !(top > 0.0) {
            return Err(Error::LinAlg(
                "certificate search: the rate does not enter the condition".into(),
            ));
        }
        Ok(level - 1.0 / top)
    }

    /// lambda_max(Y), Y = L^-1 B L^-T, from all k eigenvalues of Y.
    fn dense_top(&self, l: MatRef<'_, f64>, b: &Mat<f64>) -> Result<f64> {
        let mut y = b.clone();
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, y.as_mut(), Par::Seq);
        let mut yt = y.transpose().to_owned();
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, yt.as_mut(), Par::Seq);
        top_eigenvalue(&symmetrized(&yt))
    }

    /// lambda_max(Y) when lambda enters through one piece whose G is a multiple of its F,
    /// B = beta F X F^T (every condition of Table I: beta U1 P U1^T; the scaling problem:
    /// Q): with M = L^-1 F and X = R R^T, Y = beta M X M^T has the nonzero eigenvalues of
    /// beta R^T (M^T M) R, an n x n problem instead of k x k. None when it does not apply
    /// (or X is not positive definite); then [`Problem::dense_top`].
    fn low_rank_top(&self, l: MatRef<'_, f64>, p: &Mat<f64>, q: &[f64]) -> Option<f64> {
        let mut lambda_pieces = self
            .pieces
            .iter()
            .filter(|piece| piece.g.iter().any(|&(_, b, _)| b != 0.0));
        let piece = lambda_pieces.next()?;
        if lambda_pieces.next().is_some()
            || piece.g.iter().any(|&(_, b, j)| b != 0.0 && j != piece.f)
        {
            return None;
        }
        // F X G^T + G X F^T with G = (sum b) F.
        let beta = 2.0 * piece.g.iter().map(|&(_, b, _)| b).sum::<f64>();
        if !(beta > 0.0) {
            return None;
        }
        let mut m = self.blocks.dense(&self.frames[piece.f]);
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(l, m.as_mut(), Par::Seq);
        let mtm = mul(m.transpose(), m.as_ref());
        let r = match piece.var {
            Var::P => cholesky(p)?,
            Var::Q => {
                if !q.iter().all(|&v| v > 0.0) {
                    return None;
                }
                Mat::from_fn(
                    self.n,
                    self.n,
                    |i, j| if i == j { q[i].sqrt() } else { 0.0 },
                )
            }
        };
        let c = mul(mul(r.transpose(), mtm.as_ref()).as_ref(), r.as_ref());
        top_eigenvalue(&symmetrized(&c)).ok().map(|t| beta * t)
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
                // Feasible at lmin is lambda_min < lmin (S grows with lambda): a Cholesky
                // decides each beta, the eigenvalues are computed for the one taken.
                let eff = self.effective(lmin, false);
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

/// 1 - mean(q), the slack of the bound on q; None outside it. The barrier's term
/// -n log(1 - mean(q)) has the gradient 1 / slack in each q_i and the Hessian
/// 1 / (n slack^2) in every pair (q_i, q_j).
fn q_slack(q: &[f64]) -> Option<f64> {
    let slack = 1.0 - q.iter().sum::<f64>() / q.len() as f64;
    (slack > 0.0).then_some(slack)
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
        let mut x = self.pack(&c.p, &c.q);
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

/// The largest eigenvalue of a symmetric matrix (0 for an empty one).
fn top_eigenvalue(a: &Mat<f64>) -> Result<f64> {
    let e = a
        .self_adjoint_eigenvalues(Side::Lower)
        .map_err(|e| Error::LinAlg(format!("certificate search: eigenvalues: {e:?}")))?;
    Ok(e.iter().cloned().fold(0.0, f64::max))
}

fn symmetrized(a: &Mat<f64>) -> Mat<f64> {
    Mat::<f64>::from_fn(a.nrows(), a.ncols(), |i, j| 0.5 * (a[(i, j)] + a[(j, i)]))
}

fn log_det(s: &Mat<f64>) -> Option<f64> {
    let l = cholesky(s)?;
    Some((0..s.nrows()).map(|i| 2.0 * l[(i, i)].ln()).sum())
}

/// The largest singular value of a square matrix.
pub(crate) fn spectral_norm(w: MatRef<'_, f64>) -> Result<f64> {
    let s = w
        .singular_values()
        .map_err(|e| Error::LinAlg(format!("singular values: {e:?}")))?;
    Ok(s.iter().cloned().fold(0.0, f64::max))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::certificates::{Model, Nonlinearity};
    use crate::search::{lmi, Domain};
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_low_rank_top_eigenvalue_is_the_dense_one() {
        // lambda_min from the n x n problem against all k eigenvalues of L^-1 B L^-T, on
        // every condition of Table I and the scaling problem, at feasible points.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut compared = 0;
        for n in [3, 8, 16] {
            let w = Mat::<f64>::from_fn(n, n, |_, _| 0.6 * (rng.random::<f64>() - 0.5));
            let mut problems = vec![lmi::scaling_problem(w.as_ref())];
            for model in [Model::FiringRate, Model::Hopfield] {
                for nl in [Nonlinearity::Mone, Nonlinearity::Cone] {
                    for time in [Domain::Continuous, Domain::Discrete] {
                        problems.push(lmi::condition_problem(w.as_ref(), model, nl, time, 1e6));
                    }
                }
            }
            for problem in &problems {
                let mut x: Vec<f64> = if problem.has_p {
                    packed(n)
                        .map(|(i, j)| if i == j { 0.1 } else { 0.0 })
                        .collect()
                } else {
                    Vec::new()
                };
                x.extend((0..n).map(|i| 0.3 + 0.4 * i as f64 / n as f64));
                let Some((level, _)) = problem.level_of(&x).unwrap() else {
                    continue;
                };
                let (p, q) = problem.unpack(&x);
                let s = problem.assemble(&problem.effective(level, false), &p, &q);
                let l = cholesky(&s).unwrap();
                let b = problem.assemble(&problem.effective(level, true), &p, &q);
                let dense = problem.dense_top(l.as_ref(), &b).unwrap();
                let low = problem.low_rank_top(l.as_ref(), &p, &q).expect("applies");
                assert!(
                    (low - dense).abs() <= 1e-12 * dense,
                    "n {n}: {low} vs {dense}"
                );
                compared += 1;
            }
        }
        assert!(compared >= 20, "{compared}");
        // lambda through a G that is not a multiple of F: the dense path.
        let w = Mat::<f64>::from_fn(3, 3, |i, j| 0.1 * (i + 2 * j) as f64);
        let problem = Problem {
            n: 3,
            frames: vec![Frame(vec![(1.0, 0.0)]), Frame(vec![(0.0, 1.0)])],
            blocks: Blocks::new(w.as_ref()),
            pieces: vec![Piece {
                var: Var::Q,
                f: 0,
                g: vec![(0.0, 0.5, 1)],
            }],
            has_p: false,
            p_bound: f64::INFINITY,
            buffers: Default::default(),
        };
        let l = Mat::<f64>::identity(3, 3);
        assert!(problem
            .low_rank_top(l.as_ref(), &Mat::zeros(0, 0), &[0.5; 3])
            .is_none());
    }
}
