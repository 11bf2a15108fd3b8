//! Implicit differentiation of the equilibrium x* = Psi(W x* + b).
//!
//! [`ImplicitGrad`] is a candle op on (W, b, x*) whose forward returns x* unchanged and whose
//! backward solves the adjoint system (I - W^T J) u = g, J = diag Psi'(W x* + b), and returns
//! dL/dW = (J u) x*^T and dL/db = J u. The solver that found x* is not differentiated, so
//! memory stays O(1) in the number of iterations.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::error::Result;
use crate::linalg::{batched_eye, batched_solve};
use crate::solver::{solve, Equilibrium, SolveStats, SolverConfig};

/// How the adjoint system is solved in the backward pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BackwardMode {
    /// A batched dense solve of (I - W^T J) u = g (faer, CPU).
    #[default]
    Direct,
    /// The fixed point u = g + W^T J u by the configured solver, from tensor ops (any device).
    Iterative,
}

/// The implicit-gradient op. Build with [`ImplicitGrad::new`], attach with [`ImplicitGrad::attach`].
#[derive(Debug, Clone)]
pub struct ImplicitGrad {
    activation: Activation,
    mode: BackwardMode,
    adjoint: SolverConfig,
    telemetry: Arc<Mutex<Option<SolveStats>>>,
}

impl ImplicitGrad {
    /// An op for `activation`, solving the adjoint with `mode` (`adjoint` configures the
    /// iterative mode).
    pub fn new(activation: Activation, mode: BackwardMode, adjoint: SolverConfig) -> Self {
        ImplicitGrad {
            activation,
            mode,
            adjoint,
            telemetry: Arc::new(Mutex::new(None)),
        }
    }

    /// Statistics of the last iterative adjoint solve (None before a backward pass, or in
    /// direct mode).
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
        let wtj = w.transpose(1, 2)?.broadcast_mul(&j.unsqueeze(1)?)?;
        let u = match self.mode {
            BackwardMode::Direct => {
                let (bs, n) = (j.dims()[0], j.dims()[1]);
                let a = (batched_eye(bs, n, w.dtype(), w.device())? - wtj)?;
                batched_solve(&a, &g.unsqueeze(2)?.contiguous()?)?.squeeze(2)?
            }
            BackwardMode::Iterative => {
                let prob = Equilibrium::new(wtj, g.clone(), Activation::Identity)?;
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
        use candle_core::backend::BackendStorage;
        if !(l3.is_contiguous() && l3.start_offset() == 0) {
            candle_core::bail!(
                "implicit-grad: x* must be a fresh contiguous tensor (use ImplicitGrad::attach)"
            )
        }
        Ok((s3.try_clone(l3)?, l3.shape().clone()))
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
        use candle_core::backend::BackendStorage;
        if !(l3.is_contiguous() && l3.start_offset() == 0) {
            candle_core::bail!(
                "implicit-grad: x* must be a fresh contiguous tensor (use ImplicitGrad::attach)"
            )
        }
        Ok((s3.try_clone(l3)?, l3.shape().clone()))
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
        let (u, j) = crate::profile::time(crate::profile::Span::Adjoint, || {
            self.adjoint(&w, &b, &x, &grad.detach())
        })?;
        let v = (j * u)?;
        let dw = v.unsqueeze(2)?.matmul(&x.unsqueeze(1)?)?;
        Ok((Some(dw), Some(v), None))
    }
}
