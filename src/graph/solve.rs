//! The graph equilibrium H* = Psi(A H* W^T + F) (node-major: H [nodes, m], row i the state of
//! node i; this is X = Psi(W X A + B U) of the paper with X = H^T), found by certified forward
//! iteration H <- (1 - a) H + a Psi(A H W^T + F) with the step a and factor gamma of W's
//! contraction certificate ([`crate::solver::Contraction`], see [`crate::graph`] for why it
//! carries over to the graph), in the norm ||H||_{I (x) P} = ||H r^T||_F.
//!
//! Stopping rule and bounds are those of [`crate::solver::certified`] for one problem of
//! size nodes x m: stop at the first k with gamma / (1 - gamma) ||H_k - H_{k-1}|| <=
//! tol ||H_k||, with the a-priori bound N. The bound reported is then proven for the H
//! returned, with T evaluated in f64 and every rounding bounded
//! ([`crate::solver::verify`]); a solve whose proven bound is above tol is not converged.
//! Each iteration is one sparse product, one dense m x m product per node and elementwise
//! work: A (x) W is never formed.

use std::sync::Arc;

use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::backend::Backend;
use crate::error::{check_float, Error, Result};
use crate::graph::Adjacency;
use crate::solver::rules::{CertifiedRule, Verdict};
use crate::solver::{Contraction, SampleStatus, SolveStats};

/// Settings of the certified graph iteration (forward and adjoint).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraphSolverConfig {
    /// Certified relative error at which the iteration stops.
    pub tol: f64,
    /// Largest number of iterations.
    pub max_iter: usize,
}

impl Default for GraphSolverConfig {
    fn default() -> Self {
        GraphSolverConfig {
            tol: 1e-4,
            max_iter: 500,
        }
    }
}

impl GraphSolverConfig {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.tol > 0.0 && self.tol < 1.0) {
            return Err(Error::Config {
                field: "tol",
                reason: format!("{} is outside (0, 1)", self.tol),
            });
        }
        if self.max_iter == 0 {
            return Err(Error::Config {
                field: "max_iter",
                reason: "must be at least 1".into(),
            });
        }
        Ok(())
    }
}

/// One graph equilibrium problem: A, W [m, m], the bias F [nodes, m] and the contraction
/// certificate of W (metric r [1, m, m], one step and one factor).
#[derive(Debug, Clone)]
pub struct GraphEquilibrium {
    adjacency: Arc<Adjacency>,
    w: Tensor,
    wt: Tensor,
    bias: Tensor,
    activation: Activation,
    contraction: Contraction,
    backend: Backend,
}

impl GraphEquilibrium {
    /// The problem Psi(A H W^T + F) = H; `contraction` must be W's (one sample, size m).
    pub fn new(
        adjacency: Arc<Adjacency>,
        w: Tensor,
        bias: Tensor,
        activation: Activation,
        contraction: Contraction,
    ) -> Result<Self> {
        check_float("graph W", &w)?;
        let m = match w.dims() {
            &[m, k] if m == k && m > 0 => m,
            d => {
                return Err(Error::Shape {
                    what: "graph W",
                    expected: "[m, m] with m >= 1".into(),
                    actual: d.to_vec(),
                })
            }
        };
        if bias.dims() != [adjacency.nodes(), m] || bias.dtype() != w.dtype() {
            return Err(Error::Shape {
                what: "graph bias",
                expected: format!("[{}, {m}] with the dtype of W", adjacency.nodes()),
                actual: bias.dims().to_vec(),
            });
        }
        contraction.check(1, m)?;
        let contraction = Contraction {
            metric: contraction.metric.to_dtype(w.dtype())?,
            ..contraction
        };
        Ok(GraphEquilibrium {
            adjacency,
            wt: w.t()?.contiguous()?,
            w,
            bias,
            activation,
            contraction,
            backend: Backend::Auto,
        })
    }

    /// Runs on `backend` (the CPU sparse kernel, or candle's gather / scatter-add).
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = backend;
        self
    }

    /// The adjacency.
    pub fn adjacency(&self) -> &Arc<Adjacency> {
        &self.adjacency
    }

    /// The step a and the factor gamma of the certified iteration.
    pub fn step_and_factor(&self) -> (f64, f64) {
        (self.contraction.step[0], self.contraction.factor[0])
    }

    /// A H W^T + F: the pre-activation at H.
    pub fn preactivation(&self, h: &Tensor) -> Result<Tensor> {
        Ok((self.adjacency.apply(h, self.backend)?.matmul(&self.wt)? + &self.bias)?)
    }

    /// Psi(A H W^T + F).
    pub fn map(&self, h: &Tensor) -> Result<Tensor> {
        Ok(self.activation.apply(&self.preactivation(h)?)?)
    }

    /// The certified norm ||H||_{I (x) P} = ||H r^T||_F.
    pub fn norm(&self, h: &Tensor) -> Result<f64> {
        let r = self.contraction.metric.get(0)?;
        let v = h
            .matmul(&r.t()?)?
            .sqr()?
            .sum_all()?
            .to_dtype(candle_core::DType::F64)?;
        Ok(v.to_scalar::<f64>()?.sqrt())
    }

    /// W, the bias and the factor r of P (for the adjoint).
    pub(crate) fn parts(&self) -> (&Tensor, &Tensor, &Tensor, Activation, Backend) {
        (
            &self.w,
            &self.bias,
            &self.contraction.metric,
            self.activation,
            self.backend,
        )
    }
}

/// The certified iteration from `x`: `step` replaces x by T(x) and returns
/// (||T(x) - x||, ||T(x)||) in the certified norm; stops when gamma / (1 - gamma)
/// ||H_k - H_{k-1}|| <= tol ||H_k||. The statistics of one problem.
pub(crate) fn iterate<X>(
    x: &mut X,
    gamma: f64,
    cfg: &GraphSolverConfig,
    mut step: impl FnMut(&mut X) -> Result<(f64, f64)>,
) -> Result<SolveStats> {
    cfg.validate()?;
    let rule = CertifiedRule {
        gamma,
        tol: cfg.tol,
    };
    let mut delta1 = f64::NAN;
    let (mut status, mut steps, mut bound, mut rel_step, mut size) =
        (SampleStatus::MaxIter, 0, f64::INFINITY, f64::INFINITY, 0.0);
    for k in 1..=cfg.max_iter {
        let delta;
        (delta, size) = step(x)?;
        steps = k;
        if k == 1 {
            delta1 = delta;
        }
        let rel = if size > 0.0 {
            delta / size
        } else if delta == 0.0 {
            0.0
        } else {
            f64::INFINITY
        };
        match rule.judge(delta, size) {
            Verdict::Diverged => {
                status = SampleStatus::Diverged;
                break;
            }
            Verdict::Stop(b) => {
                (bound, rel_step) = (b, rel);
                status = SampleStatus::Converged;
                break;
            }
            Verdict::Continue(b) => (bound, rel_step) = (b, rel),
        }
    }
    let apriori = rule.apriori(delta1, size);
    // The residual is the caller's to measure at the returned x (its proof evaluates the
    // map there); the step ratio stands in until then.
    let mut stats = SolveStats::start(1, true);
    (stats.steps[0], stats.residual[0], stats.status[0]) = (steps, rel_step, status);
    (stats.error_bound[0], stats.apriori_steps[0]) = (bound, apriori);
    Ok(stats)
}

/// The in-place step of [`iterate`] for a tensor map `map` and norm `norm`.
pub(crate) fn tensor_step<'a>(
    map: impl Fn(&Tensor) -> Result<Tensor> + 'a,
    norm: impl Fn(&Tensor) -> Result<f64> + 'a,
) -> impl FnMut(&mut Tensor) -> Result<(f64, f64)> + 'a {
    move |x: &mut Tensor| {
        let next = map(x)?;
        let delta = norm(&(&next - &*x)?)?;
        let size = norm(&next)?;
        *x = next;
        Ok((delta, size))
    }
}

/// Solves the graph equilibrium from `x0` (zero by default); the result is detached.
///
/// ```
/// use std::sync::Arc;
/// use candle_core::{DType, Device, Tensor};
/// use contractive_deq::graph::{solve, Adjacency, GraphEquilibrium, GraphSolverConfig, Normalization};
/// use contractive_deq::parameterization::{discrete_synaptic, DiscreteFreeVariables, ParamConfig};
/// use contractive_deq::solver::Contraction;
/// let dev = Device::Cpu;
/// let adj = Arc::new(Adjacency::from_edges(4, &[(0, 1), (1, 2), (2, 3)], Normalization::Gcn)?);
/// let cfg = ParamConfig::discrete(0.8);
/// let free = DiscreteFreeVariables {
///     d: Tensor::zeros((1, 3), DType::F64, &dev)?,
///     k: Tensor::randn(0.0, 1.0, (1, 3, 3), &dev)?,
///     l: Tensor::randn(0.0, 1.0, (1, 3, 3), &dev)?,
/// };
/// let syn = discrete_synaptic(&free, &cfg)?;
/// let problem = GraphEquilibrium::new(
///     adj,
///     syn.w.get(0)?,
///     Tensor::randn(0.0, 1.0, (4, 3), &dev)?,
///     contractive_deq::Activation::Relu,
///     Contraction::discrete(&syn, 0.8)?,
/// )?;
/// let (h, stats) = solve(&problem, &GraphSolverConfig::default(), None)?;
/// assert_eq!(h.dims(), &[4, 3]);
/// assert!(stats.steps[0] as f64 <= stats.apriori_steps[0]);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
pub fn solve(
    problem: &GraphEquilibrium,
    cfg: &GraphSolverConfig,
    x0: Option<&Tensor>,
) -> Result<(Tensor, SolveStats)> {
    let (a, gamma) = problem.step_and_factor();
    let x0 = match x0 {
        Some(x) if x.dims() == problem.bias.dims() => Some(x.detach()),
        Some(x) => {
            return Err(Error::Shape {
                what: "graph initial state",
                expected: format!("{:?}", problem.bias.dims()),
                actual: x.dims().to_vec(),
            })
        }
        None => None,
    };
    // The solve is not differentiated: the implicit gradient op attaches the result.
    let detached = GraphEquilibrium {
        bias: problem.bias.detach(),
        w: problem.w.detach(),
        wt: problem.wt.detach(),
        ..problem.clone()
    };
    let (h, mut stats) = if problem.backend.cpu_kernels(&problem.bias) {
        let (row_ptr, cols, vals) = problem.adjacency.csr();
        let x0 = x0.as_ref();
        match problem.bias.dtype() {
            DType::F32 => host_solve(
                &detached,
                (row_ptr, cols, problem.adjacency.values_f32()),
                a,
                gamma,
                cfg,
                x0,
            )?,
            _ => host_solve(&detached, (row_ptr, cols, vals), a, gamma, cfg, x0)?,
        }
    } else {
        let mut h = match x0 {
            Some(x) => x,
            None => problem.bias.zeros_like()?,
        };
        let stats = iterate(
            &mut h,
            gamma,
            cfg,
            tensor_step(|h| step_of(&detached, a, h), |h| detached.norm(h)),
        )?;
        (h, stats)
    };
    let host = |t: &Tensor| -> Result<Vec<f64>> {
        Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
    };
    let m = problem.w.dims()[0];
    let (w, r) = (host(&problem.w)?, host(&problem.contraction.metric)?);
    macro_rules! prove {
        ($f:expr, $h:expr) => {
            crate::solver::verify::graph_bound(
                problem.adjacency.csr(),
                &w,
                $f,
                &r,
                $h,
                m,
                problem.activation,
                a,
                gamma,
            )
        };
    }
    // The proof reads the states and the bias where they lie (f32 values are exact in f64,
    // widened a row at a time): no f64 copy of either.
    let cpu = candle_core::Device::Cpu;
    let (bias, states) = (problem.bias.to_device(&cpu)?, h.to_device(&cpu)?);
    let (bound, residual) =
        crate::profile::time(crate::profile::Span::GraphProof, || -> Result<_> {
            Ok(match h.dtype() {
                DType::F32 => {
                    crate::cpu::with_slices::<f32, _>(&[&bias, &states], |s| prove!(s[0], s[1]))?
                }
                DType::F64 => {
                    crate::cpu::with_slices::<f64, _>(&[&bias, &states], |s| prove!(s[0], s[1]))?
                }
                _ => prove!(&host(&bias)?, &host(&states)?),
            })
        })?;
    crate::solver::verify::apply_bounds(vec![bound], cfg.tol, &mut stats);
    stats.residual = vec![residual];
    Ok((h, stats))
}

/// [`solve`] on host slices ([`crate::cpu::graph_step`]): one pass over the nodes an
/// iteration, two state buffers swapped, A's values `csr.2` in the states' dtype.
fn host_solve<T: crate::cpu::Elem>(
    p: &GraphEquilibrium,
    csr: (&[u32], &[u32], &[T]),
    a: f64,
    gamma: f64,
    cfg: &GraphSolverConfig,
    x0: Option<&Tensor>,
) -> Result<(Tensor, SolveStats)> {
    let m = p.w.dims()[0];
    let host =
        |t: &Tensor| -> Result<Vec<T>> { Ok(t.to_dtype(T::DTYPE)?.flatten_all()?.to_vec1::<T>()?) };
    let wt = host(&p.wt)?;
    let rt = host(&p.contraction.metric.get(0)?.t()?.contiguous()?)?;
    let mut h = match x0 {
        Some(x) => host(x)?,
        None => vec![T::ZERO; p.bias.elem_count()],
    };
    let mut next = vec![T::ZERO; h.len()];
    let stats = crate::cpu::with_slices::<T, _>(&[&p.bias], |bias| {
        let kernel = crate::cpu::graph_step::GraphStep {
            row_ptr: csr.0,
            cols: csr.1,
            vals: csr.2,
            weight: &wt,
            norm: &rt,
            bias: bias[0],
            step: T::from_f64(a),
            activation: p.activation,
            m,
        };
        iterate(&mut h, gamma, cfg, |h| {
            let (delta, size) = kernel.apply(h, &mut next);
            std::mem::swap(h, &mut next);
            Ok((delta.sqrt(), size.sqrt()))
        })
    })??;
    let dims = p.bias.dims();
    Ok((Tensor::from_vec(h, dims, p.bias.device())?, stats))
}

/// One damped step (1 - a) H + a Psi(A H W^T + F).
pub(crate) fn step_of(p: &GraphEquilibrium, a: f64, h: &Tensor) -> Result<Tensor> {
    let f = p.map(h)?;
    if a == 1.0 {
        Ok(f)
    } else {
        Ok(((h * (1.0 - a))? + (f * a)?)?)
    }
}

/// Solves `problem` again in f64 from `h` (the iterate a solve returned, with its
/// `reported` bound) to `reference_tol`, and measures the error of `h` in
/// ||.||_{I (x) P}: one sample, the whole graph ([`crate::solver::check_bounds`] for
/// batches of vectors).
pub fn check_bound(
    problem: &GraphEquilibrium,
    h: &Tensor,
    reported: f64,
    reference_tol: f64,
) -> Result<crate::solver::BoundCheck> {
    let f64_of = |t: &Tensor| t.detach().to_dtype(DType::F64);
    let reference = GraphEquilibrium::new(
        problem.adjacency.clone(),
        f64_of(&problem.w)?,
        f64_of(&problem.bias)?,
        problem.activation,
        Contraction {
            metric: f64_of(&problem.contraction.metric)?,
            ..problem.contraction.clone()
        },
    )?
    .with_backend(problem.backend);
    let cfg = GraphSolverConfig {
        tol: reference_tol,
        max_iter: 200_000,
    };
    let h64 = f64_of(h)?;
    let (hr, stats) = solve(&reference, &cfg, Some(&h64))?;
    let e = reference.norm(&(&h64 - &hr)?)?;
    let true_error = if e == 0.0 {
        0.0
    } else {
        e / reference.norm(&h64)?
    };
    Ok(crate::solver::BoundCheck {
        true_error: vec![true_error],
        reported: vec![reported],
        reference_bound: stats.error_bound,
    })
}
