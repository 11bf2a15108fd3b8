//! The Newton step of the analytic centering ([`super`]). The constraint is a sum of pieces
//! F X G^T + G X F^T (X = P or diag(q), F a fixed k x n "frame", G a combination of frames
//! whose coefficients may be multiples of lambda). The Newton system is formed from the n x n products F^T V G (V = S^-1): with dS_u the
//! derivative along variable u, the Hessian of -log det S is tr(V dS_u V dS_v) =
//! sum over pieces a, b of 2 [tr(X_u A1 X_v B1) + tr(X_u A2 X_v B2)] with A1 = G_a^T V F_b,
//! B1 = G_b^T V F_a, A2 = G_a^T V G_b, B2 = F_b^T V F_a, and tr(E_ab A E_cd B) = A_bc B_da.
//! That is O(n^4) for the P-P block instead of the O(n^6) of dense constraint matrices;
//! the Newton solve itself is a Cholesky of n (n + 1) / 2 + n unknowns, O(n^6).
//!
//! # Conjugate gradients
//!
//! Where P enters through one piece (the continuous-time conditions: F = U1; the
//! discrete-time MONE conditions and the damped iteration after their two P pieces are
//! merged into one, [`Problem::merged_p`]), the Newton step is found by preconditioned
//! conjugate gradients instead, never forming H: H d is the
//! sum over pairs of pieces of 2 (A1 D_b B1 + A2 D_b B2) (D_b the direction's P or diag(q)),
//! O(n^3) an iteration. The preconditioner is block diagonal: for P the pair's Kronecker
//! term K(X, Y) = 2 tr(X N1 Y N2), N1 = G^T V G, N2 = F^T V F, inverted in O(n^3) by the
//! congruence T with T^T N2 T = I, T^T N1 T = diag(mu) (then N1 D N2 + N2 D N1 = R reads
//! mu_i D~_ij + D~_ij mu_j = (T^T R T)_ij with D = T D~ T^T); for q the Hessian's own Q block.
//! Why it is a good one: with f = V^{1/2} F, g = V^{1/2} G and A = f X g^T, the P-P block is
//! H(X, X) = ||A + A^T||_F^2 = 2 (||A||^2 + <A, A^T>) in [0, 2 K(X, X)], since
//! K(X, X) = 2 ||A||^2 (for any one piece, merged or not). Measured on trained MNIST W(u)
//! (fr_cts_mone): the spectrum of K^-1 H (Q block included) lies in [0.1, 3] but for 1 to 5
//! small outliers near the optimum; CG reaches a relative residual of 1e-3 in about 18
//! iterations (26 for 1e-6). The search stops it at [`PCG_TOL`] = 1e-1: an inexact Newton
//! step (its decrement is a lower bound of the exact one, within a factor 0.1^2 kappa), the
//! line search on the barrier itself keeps every step a descent; in a probe on 16 trained
//! W(u) (the constant changed by hand) 6% more Newton steps than at 1e-3, the same mean
//! rate to 1e-5, 1.7 times faster. Problems whose P pieces cannot be merged form and
//! factor H.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::{Accum, Mat, MatRef, Par, Side};

use super::{
    chol_solve, cholesky, mul, packed, packed_len, packed_pairs, q_slack, row_major, symmetrized,
};
use super::{Eff, Problem, Var};
use crate::error::{Error, Result};

/// Conjugate gradients stop at this preconditioned residual, relative to the first (module
/// docs: an inexact Newton step).
pub(super) const PCG_TOL: f64 = 1e-1;
/// ... or give up after this many iterations (the step is then formed and factored).
const PCG_MAX_ITER: usize = 150;

impl Problem {
    /// What the Newton step at `x` is formed from (the pieces `eff` at the level).
    pub(super) fn newton_system<'a>(&self, eff: &'a [Eff], x: &[f64]) -> Result<Newton<'a>> {
        let (n, m, k) = (self.n, self.nvars(), self.k());
        let np = if self.has_p { packed_len(n) } else { 0 };
        let (p, q) = self.unpack(x);
        let s = self.assemble(eff, &p, &q);
        let ls = cholesky(&s)
            .ok_or_else(|| Error::LinAlg("certificate search: lost feasibility".into()))?;
        let v = chol_solve(&ls, &Mat::<f64>::identity(k, k));
        let bl = &self.blocks;
        let vf: Vec<Mat<f64>> = eff
            .iter()
            .map(|e| bl.times_frame(v.as_ref(), &e.f))
            .collect();
        let vg: Vec<Mat<f64>> = eff
            .iter()
            .map(|e| bl.times_frame(v.as_ref(), &e.g))
            .collect();
        // The bound on tr P: gradient 1 / (kappa slack) in each P_ii, Hessian
        // 1 / (n kappa^2 slack^2) in each pair (P_ii, P_jj).
        let p_curvature = if self.has_p {
            let slack = self.p_slack(&p).ok_or_else(|| {
                Error::LinAlg("certificate search: lost feasibility (P bound)".into())
            })?;
            Some((
                1.0 / (self.p_bound * slack),
                1.0 / (n as f64 * (self.p_bound * slack).powi(2)),
            ))
        } else {
            None
        };
        let mut g = vec![0.0; m];
        // Gradient of -log det S: -2 tr(X_u G_a^T V F_a).
        for (a, e) in eff.iter().enumerate() {
            let mga = bl.frame_t_times(&e.g, vf[a].as_ref());
            add_dual(&mut g, e.var, &mga, -2.0, n, np);
        }
        let slack = q_slack(&q).ok_or_else(|| {
            Error::LinAlg("certificate search: lost feasibility (q bound)".into())
        })?;
        for i in 0..n {
            g[np + i] += 1.0 / slack;
        }
        if let Some((gradient, _)) = p_curvature {
            for i in 0..n {
                g[diagonal(i, n)] += gradient;
            }
        }
        Ok(Newton {
            eff,
            vf,
            vg,
            q_curvature: 1.0 / (n as f64 * slack * slack),
            p_curvature,
            g,
        })
    }

    /// The Newton step from the Hessian formed and factored (module docs).
    pub(super) fn dense_direction(&self, nt: &Newton<'_>) -> Result<Vec<f64>> {
        let g = &nt.g;
        let n = self.n;
        let np = if self.has_p { packed_len(n) } else { 0 };
        let m = self.nvars();
        let pairs = if self.has_p {
            packed_pairs(n)
        } else {
            Vec::new()
        };
        // The Hessian's upper triangle row by row, which is its lower triangle column by
        // column: what the in-place Cholesky reads. Allocated once per problem.
        let mut buffers = self.buffers.borrow_mut();
        let (h, l) = &mut *buffers;
        h.resize(m * m, 0.0);
        l.resize(m * m, 0.0);
        // add_pp assigns the P-P block; the rows' P-Q part and the Q rows are summed into.
        for u in 0..np {
            h[u * m + np..(u + 1) * m].iter_mut().for_each(|v| *v = 0.0);
        }
        h[np * m..].iter_mut().for_each(|v| *v = 0.0);
        let (eff, vf, vg) = (nt.eff, &nt.vf, &nt.vg);
        // Hessian: sum over ordered pairs of pieces (the P-P products gathered for one pass).
        let mut pp: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
        for (a, ea) in eff.iter().enumerate() {
            for (b, eb) in eff.iter().enumerate() {
                if ea.var == Var::Q && eb.var == Var::P {
                    continue; // the P-Q block is mirrored from (P, Q) pairs
                }
                let bl = &self.blocks;
                let a1 = row_major(&bl.frame_t_times(&ea.g, vf[b].as_ref()));
                let b1 = row_major(&bl.frame_t_times(&eb.g, vf[a].as_ref()));
                let a2 = row_major(&bl.frame_t_times(&ea.g, vg[b].as_ref()));
                let b2 = row_major(&bl.frame_t_times(&eb.f, vf[a].as_ref()));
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
        let bound = nt.q_curvature;
        for i in 0..n {
            for j in i..n {
                h[(np + i) * m + np + j] += bound;
            }
        }
        if self.has_p {
            add_pp(h, &pp, n, m);
        }
        if let Some((_, curvature)) = nt.p_curvature {
            for i in 0..n {
                for j in i..n {
                    h[diagonal(i, n) * m + diagonal(j, n)] += curvature;
                }
            }
        }
        let mut dx: Vec<f64> = g.iter().map(|v| -v).collect();
        l.copy_from_slice(h);
        let lm = faer::MatMut::from_column_major_slice_mut(l, m, m);
        let mut mem = MemBuffer::new(
            faer::linalg::cholesky::llt::factor::cholesky_in_place_scratch::<f64>(
                m,
                Par::Seq,
                Default::default(),
            ),
        );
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
        Ok(dx)
    }

    /// The Newton step by conjugate gradients, for a problem with one P piece F P G^T +
    /// G P F^T, preconditioned by that piece's Kronecker term (module docs, "Conjugate
    /// gradients"); None where it does not apply or does not converge (then the step is
    /// formed and factored).
    pub(super) fn pcg_direction(&self, nt: &Newton<'_>, tol: f64) -> Result<Option<Vec<f64>>> {
        let g = &nt.g;
        let n = self.n;
        let np = packed_len(n);
        let m = self.nvars();
        let p_pieces: Vec<usize> = (0..nt.eff.len())
            .filter(|&a| nt.eff[a].var == Var::P)
            .collect();
        if !self.has_p || p_pieces.len() != 1 {
            return Ok(None);
        }
        let a = p_pieces[0];
        let e = &nt.eff[a];
        // P-P preconditioner: X -> N1 X N2 + N2 X N1 with N1 = G^T V G, N2 = F^T V F, by
        // the congruence T with T^T N2 T = I, T^T N1 T = diag(mu).
        let bl = &self.blocks;
        let n2 = bl.frame_t_times(&e.f, nt.vf[a].as_ref());
        let n1 = bl.frame_t_times(&e.g, nt.vg[a].as_ref());
        let Some(l2) = cholesky(&symmetrized(&n2)) else {
            return Ok(None);
        };
        let mut c = symmetrized(&n1);
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            l2.as_ref(),
            c.as_mut(),
            Par::Seq,
        );
        let mut c = c.transpose().to_owned();
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            l2.as_ref(),
            c.as_mut(),
            Par::Seq,
        );
        let Ok(evd) = symmetrized(&c).self_adjoint_eigen(Side::Lower) else {
            return Ok(None);
        };
        let mu: Vec<f64> = (0..n).map(|i| evd.S()[i]).collect();
        if !mu.iter().all(|&v| v > 0.0 && v.is_finite()) {
            return Ok(None);
        }
        // T = L2^-T U.
        let mut t = evd.U().to_owned();
        faer::linalg::triangular_solve::solve_upper_triangular_in_place(
            l2.transpose(),
            t.as_mut(),
            Par::Seq,
        );
        // The Hessian's n x n factors for each ordered pair of pieces (module docs):
        // H(X_u, X_v) = sum 2 [tr(X_u A1 X_v B1) + tr(X_u A2 X_v B2)].
        struct Pair {
            a: Var,
            b: Var,
            m: [Mat<f64>; 4],
        }
        let mut pairs = Vec::new();
        for (ai, ea) in nt.eff.iter().enumerate() {
            for (bi, eb) in nt.eff.iter().enumerate() {
                pairs.push(Pair {
                    a: ea.var,
                    b: eb.var,
                    m: [
                        bl.frame_t_times(&ea.g, nt.vf[bi].as_ref()),
                        bl.frame_t_times(&eb.g, nt.vf[ai].as_ref()),
                        bl.frame_t_times(&ea.g, nt.vg[bi].as_ref()),
                        bl.frame_t_times(&eb.f, nt.vf[ai].as_ref()),
                    ],
                });
            }
        }
        // Q-Q preconditioner: the Hessian's Q block itself (n x n).
        let mut hqq = Mat::<f64>::zeros(n, n);
        for pr in pairs.iter().filter(|p| p.a == Var::Q && p.b == Var::Q) {
            let [a1, b1, a2, b2] = &pr.m;
            for kk in 0..n {
                for l in 0..n {
                    hqq[(kk, l)] += 2.0 * (a1[(kk, l)] * b1[(l, kk)] + a2[(kk, l)] * b2[(l, kk)]);
                }
            }
        }
        let bound = nt.q_curvature;
        for i in 0..n {
            for j in 0..n {
                hqq[(i, j)] += bound;
            }
        }
        let Some(lq) = cholesky(&symmetrized(&hqq)) else {
            return Ok(None);
        };
        let precondition = |r: &[f64]| -> Vec<f64> {
            let rm = unpack_dual(&r[..np], n);
            let mut d = mul(mul(t.transpose(), rm.as_ref()).as_ref(), t.as_ref());
            for i in 0..n {
                for j in 0..n {
                    d[(i, j)] /= mu[i] + mu[j];
                }
            }
            let d = mul(mul(t.as_ref(), d.as_ref()).as_ref(), t.transpose());
            let mut out = pack_primal(&d);
            let rq = Mat::<f64>::from_fn(n, 1, |i, _| r[np + i]);
            let zq = chol_solve(&lq, &rq);
            out.extend((0..n).map(|i| zq[(i, 0)]));
            out
        };
        // H d from the pair factors: O(n^3) a pair (O(n^2) where both the output and the
        // input are Q's diagonal) instead of the O(n^4) entries of H.
        let hessian = |d: &[f64]| -> Vec<f64> {
            let (dp, dq) = self.unpack(d);
            let mut out_p = Mat::<f64>::zeros(n, n);
            let mut out_q = vec![0.0; n];
            for pr in &pairs {
                for (x, y) in [(&pr.m[0], &pr.m[1]), (&pr.m[2], &pr.m[3])] {
                    // X D_b, D_b the direction's P or diag(q).
                    let xd = match pr.b {
                        Var::P => mul(x.as_ref(), dp.as_ref()),
                        Var::Q => Mat::<f64>::from_fn(n, n, |i, k| x[(i, k)] * dq[k]),
                    };
                    match pr.a {
                        Var::P => faer::linalg::matmul::matmul(
                            out_p.as_mut(),
                            Accum::Add,
                            xd.as_ref(),
                            y.as_ref(),
                            2.0,
                            Par::Seq,
                        ),
                        // Only the diagonal of X D_b Y is needed.
                        Var::Q => {
                            for (i, o) in out_q.iter_mut().enumerate() {
                                *o += 2.0 * (0..n).map(|k| xd[(i, k)] * y[(k, i)]).sum::<f64>();
                            }
                        }
                    }
                }
            }
            let mut out = vec![0.0; m];
            add_dual(&mut out, Var::P, &out_p, 1.0, n, np);
            let bound_dq = bound * dq.iter().sum::<f64>();
            for i in 0..n {
                out[np + i] = out_q[i] + bound_dq;
            }
            if let Some((_, curvature)) = nt.p_curvature {
                let trace: f64 = (0..n).map(|i| dp[(i, i)]).sum();
                for i in 0..n {
                    out[diagonal(i, n)] += curvature * trace;
                }
            }
            out
        };
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let mut x = vec![0.0; m];
        let mut r: Vec<f64> = g.iter().map(|v| -v).collect();
        let mut zr = precondition(&r);
        let mut dir = zr.clone();
        let mut rz = dot(&r, &zr);
        let target = tol * tol * rz;
        for _ in 0..PCG_MAX_ITER {
            let hd = hessian(&dir);
            let curvature = dot(&dir, &hd);
            if !(curvature > 0.0) {
                return Ok(None);
            }
            let alpha = rz / curvature;
            for i in 0..m {
                x[i] += alpha * dir[i];
                r[i] -= alpha * hd[i];
            }
            zr = precondition(&r);
            let rz_next = dot(&r, &zr);
            if rz_next <= target {
                return Ok(Some(x));
            }
            let beta = rz_next / rz;
            rz = rz_next;
            for i in 0..m {
                dir[i] = zr[i] + beta * dir[i];
            }
        }
        Ok(None)
    }
}

/// What one Newton step is formed from: the pieces at the level, V F and V G of each piece
/// (V = S^-1), the curvatures of the bounds on q and tr P, and the gradient.
pub(super) struct Newton<'a> {
    eff: &'a [Eff],
    vf: Vec<Mat<f64>>,
    vg: Vec<Mat<f64>>,
    /// The Hessian of the q bound's barrier term in each pair (q_i, q_j).
    q_curvature: f64,
    /// The bound on tr P: its gradient in each P_ii and its Hessian in each pair
    /// (P_ii, P_jj) (None without P).
    p_curvature: Option<(f64, f64)>,
    /// The gradient.
    pub(super) g: Vec<f64>,
}

/// out += coef tr(X_u M) for the variables u of `var`: M_ii for q_i and P_ii, M_ij + M_ji
/// for P_ij (i < j): a derivative in the packed coordinates.
fn add_dual(out: &mut [f64], var: Var, m: &Mat<f64>, coef: f64, n: usize, np: usize) {
    match var {
        Var::P => {
            let mut u = 0;
            for i in 0..n {
                for j in i..n {
                    out[u] += coef
                        * if i == j {
                            m[(i, i)]
                        } else {
                            m[(i, j)] + m[(j, i)]
                        };
                    u += 1;
                }
            }
        }
        Var::Q => {
            for i in 0..n {
                out[np + i] += coef * m[(i, i)];
            }
        }
    }
}

/// The symmetric R with tr(X_u R) = r_u (the inverse of [`add_dual`] on symmetric R).
fn unpack_dual(r: &[f64], n: usize) -> Mat<f64> {
    let mut m = Mat::<f64>::zeros(n, n);
    for (u, (i, j)) in packed(n).enumerate() {
        let v = if i == j { r[u] } else { 0.5 * r[u] };
        m[(i, j)] = v;
        m[(j, i)] = v;
    }
    m
}

/// The packed upper triangle of a symmetric matrix (its average with the transpose).
fn pack_primal(d: &Mat<f64>) -> Vec<f64> {
    packed(d.nrows())
        .map(|(i, j)| 0.5 * (d[(i, j)] + d[(j, i)]))
        .collect()
}

fn scaled(a: &[f64], c: f64) -> Vec<f64> {
    a.iter().map(|v| c * v).collect()
}

/// The packed index of P_ii: row i of the packed upper triangle starts at
/// i n - i (i - 1) / 2.
fn diagonal(i: usize, n: usize) -> usize {
    i * n - i * i.saturating_sub(1) / 2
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
            // v = (k, l) >= (i, j) in the packed order; row k starts at (k, k).
            for k in i..n {
                let first = if k == i { j } else { k };
                let vk = diagonal(k, n) - k;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::certificates::{Model, Nonlinearity};
    use crate::search::{lmi, Domain};
    use rand::{Rng, SeedableRng};

    /// A strictly feasible point of fr_cts_mone for a random W, and its level.
    fn problem_and_point(n: usize, seed: u64) -> (Problem, Vec<f64>, f64) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let s = 1.5 * 3f64.sqrt() / (n as f64).sqrt();
        let w = Mat::<f64>::from_fn(n, n, |_, _| s * (2.0 * rng.random::<f64>() - 1.0));
        let problem = lmi::condition_problem(
            w.as_ref(),
            Model::FiringRate,
            Nonlinearity::Mone,
            Domain::Continuous,
            1e6,
        );
        // A P with off-diagonal entries and an uneven q, so that every block of H is used.
        let a = Mat::<f64>::from_fn(n, n, |_, _| rng.random::<f64>() - 0.5);
        let p = &a * a.transpose() * (0.1 / n as f64) + Mat::<f64>::identity(n, n) * 0.05;
        let mut x: Vec<f64> = packed_pairs(n)
            .into_iter()
            .map(|(i, j)| p[(i, j)])
            .collect();
        x.extend((0..n).map(|_| 0.2 + 0.6 * rng.random::<f64>()));
        let (level, _) = problem
            .level_of(&x)
            .unwrap()
            .expect("feasible at some level");
        (problem, x, level)
    }

    /// The Newton system's gradient and Hessian (the bounds on mean(q) and tr P included)
    /// against central differences of the barrier itself, with the P bound close enough to
    /// matter.
    #[test]
    fn the_newton_system_is_the_barrier_s_derivatives() {
        for (n, seed) in [(3, 4), (6, 5)] {
            let (mut problem, x, level) = problem_and_point(n, seed);
            let (p, q) = problem.unpack(&x);
            let trace: f64 = (0..n).map(|i| p[(i, i)]).sum();
            problem.p_bound = 2.0 * trace / n as f64; // tr P / (n kappa) = 1/2
            assert!((q.iter().sum::<f64>() / n as f64) > 0.3);
            let eff = problem.effective(level, false);
            let nt = problem.newton_system(&eff, &x).unwrap();
            let dx = problem.dense_direction(&nt).unwrap();
            let phi = |t: f64| {
                let y: Vec<f64> = x.iter().zip(&dx).map(|(a, d)| a + t * d).collect();
                problem.barrier(&eff, &y).expect("inside")
            };
            let scale = dx.iter().map(|v| v.abs()).fold(0.0, f64::max);
            let h = 1e-4 / scale;
            let slope: f64 = nt.g.iter().zip(&dx).map(|(g, d)| g * d).sum();
            let fd_slope = (phi(h) - phi(-h)) / (2.0 * h);
            assert!(
                (fd_slope - slope).abs() <= 1e-6 * slope.abs(),
                "n {n}: slope {slope} vs {fd_slope}"
            );
            // dx = -H^-1 g, so the curvature along dx is dx^T H dx = -g^T dx.
            let fd_curvature = (phi(h) - 2.0 * phi(0.0) + phi(-h)) / (h * h);
            assert!(
                (fd_curvature + slope).abs() <= 1e-4 * slope.abs(),
                "n {n}: curvature {} vs {fd_curvature}",
                -slope
            );
        }
    }

    #[test]
    fn conjugate_gradient_steps_match_the_factored_ones() {
        for (n, seed) in [(3, 1), (6, 2), (10, 3)] {
            let (problem, x, level) = problem_and_point(n, seed);
            let eff = problem.effective(level, false);
            let nt = problem.newton_system(&eff, &x).unwrap();
            let dense = problem.dense_direction(&nt).unwrap();
            let norm = dense.iter().map(|v| v * v).sum::<f64>().sqrt();
            let err = |dx: &[f64]| {
                dx.iter()
                    .zip(&dense)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>()
                    .sqrt()
                    / norm
            };
            let tight = problem
                .pcg_direction(&nt, 1e-12)
                .unwrap()
                .expect("converges");
            assert!(err(&tight) < 1e-8, "n {n}: {}", err(&tight));
            // At the search's own tolerance: a descent direction whose decrement is below the
            // exact one (CG from zero underestimates it: -g^T x_k = x_k^T H x_k) and within
            // a factor 0.1^2 kappa of it (kappa of the preconditioned H, about 30 here).
            let loose = problem
                .pcg_direction(&nt, PCG_TOL)
                .unwrap()
                .expect("converges");
            let dec = |dx: &[f64]| -> f64 { dx.iter().zip(&nt.g).map(|(d, g)| -d * g).sum() };
            assert!(
                dec(&loose) > 0.5 * dec(&dense) && dec(&loose) <= dec(&dense) * (1.0 + 1e-9),
                "n {n}: {} vs {}",
                dec(&loose),
                dec(&dense)
            );
        }
    }

    #[test]
    fn p_in_two_pieces_over_two_frames_is_merged_into_one() {
        // fr_disc_mone, h_disc_mone and the damped iteration: P in two pieces over two
        // frames. Merged, S is the same and the conjugate-gradient step (tight) is the
        // factored step of the pieces as given.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let n = 5;
        let w = Mat::<f64>::from_fn(n, n, |_, _| 0.3 * (rng.random::<f64>() - 0.5));
        let problems = [
            lmi::condition_problem(
                w.as_ref(),
                Model::FiringRate,
                Nonlinearity::Mone,
                Domain::Discrete,
                1e6,
            ),
            lmi::condition_problem(
                w.as_ref(),
                Model::Hopfield,
                Nonlinearity::Mone,
                Domain::Discrete,
                1e6,
            ),
            lmi::damped_problem(w.as_ref(), 0.4, 1e6),
        ];
        for problem in &problems {
            let mut x: Vec<f64> = packed_pairs(n)
                .into_iter()
                .map(|(i, j)| if i == j { 0.1 } else { 0.01 })
                .collect();
            x.extend(vec![0.5; n]);
            let (level, _) = problem.level_of(&x).unwrap().unwrap();
            let (p, q) = problem.unpack(&x);
            let eff = problem.effective(level, false);
            let merged = problem.newton_pieces(&eff, level).expect("merged");
            assert_eq!(merged.iter().filter(|e| e.var == Var::P).count(), 1);
            let a = problem.assemble(&eff, &p, &q);
            let b = problem.assemble(&merged, &p, &q);
            assert!((&a - &b).norm_max() <= 1e-14 * a.norm_max());
            let dense = problem
                .dense_direction(&problem.newton_system(&eff, &x).unwrap())
                .unwrap();
            let nt = problem.newton_system(&merged, &x).unwrap();
            let cg = problem
                .pcg_direction(&nt, 1e-12)
                .unwrap()
                .expect("converges");
            let err = cg
                .iter()
                .zip(&dense)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>();
            let norm = dense.iter().map(|v| v * v).sum::<f64>();
            assert!(err.sqrt() <= 1e-8 * norm.sqrt(), "{}", (err / norm).sqrt());
            // Unmerged, P is in two pieces: no conjugate gradients.
            let nt = problem.newton_system(&eff, &x).unwrap();
            assert!(problem.pcg_direction(&nt, PCG_TOL).unwrap().is_none());
            // Not merged at a level where the scales differ by more than 1e6.
            assert!(problem.merged_p(1e12).is_none());
        }
        // Two P pieces whose C is positive definite (no f g^T + g f^T form): not merged.
        let mut problem = lmi::damped_problem(w.as_ref(), 0.4, 1e6);
        for piece in problem.pieces.iter_mut().filter(|p| p.var == Var::P) {
            for g in piece.g.iter_mut() {
                g.0 = g.0.abs() + 0.1;
            }
        }
        assert!(problem.merged_p(1.0).is_none());
    }
}
