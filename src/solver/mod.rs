//! Equilibrium solvers for x = Psi(W x + b), batched, with per-sample stopping.
//!
//! Three methods behind one interface ([`solve`]): damped forward iteration (the iteration
//! the contraction design names), Peaceman-Rachford splitting (the reference's method) and
//! Anderson acceleration. All stop each sample on its own relative residual
//! ||f(x) - x|| / max(||f(x)||, 1e-6), f(x) = Psi(W x + b): converged samples leave the
//! batch and stop costing work. Every sample ends with a [`SampleStatus`]; NaN, divergence and
//! stalls are reported there, never hidden.
//!
//! On the CPU (f32 / f64), forward iteration and Anderson run per sample on host slices,
//! parallel over the batch, with the same rules (`solver_kernel`); [`solve_with_ops`] is the
//! tensor-op path, which every device and Peaceman-Rachford use.

use std::collections::VecDeque;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::error::{check_float, check_shape, Error, Result};
use crate::linalg::{batched_eye, batched_solve};

pub mod certified;
mod stats;
pub use certified::Contraction;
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
}

pub(crate) fn matvec(w: &Tensor, x: &Tensor) -> candle_core::Result<Tensor> {
    w.matmul(&x.unsqueeze(2)?)?.squeeze(2)
}

impl Equilibrium {
    /// Checks shapes, dtypes and finiteness: W must be [B, n, n] and b [B, n], both f32 or
    /// both f64, without NaN or Inf.
    pub fn new(w: Tensor, b: Tensor, activation: Activation) -> Result<Self> {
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
        crate::error::check_finite("equilibrium: W", &w)?;
        crate::error::check_finite("equilibrium: b", &b)?;
        Ok(Equilibrium {
            w,
            b,
            activation,
            contraction: None,
        })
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
        })
    }
}

/// Which solver to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SolverKind {
    /// x <- (1 - a) x + a f(x).
    ForwardIteration,
    /// Peaceman-Rachford splitting with the resolvent ((1 + alpha) I - alpha W)^-1.
    PeacemanRachford,
    /// Anderson acceleration of the damped forward map.
    #[default]
    Anderson,
    /// Forward iteration with the step, the factor and the stopping rule of the problem's
    /// contraction certificate ([`certified`]): the reported error is a proven bound.
    Certified,
}

/// Solver settings (shared by the forward and the iterative adjoint solve).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SolverConfig {
    /// The method.
    pub method: SolverKind,
    /// Largest number of iterations per sample.
    pub max_iter: usize,
    /// Relative residual at which a sample has converged.
    pub tol: f64,
    /// Step a in (0, 1] of the damped map (forward iteration and Anderson's base map).
    pub damping: f64,
    /// Peaceman-Rachford step alpha > 0.
    pub alpha: f64,
    /// Anderson history length (>= 1).
    pub anderson_m: usize,
    /// Anderson regularization, relative to the trace of the residual Gram matrix.
    pub anderson_lam: f64,
    /// Anderson mixing beta in (0, 1].
    pub anderson_beta: f64,
    /// A sample whose best residual has not improved by 0.1% in this many iterations is
    /// stopped as stalled (0 disables the check).
    pub stall_patience: usize,
    /// Samples that end without converging are solved again from zero by this method
    /// (flagged in [`SolveStats::fell_back`]); `none` disables the second try.
    pub fallback: Fallback,
}

/// The method of the second try for samples that did not converge.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Fallback {
    /// No second try.
    None,
    /// Peaceman-Rachford (robust to large W: it inverts the resolvent); skipped for
    /// activations without a closed-form prox.
    #[default]
    PeacemanRachford,
    /// Anderson acceleration.
    Anderson,
    /// Damped forward iteration.
    ForwardIteration,
    /// Certified forward iteration (needs the problem's contraction certificate).
    Certified,
}

impl Fallback {
    fn kind(self) -> Option<SolverKind> {
        match self {
            Fallback::None => None,
            Fallback::PeacemanRachford => Some(SolverKind::PeacemanRachford),
            Fallback::Anderson => Some(SolverKind::Anderson),
            Fallback::ForwardIteration => Some(SolverKind::ForwardIteration),
            Fallback::Certified => Some(SolverKind::Certified),
        }
    }
}

impl Default for SolverConfig {
    fn default() -> Self {
        SolverConfig {
            method: SolverKind::Anderson,
            max_iter: 50,
            tol: 1e-4,
            damping: 1.0,
            alpha: 0.5,
            anderson_m: 6,
            anderson_lam: 1e-6,
            anderson_beta: 1.0,
            stall_patience: 30,
            fallback: Fallback::PeacemanRachford,
        }
    }
}

impl SolverConfig {
    /// Checks every range and names the field that is wrong.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(Error::Config { field, reason });
        if self.max_iter == 0 {
            return bad("max_iter", "must be at least 1".into());
        }
        if !(self.tol > 0.0 && self.tol.is_finite()) {
            return bad("tol", format!("{} must be a positive number", self.tol));
        }
        if !(self.damping > 0.0 && self.damping <= 1.0) {
            return bad("damping", format!("{} is outside (0, 1]", self.damping));
        }
        if !(self.alpha > 0.0 && self.alpha.is_finite()) {
            return bad("alpha", format!("{} must be a positive number", self.alpha));
        }
        if self.anderson_m == 0 {
            return bad("anderson_m", "must be at least 1".into());
        }
        if !(self.anderson_lam >= 0.0 && self.anderson_lam.is_finite()) {
            return bad(
                "anderson_lam",
                format!("{} must be >= 0", self.anderson_lam),
            );
        }
        if !(self.anderson_beta > 0.0 && self.anderson_beta <= 1.0) {
            return bad(
                "anderson_beta",
                format!("{} is outside (0, 1]", self.anderson_beta),
            );
        }
        Ok(())
    }
}

/// Per-sample absolute residual ||fx - x|| and relative residual ||fx - x|| / max(||fx||, 1e-6),
/// on the host.
pub(crate) fn residuals(x: &Tensor, fx: &Tensor) -> candle_core::Result<(Vec<f64>, Vec<f64>)> {
    let num = (fx - x)?.to_dtype(DType::F64)?.sqr()?.sum(1)?.sqrt()?;
    let den = fx
        .to_dtype(DType::F64)?
        .sqr()?
        .sum(1)?
        .sqrt()?
        .maximum(1e-6)?;
    Ok((num.to_vec1::<f64>()?, (num / den)?.to_vec1::<f64>()?))
}

/// A sample whose absolute residual grows this many times past its first one is diverging.
const DIVERGENCE_GROWTH: f64 = 1e6;

/// One sample's stopping rules, applied after each evaluation of f by every solver path.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StopTest {
    best: f64,
    last_gain: usize,
    first_abs: f64,
}

impl StopTest {
    pub(crate) fn new() -> Self {
        StopTest {
            best: f64::INFINITY,
            last_gain: 0,
            first_abs: 0.0,
        }
    }

    /// How the sample ends at iteration `it` with absolute residual `abs` and relative
    /// residual `r`; None: it goes on.
    pub(crate) fn check(
        &mut self,
        it: usize,
        abs: f64,
        r: f64,
        cfg: &SolverConfig,
    ) -> Option<SampleStatus> {
        if it == 0 {
            self.first_abs = abs;
        }
        if !r.is_finite() || abs > DIVERGENCE_GROWTH * self.first_abs.max(1e-12) {
            Some(SampleStatus::Diverged)
        } else if r <= cfg.tol {
            Some(SampleStatus::Converged)
        } else if it == cfg.max_iter {
            Some(SampleStatus::MaxIter)
        } else {
            if r < self.best * (1.0 - 1e-3) {
                self.best = r;
                self.last_gain = it;
            }
            (cfg.stall_patience > 0 && it - self.last_gain >= cfg.stall_patience)
                .then_some(SampleStatus::Stalled)
        }
    }
}

/// One solver's iteration state; its tensors have the active samples on dimension 0.
trait Method {
    fn step(&mut self, prob: &Equilibrium, x: &Tensor, fx: &Tensor) -> Result<Tensor>;
    fn select(&mut self, idx: &Tensor) -> Result<()>;
}

struct ForwardIteration {
    a: f64,
}

impl Method for ForwardIteration {
    fn step(&mut self, _prob: &Equilibrium, x: &Tensor, fx: &Tensor) -> Result<Tensor> {
        if self.a == 1.0 {
            return Ok(fx.clone());
        }
        Ok(((x * (1.0 - self.a))? + (fx * self.a)?)?)
    }
    fn select(&mut self, _idx: &Tensor) -> Result<()> {
        Ok(())
    }
}

struct PeacemanRachford {
    alpha: f64,
    /// ((1 + alpha) I - alpha W)^-1, per sample.
    resolvent: Tensor,
    u: Tensor,
}

impl PeacemanRachford {
    fn new(prob: &Equilibrium, x0: &Tensor, alpha: f64) -> Result<Self> {
        if prob.activation.scaled_prox(x0, alpha).is_none() {
            return Err(Error::Config {
                field: "solver.method",
                reason: format!(
                    "Peaceman-Rachford needs the proximal map of the activation, known for relu, leaky_relu and identity, not {}; use forward_iteration or anderson",
                    prob.activation.name()
                ),
            });
        }
        let (b, n) = (prob.batch(), prob.dim());
        let eye = batched_eye(b, n, prob.w.dtype(), prob.w.device())?;
        let a = ((&eye * (1.0 + alpha))? - (&prob.w * alpha)?)?;
        let resolvent = batched_solve(&a, &eye.contiguous()?)?;
        Ok(PeacemanRachford {
            alpha,
            resolvent,
            u: x0.clone(),
        })
    }
}

impl Method for PeacemanRachford {
    fn step(&mut self, prob: &Equilibrium, x: &Tensor, _fx: &Tensor) -> Result<Tensor> {
        let u_half = ((x * 2.0)? - &self.u)?;
        let z = matvec(&self.resolvent, &(&u_half + (&prob.b * self.alpha)?)?)?;
        self.u = ((z * 2.0)? - &u_half)?;
        match prob.activation.scaled_prox(&self.u, self.alpha) {
            Some(r) => Ok(r?),
            None => unreachable!("checked in PeacemanRachford::new"),
        }
    }
    fn select(&mut self, idx: &Tensor) -> Result<()> {
        self.resolvent = self.resolvent.index_select(idx, 0)?;
        self.u = self.u.index_select(idx, 0)?;
        Ok(())
    }
}

struct Anderson {
    m: usize,
    lam: f64,
    beta: f64,
    a: f64,
    xs: VecDeque<Tensor>,
    gs: VecDeque<Tensor>,
}

#[allow(clippy::needless_range_loop)]
/// Solves H a = 1 (H symmetric positive semi-definite, k x k row-major, plus regularization)
/// and writes a / sum(a) into `w` (k); false when the system is singular or not finite.
/// `a` is scratch of at least k (k + 1).
pub(crate) fn anderson_weights(
    h: &[f64],
    k: usize,
    lam: f64,
    a: &mut [f64],
    w: &mut [f64],
) -> bool {
    let trace: f64 = (0..k).map(|i| h[i * k + i]).sum();
    let reg = lam * trace / k as f64 + 1e-30;
    // The augmented k x (k + 1) matrix [H + reg I | 1].
    let c = k + 1;
    for i in 0..k {
        for j in 0..k {
            a[i * c + j] = h[i * k + j] + if i == j { reg } else { 0.0 };
        }
        a[i * c + k] = 1.0;
    }
    // Gaussian elimination with partial pivoting.
    for col in 0..k {
        let mut piv = col;
        for i in col + 1..k {
            if a[i * c + col].abs() > a[piv * c + col].abs() {
                piv = i;
            }
        }
        if a[piv * c + col].abs() < 1e-300 || !a[piv * c + col].is_finite() {
            return false;
        }
        if piv != col {
            for j in 0..c {
                a.swap(col * c + j, piv * c + j);
            }
        }
        for row in col + 1..k {
            let f = a[row * c + col] / a[col * c + col];
            for j in col..c {
                a[row * c + j] -= f * a[col * c + j];
            }
        }
    }
    for i in (0..k).rev() {
        let s: f64 = (i + 1..k).map(|j| a[i * c + j] * w[j]).sum();
        w[i] = (a[i * c + k] - s) / a[i * c + i];
    }
    let sum: f64 = w[..k].iter().sum();
    if !sum.is_finite() || sum.abs() < 1e-300 {
        return false;
    }
    for v in &mut w[..k] {
        *v /= sum;
    }
    w[..k].iter().all(|v| v.is_finite())
}

impl Method for Anderson {
    fn step(&mut self, _prob: &Equilibrium, x: &Tensor, fx: &Tensor) -> Result<Tensor> {
        let g = if self.a == 1.0 {
            fx.clone()
        } else {
            ((x * (1.0 - self.a))? + (fx * self.a)?)?
        };
        if self.xs.len() == self.m {
            self.xs.pop_front();
            self.gs.pop_front();
        }
        self.xs.push_back(x.clone());
        self.gs.push_back(g.clone());
        let k = self.xs.len();
        if k == 1 {
            return Ok(g);
        }
        let xs = Tensor::stack(self.xs.make_contiguous(), 1)?; // [B, k, n]
        let gs = Tensor::stack(self.gs.make_contiguous(), 1)?;
        let r = (&gs - &xs)?.to_dtype(DType::F64)?;
        let h = r
            .matmul(&r.transpose(1, 2)?)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let bs = h.len() / (k * k);
        let mut weights = vec![0.0; bs * k];
        let mut scratch = vec![0.0; k * (k + 1)];
        for (hs, w) in h.chunks_exact(k * k).zip(weights.chunks_exact_mut(k)) {
            if !anderson_weights(hs, k, self.lam, &mut scratch, w) {
                // A singular or non-finite system: fall back to the plain damped step.
                for (i, v) in w.iter_mut().enumerate() {
                    *v = if i + 1 == k { 1.0 } else { 0.0 };
                }
            }
        }
        let alpha = Tensor::from_vec(weights, (bs, 1, k), &Device::Cpu)?
            .to_dtype(x.dtype())?
            .to_device(x.device())?;
        let mixed_g = alpha.matmul(&gs)?.squeeze(1)?;
        if self.beta == 1.0 {
            return Ok(mixed_g);
        }
        let mixed_x = alpha.matmul(&xs)?.squeeze(1)?;
        Ok(((mixed_g * self.beta)? + (mixed_x * (1.0 - self.beta))?)?)
    }
    fn select(&mut self, idx: &Tensor) -> Result<()> {
        for t in self.xs.iter_mut().chain(self.gs.iter_mut()) {
            *t = t.index_select(idx, 0)?;
        }
        Ok(())
    }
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
    solve_impl(problem, cfg, x0, true)
}

/// [`solve`] composed of candle tensor ops only (any device): the general case, and the
/// reference the CPU fast path (forward iteration and Anderson on f32 / f64 CPU tensors, per
/// sample on host slices) is tested against.
pub fn solve_with_ops(
    problem: &Equilibrium,
    cfg: &SolverConfig,
    x0: Option<&Tensor>,
) -> Result<(Tensor, SolveStats)> {
    solve_impl(problem, cfg, x0, false)
}

fn solve_impl(
    problem: &Equilibrium,
    cfg: &SolverConfig,
    x0: Option<&Tensor>,
    fast: bool,
) -> Result<(Tensor, SolveStats)> {
    let (x, mut stats) = solve_once(problem, cfg, x0, fast)?;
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
    let (xf, sf) = solve_once(&sub, &second, None, fast)?;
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

/// One solve with `cfg.method`, no fallback; on the CPU fast path where it applies and `fast`.
fn solve_once(
    problem: &Equilibrium,
    cfg: &SolverConfig,
    x0: Option<&Tensor>,
    fast: bool,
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
        return if fast && problem.w.device().is_cpu() {
            match problem.w.dtype() {
                DType::F32 => certified::solve_on_host::<f32>(problem, cert, cfg, &x),
                _ => certified::solve_on_host::<f64>(problem, cert, cfg, &x),
            }
        } else {
            certified::solve_with_ops(problem, cert, cfg, x)
        };
    }
    // The host loops carry no graph: a solve meant to be differentiated (inputs on a graph)
    // stays on the tensor ops.
    if fast
        && !crate::kernels::needs_grad(&problem.w)
        && !crate::kernels::needs_grad(&problem.b)
        && problem.w.device().is_cpu()
        && matches!(problem.w.dtype(), DType::F32 | DType::F64)
        && crate::solver_kernel::supports(cfg)
    {
        return match problem.w.dtype() {
            DType::F32 => solve_on_host::<f32>(problem, cfg, &x),
            _ => solve_on_host::<f64>(problem, cfg, &x),
        };
    }
    let mut prob = problem.clone();
    let mut method: Box<dyn Method> = match cfg.method {
        SolverKind::ForwardIteration => Box::new(ForwardIteration { a: cfg.damping }),
        SolverKind::Certified => unreachable!("handled above"),
        SolverKind::PeacemanRachford => {
            let pr = PeacemanRachford::new(&prob, &x, cfg.alpha)?;
            x = prob
                .activation
                .scaled_prox(&x, cfg.alpha)
                .expect("checked")?;
            Box::new(pr)
        }
        SolverKind::Anderson => Box::new(Anderson {
            m: cfg.anderson_m,
            lam: cfg.anderson_lam,
            beta: cfg.anderson_beta,
            a: cfg.damping,
            xs: VecDeque::new(),
            gs: VecDeque::new(),
        }),
    };
    let mut stats = SolveStats {
        steps: vec![0; bs],
        residual: vec![f64::INFINITY; bs],
        status: vec![SampleStatus::MaxIter; bs],
        fell_back: vec![false; bs],
        error_bound: vec![f64::NAN; bs],
        apriori_steps: vec![f64::NAN; bs],
    };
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

/// [`solve_once`] on the CPU fast path, from `x0` [B, n].
fn solve_on_host<T: crate::kernels::Elem>(
    problem: &Equilibrium,
    cfg: &SolverConfig,
    x0: &Tensor,
) -> Result<(Tensor, SolveStats)> {
    let (bs, n) = (problem.batch(), problem.dim());
    let act = problem.activation;
    let samples = crate::kernels::with_slices::<T, _>(&[&problem.w, &problem.b, x0], |s| {
        crate::solver_kernel::solve_samples(s[0], s[1], Some(s[2]), (bs, n), act, cfg)
    })?;
    let mut stats = SolveStats {
        steps: Vec::with_capacity(bs),
        residual: Vec::with_capacity(bs),
        status: Vec::with_capacity(bs),
        fell_back: vec![false; bs],
        error_bound: vec![f64::NAN; bs],
        apriori_steps: vec![f64::NAN; bs],
    };
    let mut x = Vec::with_capacity(bs * n);
    for sm in samples {
        x.extend_from_slice(&sm.x);
        stats.steps.push(sm.steps);
        stats.residual.push(sm.residual);
        stats.status.push(sm.status);
    }
    Ok((Tensor::from_vec(x, (bs, n), problem.w.device())?, stats))
}
