//! Implicit differentiation of the equilibrium x* = Psi(W x* + b).
//!
//! [`ImplicitGrad`] is a candle op on (W, b, x*) whose forward returns x* unchanged and whose
//! backward solves the adjoint system (I - W^T J) u = g, J = diag Psi'(W x* + b), and returns
//! dL/dW = (J u) x*^T and dL/db = J u. The solver that found x* is not differentiated, so
//! memory stays O(1) in the number of iterations.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor};
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::backend::Backend;
use crate::error::Result;
use crate::linalg::{batched_eye, batched_solve_on};
use crate::phantom::PhantomConfig;
use crate::solver::{solve, Contraction, Equilibrium, SampleStatus, SolveStats, SolverConfig};

/// How gradients reach W and b: implicit differentiation (the adjoint system solved one of
/// three ways, by [`ImplicitGrad`]), or autograd through an unrolled iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum GradientMode {
    /// A dense solve of (I - W^T J) u = g per sample (pivoted elimination on host slices on
    /// the CPU; batched candle ops elsewhere).
    #[default]
    ImplicitDirect,
    /// The fixed point u = g + W^T J u by the configured solver, from tensor ops (any device).
    ImplicitIterative,
    /// The fixed point u = g + W^T J u with a proven error bound in the norm ||r^-T u||
    /// ([`crate::solver::certified`]): the forward solve's contraction certificate also
    /// contracts the adjoint, so the bound holds at any u; u is solved directly (f64) and its
    /// bound proven, and only a sample whose bound misses the tolerance runs the certified
    /// iteration (`adjoint.max_iter`, `adjoint.tol`). Needs the certificate
    /// ([`ImplicitGrad::with_contraction`]); the choice for discrete-time models, whose
    /// adjoint contracts with the same factor rho.
    ImplicitCertified,
    /// Autograd through `solver.max_iter` damped forward iterations (a reference for checks;
    /// the layers run it, [`ImplicitGrad`] refuses it).
    Unrolled,
    /// The Jacobian-free gradient: the adjoint replaced by g ([`crate::phantom`]); its error
    /// is bounded by the certificate and proven per sample.
    JacobianFree,
    /// The phantom gradient: k damped adjoint steps from 0 (`phantom.steps`,
    /// `phantom.damping`; [`crate::phantom`]), with the same bounds.
    Phantom,
}

impl GradientMode {
    /// The mode's name in a config (`gradient = "..."`).
    pub fn name(self) -> &'static str {
        match self {
            GradientMode::ImplicitDirect => "implicit_direct",
            GradientMode::ImplicitIterative => "implicit_iterative",
            GradientMode::ImplicitCertified => "implicit_certified",
            GradientMode::Unrolled => "unrolled",
            GradientMode::JacobianFree => "jacobian_free",
            GradientMode::Phantom => "phantom",
        }
    }

    /// Whether the mode approximates the adjoint by a fixed number of steps (Jacobian-free,
    /// phantom) rather than solving it.
    pub fn is_approximate(self) -> bool {
        matches!(self, GradientMode::JacobianFree | GradientMode::Phantom)
    }
}

/// Where an implicit-gradient op's backward pass leaves the statistics of its adjoint solve:
/// a handle returned with the forward's output ([`crate::DeqOutput::adjoint`]), read after
/// `backward()`. Empty before the backward pass and for the direct solve (which has no
/// iteration to report).
#[derive(Debug, Clone, Default)]
pub struct AdjointReport(Arc<Mutex<Option<Reported>>>);

/// What one backward pass leaves: the adjoint's statistics and, for the Jacobian-free and
/// phantom gradients, the largest a-priori bound.
type Reported = (SolveStats, Option<f64>);

impl AdjointReport {
    /// The statistics of the last adjoint solve of the op this handle belongs to. For the
    /// Jacobian-free and phantom gradients: k steps per sample and the proven bound on each
    /// sample's relative adjoint error ([`crate::phantom`]).
    pub fn stats(&self) -> Option<SolveStats> {
        self.0
            .lock()
            .ok()
            .and_then(|g| g.as_ref().map(|r| r.0.clone()))
    }

    /// The largest a-priori bound theta^k on the relative adjoint error of the last
    /// Jacobian-free or phantom backward pass ([`crate::phantom::apriori_bound`]; infinite
    /// where the certificate proves none); None for the other modes.
    pub fn apriori_bound(&self) -> Option<f64> {
        self.0
            .lock()
            .ok()
            .and_then(|g| g.as_ref().and_then(|r| r.1))
    }

    pub(crate) fn set(&self, stats: SolveStats) {
        self.set_with_apriori(stats, None);
    }

    pub(crate) fn set_with_apriori(&self, stats: SolveStats, apriori: Option<f64>) {
        if let Ok(mut t) = self.0.lock() {
            *t = Some((stats, apriori));
        }
    }
}

/// The implicit-gradient op. Build with [`ImplicitGrad::new`], attach with [`ImplicitGrad::attach`].
#[derive(Debug, Clone)]
pub struct ImplicitGrad {
    activation: Activation,
    mode: GradientMode,
    adjoint: SolverConfig,
    contraction: Option<Contraction>,
    phantom: PhantomConfig,
    backend: Backend,
    report: AdjointReport,
}

impl ImplicitGrad {
    /// An op for `activation`, solving the adjoint with `mode` (`adjoint` configures the
    /// iterative mode).
    pub fn new(activation: Activation, mode: GradientMode, adjoint: SolverConfig) -> Result<Self> {
        if mode == GradientMode::Unrolled {
            return Err(crate::Error::Config {
                field: "gradient",
                reason: "unrolled differentiation runs autograd through the iteration, not the implicit-gradient op".into(),
            });
        }
        Ok(ImplicitGrad {
            activation,
            mode,
            adjoint,
            contraction: None,
            phantom: PhantomConfig::default(),
            backend: Backend::Auto,
            report: AdjointReport::default(),
        })
    }

    /// Runs the backward on `backend` (the CPU host loops where they apply, or tensor ops).
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = backend;
        self
    }

    /// The steps and damping of [`GradientMode::Phantom`] (checked by `validate`).
    pub fn with_phantom(mut self, cfg: PhantomConfig) -> Result<Self> {
        cfg.validate()?;
        self.phantom = cfg;
        Ok(self)
    }

    /// The contraction certificate of the forward problem, for [`GradientMode::ImplicitCertified`]
    /// (needed) and the Jacobian-free and phantom gradients (their bounds; without it they
    /// report none).
    pub fn with_contraction(mut self, c: Contraction) -> Self {
        self.contraction = Some(c);
        self
    }

    /// The handle to the statistics of this op's adjoint solves (iterative and certified
    /// modes), filled by each backward pass.
    pub fn report(&self) -> AdjointReport {
        self.report.clone()
    }

    /// Returns x* (a copy, on the graph of `w` and `b`): gradients that reach it flow to W
    /// and b through the adjoint solve. `xstar` should be the detached equilibrium.
    pub fn attach(&self, w: &Tensor, b: &Tensor, xstar: &Tensor) -> Result<Tensor> {
        // A fresh contiguous copy, so that the forward can return its storage as is.
        let xs = xstar.detach().contiguous()?.copy()?;
        Ok(w.apply_op3_arc(b, &xs, Arc::new(Box::new(self.clone())))?)
    }

    /// The forward problem's contraction certificate, which the certified adjoint needs.
    fn certificate(&self) -> Result<&Contraction> {
        self.contraction
            .as_ref()
            .ok_or_else(|| crate::Error::Config {
                field: "gradient",
                reason: "the certified adjoint needs the forward problem's contraction certificate"
                    .into(),
            })
    }

    /// The adjoint solution u of (I - W^T J) u = g and J, for detached W, b, x*.
    pub fn adjoint(
        &self,
        w: &Tensor,
        b: &Tensor,
        xstar: &Tensor,
        g: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let z = (w.matmul(&xstar.unsqueeze(2)?)?.squeeze(2)? + b)?;
        let j = self.activation.derivative(&z)?;
        // (W^T J)_{ik} = W_{ki} J_k: scale the columns of W^T.
        let wtj = || w.transpose(1, 2)?.broadcast_mul(&j.unsqueeze(1)?);
        let u = match self.mode {
            GradientMode::ImplicitDirect => {
                let (bs, n) = (j.dims()[0], j.dims()[1]);
                let a = (batched_eye(bs, n, w.dtype(), w.device())? - wtj()?)?;
                batched_solve_on(&a, &g.unsqueeze(2)?.contiguous()?, self.backend)?.squeeze(2)?
            }
            GradientMode::ImplicitCertified => {
                let (u, stats) = certified_adjoint(w, &j, g, self.certificate()?, &self.adjoint)?;
                self.report.set(stats);
                u
            }
            GradientMode::JacobianFree | GradientMode::Phantom => {
                let cfg = if self.mode == GradientMode::JacobianFree {
                    PhantomConfig::JACOBIAN_FREE
                } else {
                    self.phantom
                };
                let (u, stats, apriori) =
                    phantom_adjoint(w, &j, g, self.contraction.as_ref(), &cfg)?;
                self.report.set_with_apriori(stats, apriori);
                u
            }
            // Refused by `new`: the iterative rule is its stand-in here.
            GradientMode::ImplicitIterative | GradientMode::Unrolled => {
                let prob =
                    Equilibrium::new_on(wtj()?, g.clone(), Activation::Identity, self.backend)?;
                let (u, stats) = solve(&prob, &self.adjoint, None)?;
                self.report.set(stats);
                u
            }
        };
        Ok((u, j))
    }
}

impl CustomOp3 for ImplicitGrad {
    fn name(&self) -> &'static str {
        "implicit-grad"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        pass_through(s3, l3, "implicit-grad")
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(
        &self,
        _: &candle_core::CudaStorage,
        _: &Layout,
        _: &candle_core::CudaStorage,
        _: &Layout,
        s3: &candle_core::CudaStorage,
        l3: &Layout,
    ) -> candle_core::Result<(candle_core::CudaStorage, Shape)> {
        pass_through(s3, l3, "implicit-grad")
    }

    fn bwd(
        &self,
        w: &Tensor,
        b: &Tensor,
        xstar: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (w, b, x) = (w.detach(), b.detach(), xstar.detach());
        if self.mode == GradientMode::ImplicitDirect && self.backend.cpu_kernels(&w) {
            let (dw, v) = crate::profile::time(crate::profile::Span::Adjoint, || {
                crate::cpu::implicit::direct_adjoint_on_host(self.activation, &w, &b, &x, grad)
            })?;
            return Ok((Some(dw), Some(v), None));
        }
        if self.mode == GradientMode::ImplicitCertified && self.backend.cpu_kernels(&w) {
            let cert = self.certificate()?;
            let (dw, v, stats) = crate::profile::time(crate::profile::Span::Adjoint, || {
                crate::cpu::implicit::certified_backward_on_host(
                    self.activation,
                    &w,
                    &b,
                    &x,
                    grad,
                    cert,
                    &self.adjoint,
                )
            })?;
            self.report.set(stats);
            return Ok((Some(dw), Some(v), None));
        }
        let (u, j) = crate::profile::time(crate::profile::Span::Adjoint, || {
            self.adjoint(&w, &b, &x, &grad.detach())
        })?;
        let v = (j * u)?;
        let dw = v.unsqueeze(2)?.matmul(&x.unsqueeze(1)?)?;
        Ok((Some(dw), Some(v), None))
    }
}

/// The forward of an implicit-gradient op: its last input, the equilibrium, unchanged (a
/// fresh contiguous copy that `attach` made, so its storage can be returned as is).
pub(crate) fn pass_through<S: candle_core::backend::BackendStorage>(
    s: &S,
    l: &Layout,
    op: &str,
) -> candle_core::Result<(S, Shape)> {
    if !(l.is_contiguous() && l.start_offset() == 0) {
        candle_core::bail!("{op}: the equilibrium must be a fresh contiguous tensor (use attach)")
    }
    Ok((s.try_clone(l)?, l.shape().clone()))
}

/// The certified adjoint u = g + W^T J u of the tensor path (any device; the tensors are
/// copied to the host), in the model's dtype (f32 or f64), with its statistics.
fn certified_adjoint(
    w: &Tensor,
    j: &Tensor,
    g: &Tensor,
    cert: &Contraction,
    cfg: &SolverConfig,
) -> Result<(Tensor, SolveStats)> {
    let (bs, n) = j.dims2()?;
    let cpu = candle_core::Device::Cpu;
    let on_host = |t: &Tensor| -> Result<Tensor> { Ok(t.to_device(&cpu)?.to_dtype(w.dtype())?) };
    let ts = [
        on_host(w)?,
        on_host(j)?,
        on_host(g)?,
        on_host(&cert.metric)?,
    ];
    let refs: Vec<&Tensor> = ts.iter().collect();
    fn on<T: crate::cpu::Elem>(
        refs: &[&Tensor],
        (bs, n): (usize, usize),
        cert: &Contraction,
        cfg: &SolverConfig,
    ) -> Result<(Tensor, SolveStats)> {
        let (u, stats) = crate::cpu::with_slices::<T, _>(refs, |s| {
            crate::solver::certified::host::certified_adjoint(
                s[0],
                s[1],
                s[2],
                s[3],
                (bs, n),
                cert,
                cfg,
            )
        })??;
        Ok((
            Tensor::from_vec(u, (bs, n), &candle_core::Device::Cpu)?,
            stats,
        ))
    }
    let (u, stats) = match w.dtype() {
        DType::F32 => on::<f32>(&refs, (bs, n), cert, cfg)?,
        DType::F64 => on::<f64>(&refs, (bs, n), cert, cfg)?,
        dt => {
            return Err(crate::Error::Config {
                field: "gradient",
                reason: format!("the certified adjoint runs in f32 or f64 models, not {dt:?}"),
            })
        }
    };
    Ok((u.to_device(w.device())?, stats))
}

/// The Jacobian-free or phantom adjoint ([`crate::phantom`]) in f64 on the host, rounded to
/// the model's dtype, with k steps per sample, the proven bound of each sample at the u
/// returned and the largest a-priori bound (both only with a certificate; NaN and None
/// without).
fn phantom_adjoint(
    w: &Tensor,
    j: &Tensor,
    g: &Tensor,
    cert: Option<&Contraction>,
    cfg: &PhantomConfig,
) -> Result<(Tensor, SolveStats, Option<f64>)> {
    let (bs, n) = j.dims2()?;
    let host = |t: &Tensor| -> Result<Vec<f64>> {
        Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
    };
    let (wc, jc, gc) = (host(w)?, host(j)?, host(g)?);
    let u = crate::phantom::adjoint_samples(&wc, &jc, &gc, (bs, n), cfg);
    let u = Tensor::from_vec(u, (bs, n), &candle_core::Device::Cpu)?.to_dtype(w.dtype())?;
    let u_as_used = host(&u)?;
    let mut stats = SolveStats::start(bs, false);
    stats.steps = vec![cfg.steps; bs];
    // Nothing is solved, so there is no residual to report.
    stats.residual = vec![f64::NAN; bs];
    for s in 0..bs {
        let finite = u_as_used[s * n..(s + 1) * n].iter().all(|v| v.is_finite());
        stats.status[s] = if finite {
            SampleStatus::Converged
        } else {
            SampleStatus::Diverged
        };
    }
    if stats.status.contains(&SampleStatus::Diverged) {
        return Err(crate::Error::NonFinite {
            what: "phantom adjoint",
        });
    }
    let mut apriori = None;
    if let Some(cert) = cert {
        let rc = host(&cert.metric)?;
        // No tolerance: every finite sample keeps `Converged`, its bound is what it reports.
        crate::solver::verify::prove_adjoint_bounds(
            &wc,
            &jc,
            &gc,
            &rc,
            &u_as_used,
            (bs, n),
            cert,
            f64::INFINITY,
            &mut stats,
        );
        apriori = Some(
            (0..bs)
                .map(|s| crate::phantom::apriori_bound(cert.step[s], cert.factor[s], cfg))
                .fold(0.0, f64::max),
        );
    }
    Ok((u.to_device(w.device())?, stats, apriori))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// W with ||W||_F = 0.5 (so ||W||_2 <= 0.5: factor 0.5 in the metric r = I), J in {0, 1},
    /// g, for `bs` samples of size n, in f64.
    fn problem(bs: usize, n: usize) -> (Tensor, Tensor, Tensor, Contraction) {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let dev = candle_core::Device::Cpu;
        let mut w = vec![0.0f64; bs * n * n];
        for s in 0..bs {
            let m: Vec<f64> = (0..n * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let f = m.iter().map(|v| v * v).sum::<f64>().sqrt();
            for (k, v) in m.iter().enumerate() {
                w[s * n * n + k] = 0.5 * v / f;
            }
        }
        let j: Vec<f64> = (0..bs * n)
            .map(|_| f64::from(rng.random_bool(0.7)))
            .collect();
        let g: Vec<f64> = (0..bs * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let cert = Contraction {
            metric: crate::linalg::batched_eye(bs, n, DType::F64, &dev).unwrap(),
            step: vec![1.0; bs],
            factor: vec![0.5; bs],
        };
        (
            Tensor::from_vec(w, (bs, n, n), &dev).unwrap(),
            Tensor::from_vec(j, (bs, n), &dev).unwrap(),
            Tensor::from_vec(g, (bs, n), &dev).unwrap(),
            cert,
        )
    }

    #[test]
    fn the_certified_adjoint_is_the_direct_solution_and_iterates_only_where_its_bound_misses() {
        let (bs, n) = (4, 6);
        let (w, j, g, cert) = problem(bs, n);
        // The reference: (I - W^T J) u = g by faer's LU, per sample.
        let (wv, jv, gv): (Vec<f64>, Vec<f64>, Vec<f64>) = (
            w.flatten_all().unwrap().to_vec1().unwrap(),
            j.flatten_all().unwrap().to_vec1().unwrap(),
            g.flatten_all().unwrap().to_vec1().unwrap(),
        );
        let reference: Vec<f64> = (0..bs)
            .flat_map(|s| {
                let a = faer::Mat::<f64>::from_fn(n, n, |i, k| {
                    f64::from(i == k) - wv[s * n * n + k * n + i] * jv[s * n + k]
                });
                let rhs = faer::Mat::<f64>::from_fn(n, 1, |i, _| gv[s * n + i]);
                let u = faer::linalg::solvers::Solve::solve(&a.partial_piv_lu(), &rhs);
                (0..n).map(move |i| u[(i, 0)]).collect::<Vec<_>>()
            })
            .collect();
        let cfg = |tol: f64, max_iter: usize| SolverConfig {
            tol,
            max_iter,
            ..SolverConfig::default()
        };
        let close = |u: &Tensor| {
            let u: Vec<f64> = u.flatten_all().unwrap().to_vec1().unwrap();
            u.iter()
                .zip(&reference)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        // A tolerance the direct solve meets: no iteration, the bound proven.
        let (u, st) = certified_adjoint(&w, &j, &g, &cert, &cfg(1e-10, 2)).unwrap();
        assert!(close(&u) <= 1e-13, "{}", close(&u));
        assert!(
            st.status.iter().all(|s| *s == SampleStatus::Converged),
            "{st:?}"
        );
        assert!(
            st.steps.iter().all(|&k| k == 0) && !st.fell_back.contains(&true),
            "{st:?}"
        );
        assert!(st.error_bound.iter().all(|e| *e <= 1e-10), "{st:?}");
        // One no arithmetic meets (the case that must fail): every sample falls back to the
        // iteration, which starts at the direct solution and stops within its budget (before
        // it where the direct solution is already a floating-point fixed point: a zero step),
        // unconverged.
        let (u, st) = certified_adjoint(&w, &j, &g, &cert, &cfg(1e-300, 3)).unwrap();
        assert!(close(&u) <= 1e-13, "{}", close(&u));
        assert!(
            st.status.iter().all(|s| *s == SampleStatus::MaxIter),
            "{st:?}"
        );
        assert!(
            st.steps.iter().all(|&k| (1..=3).contains(&k)) && st.fell_back.iter().all(|&f| f),
            "{st:?}"
        );
        assert!(
            st.error_bound
                .iter()
                .all(|e| e.is_finite() && *e > 1e-300 && *e < 1e-10),
            "{st:?}"
        );
    }
}
