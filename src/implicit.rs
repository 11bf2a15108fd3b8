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
use crate::linalg::{batched_eye, batched_solve};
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
    /// The fixed point u = g + W^T J u by certified iteration ([`crate::solver::certified`]):
    /// the step and factor of the forward solve's contraction certificate, which also
    /// contracts the adjoint, in the norm ||r^-T u||; stops on a proven error bound. Needs
    /// the certificate ([`ImplicitGrad::with_contraction`]); the choice for discrete-time
    /// models, whose adjoint contracts with the same factor rho.
    ImplicitCertified,
    /// Autograd through `solver.max_iter` damped forward iterations (a reference for checks;
    /// the layers run it, [`ImplicitGrad`] refuses it).
    Unrolled,
}

/// The implicit-gradient op. Build with [`ImplicitGrad::new`], attach with [`ImplicitGrad::attach`].
#[derive(Debug, Clone)]
pub struct ImplicitGrad {
    activation: Activation,
    mode: GradientMode,
    adjoint: SolverConfig,
    contraction: Option<Contraction>,
    backend: Backend,
    telemetry: Arc<Mutex<Option<SolveStats>>>,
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
            backend: Backend::Auto,
            telemetry: Arc::new(Mutex::new(None)),
        })
    }

    /// Runs the backward on `backend` (the CPU host loops where they apply, or tensor ops).
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.backend = backend;
        self
    }

    /// The contraction certificate of the forward problem, for [`GradientMode::ImplicitCertified`].
    pub fn with_contraction(mut self, c: Contraction) -> Self {
        self.contraction = Some(c);
        self
    }

    /// Statistics of the last iterative or certified adjoint solve (None before a backward
    /// pass, or in direct mode).
    pub fn backward_stats(&self) -> Option<SolveStats> {
        self.telemetry.lock().ok().and_then(|g| g.clone())
    }

    /// Returns x* (a copy, on the graph of `w` and `b`): gradients that reach it flow to W
    /// and b through the adjoint solve. `xstar` should be the detached equilibrium.
    pub fn attach(&self, w: &Tensor, b: &Tensor, xstar: &Tensor) -> Result<Tensor> {
        // A fresh contiguous copy, so that the forward can return its storage as is.
        let xs = xstar.detach().contiguous()?.copy()?;
        Ok(w.apply_op3_arc(b, &xs, Arc::new(Box::new(self.clone())))?)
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
                batched_solve(&a, &g.unsqueeze(2)?.contiguous()?)?.squeeze(2)?
            }
            GradientMode::ImplicitCertified => {
                let cert = self.contraction.as_ref().ok_or_else(|| crate::Error::Config {
                    field: "gradient",
                    reason: "the certified adjoint needs the forward problem's contraction certificate".into(),
                })?;
                let (u, stats) = certified_adjoint(w, &j, g, cert, &self.adjoint)?;
                if let Ok(mut t) = self.telemetry.lock() {
                    *t = Some(stats);
                }
                u
            }
            // Refused by `new`: the iterative rule is its stand-in here.
            GradientMode::ImplicitIterative | GradientMode::Unrolled => {
                let prob = Equilibrium::new(wtj()?, g.clone(), Activation::Identity)?
                    .with_backend(self.backend);
                let (u, stats) = solve(&prob, &self.adjoint, None)?;
                if let Ok(mut t) = self.telemetry.lock() {
                    *t = Some(stats);
                }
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

/// u = g + W^T J u by certified iteration on host slices (any device's tensors are copied
/// to the host), with its statistics.
fn certified_adjoint(
    w: &Tensor,
    j: &Tensor,
    g: &Tensor,
    cert: &Contraction,
    cfg: &SolverConfig,
) -> Result<(Tensor, SolveStats)> {
    let (bs, n) = j.dims2()?;
    let cpu = |t: &Tensor| -> Result<Tensor> {
        Ok(t.to_device(&candle_core::Device::Cpu)?
            .to_dtype(w.dtype())?)
    };
    let (wc, jc, gc, rc) = (cpu(w)?, cpu(j)?, cpu(g)?, cpu(&cert.metric)?);
    fn run<T: crate::cpu::Elem>(
        ts: [&Tensor; 4],
        (bs, n): (usize, usize),
        cert: &Contraction,
        cfg: &SolverConfig,
    ) -> Result<(Tensor, SolveStats)> {
        let samples = crate::cpu::with_slices::<T, _>(&ts, |s| {
            crate::cpu::certified::adjoint_samples(
                s[0],
                s[1],
                s[2],
                s[3],
                (bs, n),
                (&cert.step, &cert.factor),
                cfg.tol,
                cfg.max_iter,
            )
        })??;
        let (u, stats) = crate::cpu::certified::collect(samples);
        Ok((
            Tensor::from_vec(u, (bs, n), &candle_core::Device::Cpu)?,
            stats,
        ))
    }
    let ts = [&wc, &jc, &gc, &rc];
    let (u, stats) = match w.dtype() {
        DType::F32 => run::<f32>(ts, (bs, n), cert, cfg)?,
        DType::F64 => run::<f64>(ts, (bs, n), cert, cfg)?,
        dtype => {
            return Err(crate::Error::DType {
                what: "certified adjoint",
                expected: "f32 or f64",
                actual: dtype,
            })
        }
    };
    if stats.status.contains(&SampleStatus::Diverged) {
        return Err(crate::Error::NonFinite {
            what: "certified adjoint",
        });
    }
    Ok((u.to_device(w.device())?, stats))
}
