//! The CPU fast path of the equilibrium solvers: forward iteration and Anderson acceleration
//! run per sample on host slices, in parallel over the batch. Every rule is the tensor-op
//! solver's ([`crate::solver`]): the same map, residuals, stopping tests, statistics and
//! Anderson weights, so that both give the same iterates up to rounding; the tensor-op path
//! stays the general case (any device, and Peaceman-Rachford) and the reference this one is
//! tested against. What it saves is the work around the arithmetic: the batched solver makes
//! some twenty candle ops an iteration, and gathers the still active samples' W and history
//! whenever one converges, for about 10^3 floating-point operations a sample.

// Per-sample loops index W, x and the history at once.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;

use crate::activation::Activation;
use crate::cpu::{lane_dot, multiversion, Elem};
use crate::solver::config::{SolverConfig, SolverKind};
use crate::solver::rules::{anderson_weights, StopTest};
use crate::solver::stats::{SampleStatus, SolveStats};
use candle_core::Tensor;

/// One sample's outcome: its last iterate and statistics.
pub(crate) struct SampleSolve<T> {
    pub x: Vec<T>,
    pub steps: usize,
    pub residual: f64,
    pub status: SampleStatus,
}

/// Psi(z) elementwise, as [`Activation::apply`].
#[inline(always)]
pub(crate) fn psi<T: Elem>(act: Activation, z: T) -> T {
    match act {
        Activation::Relu => {
            if z > T::ZERO {
                z
            } else {
                T::ZERO
            }
        }
        Activation::LeakyRelu { slope } => {
            if z > T::ZERO {
                z
            } else {
                T::from_f64(slope) * z
            }
        }
        Activation::Tanh => T::from_f64(z.to_f64().tanh()),
        Activation::Sigmoid => T::from_f64(1.0 / (1.0 + (-z.to_f64()).exp())),
        Activation::Identity => z,
    }
}

/// True when [`solve_samples`] runs `cfg`'s method.
pub(crate) fn supports(cfg: &SolverConfig) -> bool {
    matches!(
        cfg.method,
        SolverKind::ForwardIteration | SolverKind::Anderson
    )
}

/// Solves x = Psi(W x + b) for each sample of W [B, n, n], b [B, n] (row-major host
/// slices), from x0 [B, n] or zeros, with `cfg.method` (forward iteration or Anderson; see
/// [`supports`]).
pub(crate) fn solve_samples<T: Elem>(
    w: &[T],
    b: &[T],
    x0: Option<&[T]>,
    (bs, n): (usize, usize),
    act: Activation,
    cfg: &SolverConfig,
) -> Vec<SampleSolve<T>> {
    (0..bs)
        .into_par_iter()
        .map_init(
            || Scratch::new(n, cfg.anderson_m),
            |sc, s| {
                let mut out = SampleSolve {
                    x: x0.map_or_else(|| vec![T::ZERO; n], |x| x[s * n..(s + 1) * n].to_vec()),
                    steps: 0,
                    residual: f64::INFINITY,
                    status: SampleStatus::MaxIter,
                };
                let (ws, bv) = (&w[s * n * n..(s + 1) * n * n], &b[s * n..(s + 1) * n]);
                solve_one(ws, bv, n, act, cfg, sc, &mut out);
                out
            },
        )
        .collect()
}

/// One thread's buffers: f(x), the damped map, and Anderson's history (the last m iterates
/// and maps, a ring of m rows of n), residuals (f64), Gram matrix and weights.
struct Scratch<T> {
    fx: Vec<T>,
    g: Vec<T>,
    xs: Vec<T>,
    gs: Vec<T>,
    r: Vec<f64>,
    h: Vec<f64>,
    lu: Vec<f64>,
    weights: Vec<f64>,
}

impl<T: Elem> Scratch<T> {
    fn new(n: usize, m: usize) -> Self {
        Scratch {
            fx: vec![T::ZERO; n],
            g: vec![T::ZERO; n],
            xs: vec![T::ZERO; m * n],
            gs: vec![T::ZERO; m * n],
            r: vec![0.0; m * n],
            h: vec![0.0; m * m],
            lu: vec![0.0; m * (m + 1)],
            weights: vec![0.0; m],
        }
    }
}

multiversion! {
    /// One sample's solve from `out.x`, which receives the last iterate and the statistics.
    fn solve_one<T>(
        w: &[T],
        b: &[T],
        n: usize,
        act: Activation,
        cfg: &SolverConfig,
        sc: &mut Scratch<T>,
        out: &mut SampleSolve<T>,
    ) {
        let x = &mut out.x;
        let mut stop = StopTest::new();
        // Anderson's ring: `len` rows, the oldest at `head`.
        let (mut head, mut len) = (0usize, 0usize);
        let m = cfg.anderson_m;
        // Ends by it = max_iter at the latest, with MaxIter.
        let mut it = 0;
        loop {
            // f(x) = Psi(W x + b).
            for i in 0..n {
                sc.fx[i] = psi(act, b[i] + lane_dot(&w[i * n..(i + 1) * n], x));
            }
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for i in 0..n {
                let d = (sc.fx[i] - x[i]).to_f64();
                let f = sc.fx[i].to_f64();
                num += d * d;
                den += f * f;
            }
            let abs = num.sqrt();
            let r = abs / den.sqrt().max(1e-6);
            let status = stop.check(it, abs, r, cfg);
            if let Some(status) = status {
                out.steps = it;
                out.residual = r;
                out.status = status;
                return;
            }
            // The damped map g = (1 - a) x + a f(x).
            let a = cfg.damping;
            if a == 1.0 {
                sc.g.copy_from_slice(&sc.fx);
            } else {
                let (ca, cb) = (T::from_f64(1.0 - a), T::from_f64(a));
                for i in 0..n {
                    sc.g[i] = x[i] * ca + sc.fx[i] * cb;
                }
            }
            if cfg.method != SolverKind::Anderson {
                x.copy_from_slice(&sc.g);
                it += 1;
                continue;
            }
            // Anderson: push (x, g) into the ring (dropping the oldest when full), then mix.
            let slot = if len == m {
                let s = head;
                head = (head + 1) % m;
                s
            } else {
                len += 1;
                (head + len - 1) % m
            };
            sc.xs[slot * n..(slot + 1) * n].copy_from_slice(x);
            sc.gs[slot * n..(slot + 1) * n].copy_from_slice(&sc.g);
            let k = len;
            if k == 1 {
                x.copy_from_slice(&sc.g);
                it += 1;
                continue;
            }
            // Rows in age order (oldest first), as the tensor-op solver stacks them.
            let row = |i: usize| ((head + i) % m) * n;
            for i in 0..k {
                let (o, rr) = (row(i), &mut sc.r[i * n..(i + 1) * n]);
                for j in 0..n {
                    rr[j] = (sc.gs[o + j] - sc.xs[o + j]).to_f64();
                }
            }
            for i in 0..k {
                for j in 0..=i {
                    let v = lane_dot(&sc.r[i * n..(i + 1) * n], &sc.r[j * n..(j + 1) * n]);
                    sc.h[i * k + j] = v;
                    sc.h[j * k + i] = v;
                }
            }
            if !anderson_weights(&sc.h[..k * k], k, cfg.anderson_lam, &mut sc.lu, &mut sc.weights) {
                // A singular or non-finite system: the plain damped step.
                for (i, v) in sc.weights[..k].iter_mut().enumerate() {
                    *v = if i + 1 == k { 1.0 } else { 0.0 };
                }
            }
            // x <- sum_i w_i (beta g_i + (1 - beta) x_i) (x itself is in the ring already).
            let beta = cfg.anderson_beta;
            let (cb, cx) = (T::from_f64(beta), T::from_f64(1.0 - beta));
            x.fill(T::ZERO);
            for i in 0..k {
                let (o, wt) = (row(i), T::from_f64(sc.weights[i]));
                let (gi, xi) = (&sc.gs[o..o + n], &sc.xs[o..o + n]);
                if beta == 1.0 {
                    for j in 0..n {
                        x[j] += wt * gi[j];
                    }
                } else {
                    for j in 0..n {
                        x[j] += wt * (gi[j] * cb + xi[j] * cx);
                    }
                }
            }
            it += 1;
        }
    }
}

/// Every sample of x = Psi(W x + b) on the host loops, from `x0` [B, n]: the equilibria and
/// their statistics.
pub(crate) fn solve_on_host<T: Elem>(
    w: &Tensor,
    b: &Tensor,
    act: Activation,
    cfg: &SolverConfig,
    x0: &Tensor,
) -> candle_core::Result<(Tensor, SolveStats)> {
    let (bs, n) = (w.dims()[0], w.dims()[1]);
    let samples = crate::cpu::with_slices::<T, _>(&[w, b, x0], |s| {
        solve_samples(s[0], s[1], Some(s[2]), (bs, n), act, cfg)
    })?;
    let mut stats = SolveStats::start(bs, false);
    let mut x = Vec::with_capacity(bs * n);
    for (i, sm) in samples.into_iter().enumerate() {
        x.extend_from_slice(&sm.x);
        stats.steps[i] = sm.steps;
        stats.residual[i] = sm.residual;
        stats.status[i] = sm.status;
    }
    Ok((Tensor::from_vec(x, (bs, n), w.device())?, stats))
}
