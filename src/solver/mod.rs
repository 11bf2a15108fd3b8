//! Equilibrium solvers for x = Psi(W x + b), batched, with per-sample stopping.
//!
//! Five methods behind one interface ([`solve`]), one file each: damped forward iteration
//! (`forward.rs`), Peaceman-Rachford splitting (`peaceman_rachford.rs`, the reference's
//! method), Anderson acceleration (`anderson.rs`), limited-memory Broyden (`broyden.rs`,
//! bounded memory) and certified forward iteration
//! ([`certified`]); their configuration is [`config`], the rules they share `rules.rs`. All
//! stop each sample on its own relative residual ||f(x) - x|| / max(||f(x)||, 1e-6),
//! f(x) = Psi(W x + b): converged samples leave the batch and stop costing work. Every sample
//! ends with a [`SampleStatus`]; NaN, divergence and stalls are reported there, never hidden.
//!
//! A method's file holds its tensor-op step (a `Method`) and, where it has one, its step on
//! one sample's host slices; this file registers both (`tensor_method`, `HostStep`, the only
//! matches on [`SolverKind`]) and runs the loop around them. With [`Backend::Auto`] on the
//! CPU (f32 / f64, no graph to differentiate), methods with a host step run per sample on
//! host slices, parallel over the batch, with the same rules (the driver is `cpu::solver`);
//! [`solve_with_ops`] is the tensor-op path, which every device and every method uses.

use std::collections::VecDeque;

use candle_core::{DType, Tensor};

use crate::activation::Activation;
use crate::backend::Backend;
use crate::error::{check_float, check_shape, Error, Result};

mod anderson;
mod broyden;
pub mod certified;
pub mod config;
mod forward;
mod peaceman_rachford;
pub mod reference;
pub(crate) mod rules;
pub(crate) mod stats;
pub(crate) mod verify;

use anderson::Anderson;
use broyden::Broyden;
pub use certified::Contraction;
pub use config::{CertificateSource, Fallback, SolverConfig, SolverKind};
use forward::ForwardIteration;
use peaceman_rachford::PeacemanRachford;
pub use reference::{check_bounds, BoundCheck};
pub(crate) use rules::{residuals, StopTest};
pub use rules::{tolerance_floor, unit_roundoff};
pub use stats::{SampleStatus, SolveStats};

/// A batch of fixed-point problems x = Psi(W x + b): W [B, n, n], b [B, n].
#[derive(Debug, Clone)]
pub struct Equilibrium {
    /// Synaptic matrices, [B, n, n].
    pub w: Tensor,
    /// Biases (input terms), [B, n].
    pub b: Tensor,
    /// The MONE activation Psi.
    pub activation: Activation,
    /// A proof that the (damped) map contracts, for [`SolverKind::Certified`].
    pub contraction: Option<Contraction>,
    /// CPU host loops or tensor ops ([`Equilibrium::with_backend`]).
    pub backend: Backend,
}

pub(crate) fn matvec(w: &Tensor, x: &Tensor) -> candle_core::Result<Tensor> {
    w.matmul(&x.unsqueeze(2)?)?.squeeze(2)
}

impl Equilibrium {
    /// Checks shapes, dtypes and finiteness: W must be [B, n, n] and b [B, n], both f32 or
    /// both f64, without NaN or Inf. Solves on the default backend ([`Equilibrium::new_on`]
    /// chooses).
    pub fn new(w: Tensor, b: Tensor, activation: Activation) -> Result<Self> {
        Self::new_on(w, b, activation, Backend::default())
    }

    /// [`Equilibrium::new`], checked and solved on `backend`.
    pub fn new_on(w: Tensor, b: Tensor, activation: Activation, backend: Backend) -> Result<Self> {
        activation.validate()?;
        check_float("equilibrium: W", &w)?;
        let (bs, n) = match w.dims() {
            &[bs, n, m] if n == m => (bs, n),
            d => {
                return Err(Error::Shape {
                    what: "equilibrium: W",
                    expected: "[batch, n, n]".into(),
                    actual: d.to_vec(),
                })
            }
        };
        check_shape("equilibrium: b", &b, &[Some(bs), Some(n)], || {
            format!("[{bs}, {n}]")
        })?;
        if b.dtype() != w.dtype() {
            return Err(Error::DType {
                what: "equilibrium: b",
                expected: "the dtype of W",
                actual: b.dtype(),
            });
        }
        crate::error::check_finite("equilibrium: W", &w, backend)?;
        crate::error::check_finite("equilibrium: b", &b, backend)?;
        Ok(Equilibrium {
            w,
            b,
            activation,
            contraction: None,
            backend,
        })
    }

    /// Solves with `backend` (the CPU host loops where they apply, or tensor ops only).
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = backend;
        self
    }

    /// Attaches a contraction certificate (needed by [`SolverKind::Certified`]).
    pub fn with_contraction(mut self, c: Contraction) -> Result<Self> {
        c.check(self.batch(), self.dim())?;
        self.contraction = Some(c);
        Ok(self)
    }

    /// Batch size.
    pub fn batch(&self) -> usize {
        self.w.dims()[0]
    }

    /// State dimension n.
    pub fn dim(&self) -> usize {
        self.w.dims()[1]
    }

    /// W x + b.
    pub fn preactivation(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        matvec(&self.w, x)? + &self.b
    }

    /// f(x) = Psi(W x + b).
    pub fn map(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.activation.apply(&self.preactivation(x)?)
    }

    fn select(&self, idx: &Tensor) -> candle_core::Result<Self> {
        Ok(Equilibrium {
            w: self.w.index_select(idx, 0)?,
            b: self.b.index_select(idx, 0)?,
            activation: self.activation,
            contraction: match &self.contraction {
                Some(c) => Some(
                    c.select(idx)
                        .map_err(|e| candle_core::Error::Msg(e.to_string()))?,
                ),
                None => None,
            },
            backend: self.backend,
        })
    }
}

trait Method {
    fn step(&mut self, prob: &Equilibrium, x: &Tensor, fx: &Tensor) -> Result<Tensor>;
    fn select(&mut self, idx: &Tensor) -> Result<()>;
}

/// Solves x = Psi(W x + b) for every sample, starting from `x0` (zeros when None).
///
/// Inputs are used as given (detach them first if they carry a graph and the solve is not
/// meant to be differentiated: only detached f32 / f64 CPU problems take the fast host loops
/// of forward iteration and Anderson). Returns the equilibria [B, n] and per-sample
/// statistics.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use contractive_deq::{solver::{solve, Equilibrium, SolverConfig, SolverKind}, Activation};
/// let w = Tensor::new(&[[[0.5f64, 0.0], [0.0, 0.5]]], &Device::Cpu)?;
/// let b = Tensor::new(&[[1.0f64, -1.0]], &Device::Cpu)?;
/// let prob = Equilibrium::new(w, b, Activation::Relu)?;
/// let cfg = SolverConfig { method: SolverKind::ForwardIteration, tol: 1e-10, max_iter: 200, ..Default::default() };
/// let (x, stats) = solve(&prob, &cfg, None)?;
/// assert!((x.to_vec2::<f64>()?[0][0] - 2.0).abs() < 1e-8); // x = 0.5 x + 1
/// assert_eq!(stats.converged_fraction(), 1.0);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
pub fn solve(
    problem: &Equilibrium,
    cfg: &SolverConfig,
    x0: Option<&Tensor>,
) -> Result<(Tensor, SolveStats)> {
    solve_impl(problem, cfg, x0, problem.backend)
}

/// [`solve`] composed of candle tensor ops only (any device): the general case, and the
/// reference the CPU fast path (forward iteration and Anderson on f32 / f64 CPU tensors, per
/// sample on host slices) is tested against.
pub fn solve_with_ops(
    problem: &Equilibrium,
    cfg: &SolverConfig,
    x0: Option<&Tensor>,
) -> Result<(Tensor, SolveStats)> {
    solve_impl(problem, cfg, x0, Backend::TensorOps)
}

fn solve_impl(
    problem: &Equilibrium,
    cfg: &SolverConfig,
    x0: Option<&Tensor>,
    backend: Backend,
) -> Result<(Tensor, SolveStats)> {
    let (x, mut stats) = solve_once(problem, cfg, x0, backend)?;
    let Some(method) = cfg.fallback.kind().filter(|m| *m != cfg.method) else {
        return Ok((x, stats));
    };
    let failed: Vec<usize> = (0..stats.len())
        .filter(|&i| stats.status[i] != SampleStatus::Converged)
        .collect();
    if failed.is_empty()
        || (method == SolverKind::PeacemanRachford
            && problem.activation.scaled_prox(&x, cfg.alpha).is_none())
    {
        return Ok((x, stats));
    }
    let idx = Tensor::from_vec(
        failed.iter().map(|&i| i as u32).collect::<Vec<_>>(),
        failed.len(),
        problem.w.device(),
    )?;
    let sub = problem.select(&idx)?;
    let second = SolverConfig {
        method,
        fallback: Fallback::None,
        ..*cfg
    };
    let (xf, sf) = solve_once(&sub, &second, None, backend)?;
    let mut rows: Vec<Tensor> = (0..stats.len())
        .map(|i| x.get(i))
        .collect::<candle_core::Result<_>>()?;
    for (k, &i) in failed.iter().enumerate() {
        stats.fell_back[i] = true;
        stats.steps[i] += sf.steps[k];
        let better =
            sf.status[k] == SampleStatus::Converged || !(sf.residual[k] >= stats.residual[i]);
        if better && sf.residual[k].is_finite() {
            rows[i] = xf.get(k)?;
            stats.residual[i] = sf.residual[k];
            stats.status[i] = sf.status[k];
            stats.error_bound[i] = sf.error_bound[k];
            stats.apriori_steps[i] = sf.apriori_steps[k];
        }
    }
    Ok((Tensor::stack(&rows, 0)?, stats))
}

/// One solve with `cfg.method`, no fallback; on the CPU host loops where `backend` allows.
fn solve_once(
    problem: &Equilibrium,
    cfg: &SolverConfig,
    x0: Option<&Tensor>,
    backend: Backend,
) -> Result<(Tensor, SolveStats)> {
    cfg.validate()?;
    let (bs, n) = (problem.batch(), problem.dim());
    if bs == 0 {
        return Ok((
            Tensor::zeros((0, n), problem.w.dtype(), problem.w.device())?,
            SolveStats::default(),
        ));
    }
    let mut x = match x0 {
        Some(x0) => {
            check_shape("solver: initial point", x0, &[Some(bs), Some(n)], || {
                format!("[{bs}, {n}]")
            })?;
            x0.to_dtype(problem.w.dtype())?
        }
        None => Tensor::zeros((bs, n), problem.w.dtype(), problem.w.device())?,
    };
    if cfg.method == SolverKind::Certified {
        let Some(cert) = &problem.contraction else {
            return Err(Error::Config {
                field: "solver.method",
                reason: "certified forward iteration needs a contraction certificate of the problem (a layer provides one: a discrete-time parameterization, or the certified step of a continuous-time one with c > 0)".into(),
            });
        };
        let (x, mut stats) = if backend.cpu_kernels(&problem.w) {
            match problem.w.dtype() {
                DType::F32 => certified::solve_on_host::<f32>(problem, cert, cfg, &x),
                _ => certified::solve_on_host::<f64>(problem, cert, cfg, &x),
            }
        } else {
            certified::solve_with_ops(problem, cert, cfg, x)
        }?;
        // The loop's bound assumes exact steps: prove it for the iterate returned.
        verify::prove_bounds(problem, cert, cfg.tol, &x, &mut stats)?;
        return Ok((x, stats));
    }
    // The host loops carry no graph: a solve meant to be differentiated (inputs on a graph)
    // stays on the tensor ops.
    if backend.cpu_kernels(&problem.w)
        && !crate::cpu::needs_grad(&problem.w)
        && !crate::cpu::needs_grad(&problem.b)
        && HostStep::<f32>::new(cfg, 0).is_some()
    {
        return match problem.w.dtype() {
            DType::F32 => host::<f32>(problem, cfg, &x),
            _ => host::<f64>(problem, cfg, &x),
        };
    }
    let mut prob = problem.clone();
    let mut method = tensor_method(cfg, &prob, &mut x)?;
    let mut stats = SolveStats::start(bs, false);
    let mut stop = vec![StopTest::new(); bs];
    let mut active: Vec<usize> = (0..bs).collect();
    let mut rows: Vec<Option<Tensor>> = vec![None; bs];
    for it in 0..=cfg.max_iter {
        let fx = prob.map(&x)?;
        let (abs, res) = residuals(&x, &fx)?;
        let mut keep = Vec::with_capacity(active.len());
        for (j, &s) in active.iter().enumerate() {
            let r = res[j];
            stats.steps[s] = it;
            stats.residual[s] = r;
            match stop[s].check(it, abs[j], r, cfg) {
                Some(st) => {
                    stats.status[s] = st;
                    rows[s] = Some(x.get(j)?);
                }
                None => keep.push(j),
            }
        }
        if keep.is_empty() {
            break;
        }
        let (mut x_a, mut fx_a) = (x, fx);
        if keep.len() < active.len() {
            let idx = Tensor::from_vec(
                keep.iter().map(|&j| j as u32).collect::<Vec<_>>(),
                keep.len(),
                prob.w.device(),
            )?;
            prob = prob.select(&idx)?;
            x_a = x_a.index_select(&idx, 0)?;
            fx_a = fx_a.index_select(&idx, 0)?;
            method.select(&idx)?;
            active = keep.iter().map(|&j| active[j]).collect();
        }
        x = method.step(&prob, &x_a, &fx_a)?;
    }
    let rows: Vec<Tensor> = rows
        .into_iter()
        .map(|r| r.expect("every sample ends with a status"))
        .collect();
    Ok((Tensor::stack(&rows, 0)?, stats))
}

/// The methods' registry, tensor-op side: the [`Method`] of `cfg.method` for the problem `prob`
/// from `x` (which a method may move to its own starting point).
fn tensor_method(
    cfg: &SolverConfig,
    prob: &Equilibrium,
    x: &mut Tensor,
) -> Result<Box<dyn Method>> {
    Ok(match cfg.method {
        SolverKind::ForwardIteration => Box::new(ForwardIteration { a: cfg.damping }),
        SolverKind::Anderson => Box::new(Anderson {
            m: cfg.anderson_m,
            lam: cfg.anderson_lam,
            beta: cfg.anderson_beta,
            a: cfg.damping,
            xs: VecDeque::new(),
            gs: VecDeque::new(),
        }),
        SolverKind::Broyden => Box::new(Broyden {
            m: cfg.broyden_m,
            a: cfg.damping,
            us: VecDeque::new(),
            vs: VecDeque::new(),
            prev: None,
        }),
        SolverKind::PeacemanRachford => {
            let pr = PeacemanRachford::new(prob, x, cfg.alpha)?;
            *x = match prob.activation.scaled_prox(x, cfg.alpha) {
                Some(z) => z?,
                None => unreachable!("PeacemanRachford::new refuses activations without a prox"),
            };
            Box::new(pr)
        }
        SolverKind::Certified => {
            return Err(Error::Config {
                field: "solver.method",
                reason: "certified forward iteration has its own loop (solver::certified)".into(),
            })
        }
    })
}

/// The methods' registry, CPU side: one sample's step on host slices, for the methods that
/// have one (the host driver, `cpu::solver`, computes f(x), residuals and stopping around it).
/// `None` for the others, which then run as tensor ops: no method is ever run as another.
pub(crate) enum HostStep<T> {
    Forward(forward::HostForward),
    Anderson(Box<anderson::HostAnderson<T>>),
    Broyden(Box<broyden::HostBroyden<T>>),
}

impl<T: crate::cpu::Elem> HostStep<T> {
    /// The host step of `cfg.method` for states of size n, if it has one.
    pub(crate) fn new(cfg: &SolverConfig, n: usize) -> Option<Self> {
        match cfg.method {
            SolverKind::ForwardIteration => {
                Some(HostStep::Forward(forward::HostForward { a: cfg.damping }))
            }
            SolverKind::Anderson => Some(HostStep::Anderson(Box::new(
                anderson::HostAnderson::new(cfg, n),
            ))),
            SolverKind::Broyden => Some(HostStep::Broyden(Box::new(broyden::HostBroyden::new(
                cfg, n,
            )))),
            SolverKind::PeacemanRachford | SolverKind::Certified => None,
        }
    }

    /// Readies the step for a new sample.
    pub(crate) fn reset(&mut self) {
        match self {
            HostStep::Forward(_) => {}
            HostStep::Anderson(a) => a.reset(),
            HostStep::Broyden(b) => b.reset(),
        }
    }

    /// The next iterate from x and f(x), written into x.
    #[inline(always)]
    pub(crate) fn step(&mut self, x: &mut [T], fx: &[T]) {
        match self {
            HostStep::Forward(f) => f.step(x, fx),
            HostStep::Anderson(a) => a.step(x, fx),
            HostStep::Broyden(b) => b.step(x, fx),
        }
    }
}

fn host<T: crate::cpu::Elem>(
    p: &Equilibrium,
    cfg: &SolverConfig,
    x0: &Tensor,
) -> Result<(Tensor, SolveStats)> {
    Ok(crate::cpu::solver::solve_on_host::<T>(
        &p.w,
        &p.b,
        p.activation,
        cfg,
        x0,
    )?)
}
