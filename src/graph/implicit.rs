//! Implicit differentiation of the graph equilibrium H* = Psi(A H* W^T + F).
//!
//! With J = Psi'(A H* W^T + F) (elementwise, [nodes, m]), a perturbation satisfies
//! dH = J . (A dH W^T + A H* dW^T + dF), so for a loss with gradient G at H*
//!
//! ```text
//! U = G + A^T (J . U) W      (the adjoint equation)
//! dL/dF = J . U,   dL/dW = (J . U)^T (A H*)
//! ```
//!
//! The adjoint map U -> A^T (J . U) W is the transpose of the forward linearization
//! dH -> J . (A dH W^T), so its damped iteration U <- (1 - a) U + a (G + A (J . U) W)
//! contracts with the forward factor gamma in the dual norm ||U||_{I (x) P^-1} = ||U r^-1||_F
//! (as in [`crate::solver::certified`]), and stops on the same certified rule. The solver
//! that found H* is not differentiated: memory is that of a few states, whatever the
//! number of iterations.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};

use crate::error::Result;
use crate::graph::solve::{iterate, tensor_step, GraphEquilibrium, GraphSolverConfig};
use crate::implicit::AdjointReport;
use crate::linalg::{batched_eye, batched_solve_on};
use crate::phantom::PhantomConfig;
use crate::solver::{SampleStatus, SolveStats};

/// The implicit-gradient op of a graph equilibrium: its forward returns H* unchanged, its
/// backward solves the adjoint equation by certified iteration.
#[derive(Debug, Clone)]
pub struct GraphImplicitGrad {
    problem: GraphEquilibrium,
    adjoint: GraphSolverConfig,
    /// The phantom gradient's steps and damping in place of the certified solve (the
    /// Jacobian-free gradient is one undamped step; [`crate::phantom`]).
    phantom: Option<PhantomConfig>,
    report: AdjointReport,
}

impl GraphImplicitGrad {
    /// The op for `problem` (whose W and bias are the values the forward solve used),
    /// solving the adjoint with `adjoint`.
    pub fn new(problem: GraphEquilibrium, adjoint: GraphSolverConfig) -> Self {
        GraphImplicitGrad {
            problem,
            adjoint,
            phantom: None,
            report: AdjointReport::default(),
        }
    }

    /// Replaces the certified adjoint solve by `cfg`'s damped steps from 0 (the phantom
    /// gradient; [`PhantomConfig::JACOBIAN_FREE`] for the Jacobian-free one), whose bound is
    /// proven for the U returned as the certified one's is.
    pub fn with_phantom(mut self, cfg: PhantomConfig) -> Result<Self> {
        cfg.validate()?;
        self.phantom = Some(cfg);
        Ok(self)
    }

    /// H* on the graph of `w` [m, m] and `bias` [nodes, m]: gradients reaching it flow to
    /// them through the adjoint solve. `hstar` should be the detached equilibrium.
    pub fn attach(&self, w: &Tensor, bias: &Tensor, hstar: &Tensor) -> Result<Tensor> {
        let hs = hstar.detach().contiguous()?.copy()?;
        Ok(w.apply_op3_arc(bias, &hs, Arc::new(Box::new(self.clone())))?)
    }

    /// The handle to the statistics of this op's adjoint solves, filled by each backward
    /// pass.
    pub fn report(&self) -> AdjointReport {
        self.report.clone()
    }

    /// The adjoint solution U (in the dtype of `g`) and J for the equilibrium `hstar` and
    /// the gradient `g`. The iteration runs in f64 whatever the model's dtype (f32 cannot
    /// resolve the steps the rule needs at gamma = 0.99); its bound is proven for U as
    /// returned, rounded to the model's dtype (`solver::verify`).
    /// With [`Self::with_phantom`], the phantom adjoint and also its a-priori bound
    /// ([`crate::phantom::apriori_bound`]; None for the certified solve).
    pub fn adjoint(
        &self,
        hstar: &Tensor,
        g: &Tensor,
    ) -> Result<(Tensor, Tensor, SolveStats, Option<f64>)> {
        use candle_core::DType;
        let (w, _, r, activation, backend) = self.problem.parts();
        let adjacency = self.problem.adjacency();
        let j = activation.derivative(&self.problem.preactivation(hstar)?)?;
        let (a, gamma) = self.problem.step_and_factor();
        let m = w.dims()[0];
        let dtype = g.dtype();
        let (w64, j64, g64, r64) = (
            w.to_dtype(DType::F64)?,
            j.to_dtype(DType::F64)?,
            g.to_dtype(DType::F64)?,
            r.to_dtype(DType::F64)?,
        );
        let eye = batched_eye(1, m, DType::F64, w.device())?;
        let r_inv = batched_solve_on(&r64, &eye, backend)?.get(0)?;
        // U <- (1 - l) U + l (G + A^T (J . U) W).
        let damped = |u: &Tensor, l: f64| -> Result<Tensor> {
            let f = (&g64
                + adjacency
                    .apply_transpose(&(&j64 * u)?, backend)?
                    .matmul(&w64)?)?;
            if l == 1.0 {
                Ok(f)
            } else {
                Ok(((u * (1.0 - l))? + (f * l)?)?)
            }
        };
        let norm = |u: &Tensor| -> Result<f64> {
            let v = u.matmul(&r_inv)?.sqr()?.sum_all()?;
            Ok(v.to_scalar::<f64>()?.sqrt())
        };
        let (u, mut stats, apriori) = match &self.phantom {
            None if backend.cpu_kernels(&g64) => {
                let (u, stats) = self.host_adjoint(&w64, &j64, &g64, &r_inv, a, gamma)?;
                (u, stats, None)
            }
            None => {
                let mut u = g64.clone();
                let stats = iterate(
                    &mut u,
                    gamma,
                    &self.adjoint,
                    tensor_step(|u| damped(u, a), norm),
                )?;
                (u, stats, None)
            }
            Some(cfg) => {
                let mut u = g64.zeros_like()?;
                for _ in 0..cfg.steps {
                    u = damped(&u, cfg.damping)?;
                }
                let mut stats = SolveStats::start(1, true);
                (stats.steps[0], stats.status[0]) = (cfg.steps, SampleStatus::Converged);
                let finite = u.abs()?.max_all()?.to_scalar::<f64>()?.is_finite();
                if !finite {
                    stats.status[0] = SampleStatus::Diverged;
                }
                (u, stats, Some(crate::phantom::apriori_bound(a, gamma, cfg)))
            }
        };
        // The phantom steps have no tolerance: their bound is what they report.
        let tol = if self.phantom.is_some() {
            f64::INFINITY
        } else {
            self.adjoint.tol
        };
        let u = u.to_dtype(dtype)?;
        let host = |t: &Tensor| -> Result<Vec<f64>> {
            Ok(t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?)
        };
        let (bound, residual) = crate::solver::verify::graph_adjoint_bound(
            adjacency.csr_transpose(),
            &host(w)?,
            &host(&j)?,
            &host(g)?,
            &host(r)?,
            &host(&u)?,
            m,
            a,
            gamma,
        );
        crate::solver::verify::apply_bounds(vec![bound], tol, &mut stats);
        stats.residual = vec![residual];
        if stats.status[0] == SampleStatus::Diverged {
            return Err(crate::Error::NonFinite {
                what: "graph adjoint",
            });
        }
        Ok((u, j, stats, apriori))
    }
}

impl GraphImplicitGrad {
    /// The certified adjoint iteration of [`Self::adjoint`] on host slices, in f64: each step
    /// V = J . U elementwise, then one pass over the nodes ([`crate::cpu::graph_step`] with
    /// A^T, M = W, the dual norm's r^-1 and no activation).
    fn host_adjoint(
        &self,
        w: &Tensor,
        j: &Tensor,
        g: &Tensor,
        r_inv: &Tensor,
        a: f64,
        gamma: f64,
    ) -> Result<(Tensor, SolveStats)> {
        use rayon::prelude::*;
        let host = |t: &Tensor| -> Result<Vec<f64>> { Ok(t.flatten_all()?.to_vec1::<f64>()?) };
        let (w, j, gv, r_inv) = (host(w)?, host(j)?, host(g)?, host(r_inv)?);
        let m = self.problem.parts().0.dims()[0];
        let (row_ptr, cols, vals) = self.problem.adjacency().csr_transpose();
        let kernel = crate::cpu::graph_step::GraphStep {
            row_ptr,
            cols,
            vals,
            weight: &w,
            norm: &r_inv,
            bias: &gv,
            step: a,
            activation: crate::Activation::Identity,
            m,
        };
        let mut u = gv.clone();
        let (mut v, mut next) = (vec![0.0; u.len()], vec![0.0; u.len()]);
        let stats = iterate(&mut u, gamma, &self.adjoint, |u| {
            v.par_chunks_mut(1 << 14)
                .zip(j.par_chunks(1 << 14))
                .zip(u.par_chunks(1 << 14))
                .for_each(|((v, j), u)| {
                    for ((v, &j), &u) in v.iter_mut().zip(j).zip(u) {
                        *v = j * u;
                    }
                });
            let (delta, size) = kernel.apply_from(&v, u, &mut next);
            std::mem::swap(u, &mut next);
            Ok((delta.sqrt(), size.sqrt()))
        })?;
        Ok((Tensor::from_vec(u, g.dims(), g.device())?, stats))
    }
}

impl CustomOp3 for GraphImplicitGrad {
    fn name(&self) -> &'static str {
        "graph-implicit-grad"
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
        crate::implicit::pass_through(s3, l3, "graph-implicit-grad")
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
        crate::implicit::pass_through(s3, l3, "graph-implicit-grad")
    }

    fn bwd(
        &self,
        _w: &Tensor,
        _bias: &Tensor,
        hstar: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let hstar = hstar.detach();
        let (u, j, stats, apriori) = crate::profile::time(crate::profile::Span::Adjoint, || {
            self.adjoint(&hstar, &grad.detach())
        })?;
        self.report.set_with_apriori(stats, apriori);
        let (_, _, _, _, backend) = self.problem.parts();
        let v = (j * u)?;
        let ah = self.problem.adjacency().apply(&hstar, backend)?;
        let dw = v.t()?.matmul(&ah)?;
        Ok((Some(dw), Some(v), None))
    }
}
