//! The CPU fast path of the equilibrium solvers: the host driver that runs each sample on
//! host slices, in parallel over the batch, around a method's per-sample step
//! ([`HostStep`], kept in the method's own file: `solver/forward.rs`, `solver/anderson.rs`).
//! Every rule is the tensor-op solver's ([`crate::solver`]): the same map, residuals,
//! stopping tests, statistics and Anderson weights, so that both give the same iterates up to rounding; the tensor-op path
//! stays the general case (any device, and Peaceman-Rachford) and the reference this one is
//! tested against. What it saves is the work around the arithmetic: the batched solver makes
//! some twenty candle ops an iteration, and gathers the still active samples' W and history
//! whenever one converges, for about 10^3 floating-point operations a sample.

// Per-sample loops index W, x and the history at once.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;

use crate::activation::Activation;
use crate::cpu::{lane_dot, multiversion, Elem};
use crate::solver::config::SolverConfig;
use crate::solver::rules::StopTest;
use crate::solver::stats::{SampleStatus, SolveStats};
use crate::solver::HostStep;
use candle_core::Tensor;

/// One sample's outcome: its last iterate and statistics.
pub(crate) struct SampleSolve<T> {
    pub x: Vec<T>,
    pub steps: usize,
    pub residual: f64,
    pub status: SampleStatus,
}

/// z <- Psi(z) over a slice, the activation matched once (so that relu is one vector loop).
#[inline(always)]
pub(crate) fn psi_in_place<T: Elem>(act: Activation, z: &mut [T]) {
    match act {
        Activation::Relu => z.iter_mut().for_each(|v| {
            *v = if *v > T::ZERO { *v } else { T::ZERO };
        }),
        Activation::Identity => {}
        _ => z.iter_mut().for_each(|v| *v = psi(act, *v)),
    }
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

/// Solves x = Psi(W x + b) for each sample of W [B, n, n], b [B, n] (row-major host
/// slices), from x0 [B, n] or zeros, with `cfg.method`'s host step; `None` when the method
/// has none ([`HostStep::new`]).
pub(crate) fn solve_samples<T: Elem>(
    w: &[T],
    b: &[T],
    x0: Option<&[T]>,
    (bs, n): (usize, usize),
    act: Activation,
    cfg: &SolverConfig,
) -> Option<Vec<SampleSolve<T>>> {
    HostStep::<T>::new(cfg, n)?;
    Some(
        (0..bs)
            .into_par_iter()
            .map_init(
                || {
                    let step = HostStep::new(cfg, n).expect("checked above");
                    (vec![T::ZERO; n], step)
                },
                |(fx, step), s| {
                    let mut out = SampleSolve {
                        x: x0.map_or_else(|| vec![T::ZERO; n], |x| x[s * n..(s + 1) * n].to_vec()),
                        steps: 0,
                        residual: f64::INFINITY,
                        status: SampleStatus::MaxIter,
                    };
                    let (ws, bv) = (&w[s * n * n..(s + 1) * n * n], &b[s * n..(s + 1) * n]);
                    step.reset();
                    solve_one(ws, bv, n, act, cfg, fx, step, &mut out);
                    out
                },
            )
            .collect(),
    )
}

multiversion! {
    /// One sample's solve from `out.x`, which receives the last iterate and the statistics:
    /// f(x), its residual and the stopping test here, the method's step in `step`.
    fn solve_one<T>(
        w: &[T],
        b: &[T],
        n: usize,
        act: Activation,
        cfg: &SolverConfig,
        fx: &mut [T],
        step: &mut HostStep<T>,
        out: &mut SampleSolve<T>,
    ) {
        let x = &mut out.x;
        let mut stop = StopTest::new();
        // Ends by it = max_iter at the latest, with MaxIter.
        let mut it = 0;
        loop {
            // f(x) = Psi(W x + b).
            for i in 0..n {
                fx[i] = psi(act, b[i] + lane_dot(&w[i * n..(i + 1) * n], x));
            }
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for i in 0..n {
                let d = (fx[i] - x[i]).to_f64();
                let f = fx[i].to_f64();
                num += d * d;
                den += f * f;
            }
            let abs = num.sqrt();
            let r = abs / den.sqrt().max(1e-6);
            if let Some(status) = stop.check(it, abs, r, cfg) {
                out.steps = it;
                out.residual = r;
                out.status = status;
                return;
            }
            step.step(x, fx);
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
    })?
    .ok_or_else(|| candle_core::Error::Msg(format!("{:?} has no host loop", cfg.method)))?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::SolverKind;

    #[test]
    fn a_method_without_a_host_step_is_not_run_as_another() {
        let (w, b) = (vec![0.5f64], vec![1.0f64]);
        for method in [SolverKind::PeacemanRachford, SolverKind::Certified] {
            let cfg = SolverConfig {
                method,
                ..Default::default()
            };
            assert!(HostStep::<f64>::new(&cfg, 1).is_none(), "{method:?}");
            assert!(
                solve_samples(&w, &b, None, (1, 1), Activation::Relu, &cfg).is_none(),
                "{method:?}"
            );
        }
        for method in [SolverKind::ForwardIteration, SolverKind::Anderson] {
            let cfg = SolverConfig {
                method,
                tol: 1e-12,
                ..Default::default()
            };
            let out = solve_samples(&w, &b, None, (1, 1), Activation::Relu, &cfg).unwrap();
            assert_eq!(out[0].status, SampleStatus::Converged, "{method:?}");
            assert!(
                (out[0].x[0] - 2.0).abs() < 1e-10,
                "{method:?}: {}",
                out[0].x[0]
            );
        }
    }
}
