//! Certified forward iteration and its adjoint on CPU host slices (the method's host loop,
//! beside its tensor-op form in `mod.rs`), per sample and parallel over the batch, with the
//! stopping rule and bounds of [`crate::solver::certified`].

use rayon::prelude::*;

use crate::activation::Activation;
use crate::cpu::{lane_dot, multiversion, Elem};
use crate::error::{Error, Result};
use crate::solver::rules::{CertifiedRule, Verdict};
use crate::solver::stats::{SampleStatus, SolveStats};

/// One sample's outcome of a certified iteration.
pub(crate) struct CertifiedSample<T> {
    pub x: Vec<T>,
    pub steps: usize,
    /// ||f(x) - x|| / max(||f(x)||, 1e-6) at the returned x (Euclidean), as the other solvers.
    pub residual: f64,
    /// The certified bound on ||x - x*||_P / ||x||_P.
    pub error_bound: f64,
    /// The a-priori iteration bound N (infinite when it cannot be given).
    pub apriori: f64,
    pub status: SampleStatus,
}

/// Certified iteration of u <- (1 - a) u + a (h + M u) for one sample, where `apply` computes
/// h + M u into its output (M u = Psi(W u + b) - h for the forward map); `norm` is the
/// certificate's norm of a vector (in f64). Used for the forward map and the adjoint.
#[allow(clippy::too_many_arguments)]
fn iterate<T: Elem>(
    x: &mut [T],
    a: f64,
    gamma: f64,
    tol: f64,
    max_iter: usize,
    mut apply: impl FnMut(&[T], &mut [T]),
    mut norm: impl FnMut(&[T]) -> f64,
    fx: &mut [T],
    d: &mut [T],
) -> CertifiedSample<T> {
    let n = x.len();
    let rule = CertifiedRule { gamma, tol };
    let (ca, cb) = (T::from_f64(1.0 - a), T::from_f64(a));
    let mut delta1 = f64::NAN;
    let mut out = CertifiedSample {
        x: Vec::new(),
        steps: 0,
        residual: f64::INFINITY,
        error_bound: f64::INFINITY,
        apriori: f64::INFINITY,
        status: SampleStatus::MaxIter,
    };
    for k in 1..=max_iter {
        apply(x, fx);
        for i in 0..n {
            let next = if a == 1.0 {
                fx[i]
            } else {
                x[i] * ca + fx[i] * cb
            };
            d[i] = next - x[i];
            x[i] = next;
        }
        let delta = norm(d);
        let size = norm(x);
        if k == 1 {
            delta1 = delta;
        }
        out.steps = k;
        match rule.judge(delta, size) {
            Verdict::Diverged => {
                out.status = SampleStatus::Diverged;
                out.error_bound = f64::NAN;
                break;
            }
            Verdict::Stop(bound) => {
                out.error_bound = bound;
                out.status = SampleStatus::Converged;
                break;
            }
            Verdict::Continue(bound) => out.error_bound = bound,
        }
    }
    // The residual of the returned iterate, as the other solvers report it.
    apply(x, fx);
    let (mut num, mut den) = (0.0f64, 0.0f64);
    for i in 0..n {
        let r = (fx[i] - x[i]).to_f64();
        num += r * r;
        den += fx[i].to_f64() * fx[i].to_f64();
    }
    out.residual = num.sqrt() / den.sqrt().max(1e-6);
    if out.status == SampleStatus::Converged {
        out.apriori = rule.apriori(delta1, norm(x));
    }
    out.x = x.to_vec();
    out
}

multiversion! {
    /// inv = r^-T (row-major n x n); `t` (n) and `piv` (n) are scratch. Compiled for AVX2 +
    /// FMA where the CPU has them (the elimination's fused multiply-adds are otherwise
    /// library calls).
    fn inverse_transpose<T>(inv: &mut [T], r: &[T], t: &mut [T], piv: &mut [usize], n: usize) {
        crate::cpu::small::transpose(inv, r, n);
        crate::cpu::small::invert(inv, t, piv, n);
    }
}

/// The samples' iterates side by side, and their statistics.
pub(crate) fn collect<T: Elem>(samples: Vec<CertifiedSample<T>>) -> (Vec<T>, SolveStats) {
    let mut stats = SolveStats::default();
    let mut x = Vec::with_capacity(samples.first().map_or(0, |s| s.x.len()) * samples.len());
    for sm in samples {
        x.extend_from_slice(&sm.x);
        stats.steps.push(sm.steps);
        stats.residual.push(sm.residual);
        stats.status.push(sm.status);
        stats.fell_back.push(false);
        stats.error_bound.push(sm.error_bound);
        stats.apriori_steps.push(sm.apriori);
    }
    (x, stats)
}

multiversion! {
    /// ||r v||_2 in f64 into `out`, r row-major n x n (compiled for AVX2 + FMA where the CPU
    /// has them: the certified iterations evaluate two of these a step).
    fn metric_norm_into<T>(r: &[T], v: &[T], out: &mut f64) {
        let n = v.len();
        let mut s = 0.0f64;
        for i in 0..n {
            let y = lane_dot(&r[i * n..(i + 1) * n], v).to_f64();
            s += y * y;
        }
        *out = s.sqrt();
    }
}

/// ||r v||_2 in f64, r row-major n x n.
fn metric_norm<T: Elem>(r: &[T], v: &[T]) -> f64 {
    let mut out = 0.0;
    metric_norm_into(r, v, &mut out);
    out
}

/// Solves x = Psi(W x + b) per sample (host slices, row-major) by certified iteration from
/// x0 (zeros when None).
#[allow(clippy::too_many_arguments)]
pub(crate) fn solve_samples<T: Elem>(
    w: &[T],
    b: &[T],
    r: &[T],
    x0: Option<&[T]>,
    (bs, n): (usize, usize),
    act: Activation,
    (step, factor): (&[f64], &[f64]),
    tol: f64,
    max_iter: usize,
) -> Vec<CertifiedSample<T>> {
    (0..bs)
        .into_par_iter()
        .map_init(
            || (vec![T::ZERO; n], vec![T::ZERO; n]),
            |(fx, d), s| {
                let mut x = x0.map_or_else(|| vec![T::ZERO; n], |x| x[s * n..(s + 1) * n].to_vec());
                let (ws, bv, rs) = (
                    &w[s * n * n..(s + 1) * n * n],
                    &b[s * n..(s + 1) * n],
                    &r[s * n * n..(s + 1) * n * n],
                );
                iterate(
                    &mut x,
                    step[s],
                    factor[s],
                    tol,
                    max_iter,
                    |x, fx| {
                        for i in 0..n {
                            fx[i] = crate::cpu::solver::psi(
                                act,
                                bv[i] + lane_dot(&ws[i * n..(i + 1) * n], x),
                            );
                        }
                    },
                    |v| metric_norm(rs, v),
                    fx,
                    d,
                )
            },
        )
        .collect()
}

/// The adjoint u = g + W^T J u per sample by certified iteration in ||u||_{P^-1} = ||r^-T u||,
/// J = diag(`j`) (host slices, row-major). Returns the samples and whether r^T was
/// invertible for all of them (else the norm, hence the certificate, is not defined).
#[allow(clippy::too_many_arguments)]
pub(crate) fn adjoint_samples<T: Elem>(
    w: &[T],
    j: &[T],
    g: &[T],
    r: &[T],
    (bs, n): (usize, usize),
    (step, factor): (&[f64], &[f64]),
    tol: f64,
    max_iter: usize,
) -> Result<Vec<CertifiedSample<T>>> {
    (0..bs)
        .into_par_iter()
        .map_init(
            || (vec![T::ZERO; n], vec![T::ZERO; n]),
            |(fu, d), s| {
                let (ws, js, gs, rs) = (
                    &w[s * n * n..(s + 1) * n * n],
                    &j[s * n..(s + 1) * n],
                    &g[s * n..(s + 1) * n],
                    &r[s * n * n..(s + 1) * n * n],
                );
                // r^-T once: ||u||_{P^-1} = ||r^-T u||_2 (Gauss-Jordan with partial pivoting).
                let mut inv = vec![T::ZERO; n * n];
                let (mut t, mut piv) = (vec![T::ZERO; n], vec![0usize; n]);
                inverse_transpose(&mut inv, rs, &mut t, &mut piv, n);
                if !inv.iter().all(|v| v.to_f64().is_finite()) {
                    return Err(Error::NonFinite {
                        what: "certified adjoint: r^-T (P is singular)",
                    });
                }
                let mut u = gs.to_vec();
                Ok(iterate(
                    &mut u,
                    step[s],
                    factor[s],
                    tol,
                    max_iter,
                    |u, out| {
                        // out = g + W^T (J u): (W^T v)_i = sum_k W_ki v_k.
                        out.copy_from_slice(gs);
                        for k in 0..n {
                            let v = js[k] * u[k];
                            let row = &ws[k * n..(k + 1) * n];
                            for i in 0..n {
                                out[i] += row[i] * v;
                            }
                        }
                    },
                    |v| metric_norm(&inv, v),
                    fu,
                    d,
                ))
            },
        )
        .collect()
}
