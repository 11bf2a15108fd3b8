//! The contracting implicit graph layer: H* = Psi(A H* W^T + F) for node-major states
//! H [nodes, m] (X = Psi(W X A + B U) of the paper with X = H^T), one W for the whole graph
//! from a parameterization that satisfies the graph certificate by construction
//! ([`crate::graph`] has the theorems), solved by certified forward iteration with sparse
//! products and differentiated implicitly ([`crate::graph::GraphImplicitGrad`]).

use std::sync::Arc;

use candle_core::Tensor;
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::backend::Backend;
use crate::error::{Error, Result};
use crate::graph::{
    solve, Adjacency, AdjacencyCondition, GraphEquilibrium, GraphImplicitGrad, GraphSolverConfig,
};
use crate::layers::deq::{contraction, DeqOutput};
use crate::parameterization::{for_graph, Guarantee, ParamConfig, Synaptic};
use crate::phantom::PhantomConfig;
use crate::profile::{self, Span};
use crate::GradientMode;

/// Configuration of [`GraphContractiveDeq`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraphDeqConfig {
    /// State size m per node.
    pub m: usize,
    /// The MONE activation.
    pub activation: Activation,
    /// The parameterization: `time = "discrete"` (factor rho; any A with ||A||_2 <= 1,
    /// directed graphs included) or `"continuous"` (rate c; a symmetric A with spectrum in
    /// [0, 1], the shifted normalization).
    pub param: ParamConfig,
    /// The certified forward iteration.
    pub solver: GraphSolverConfig,
    /// The certified adjoint iteration (gradient = "implicit_certified").
    pub adjoint: GraphSolverConfig,
    /// The gradient: "implicit_certified" (the adjoint solved by certified iteration),
    /// "jacobian_free" or "phantom" ([`crate::phantom`]).
    pub gradient: GradientMode,
    /// Steps and damping of the phantom gradient.
    pub phantom: PhantomConfig,
    /// Scale of the uniform init of W's matrix free variables.
    pub init_scale: f64,
    /// The CPU sparse kernel or candle's tensor ops (a run-time choice, not saved).
    #[serde(skip)]
    pub backend: Backend,
}

impl Default for GraphDeqConfig {
    fn default() -> Self {
        GraphDeqConfig {
            m: 32,
            activation: Activation::Relu,
            param: ParamConfig::discrete(0.9),
            solver: GraphSolverConfig::default(),
            adjoint: GraphSolverConfig::default(),
            gradient: GradientMode::ImplicitCertified,
            phantom: PhantomConfig::default(),
            init_scale: 0.1,
            backend: Backend::Auto,
        }
    }
}

impl GraphDeqConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<()> {
        if self.m == 0 {
            return Err(Error::Config {
                field: "m",
                reason: "must be at least 1".into(),
            });
        }
        if !(self.init_scale >= 0.0 && self.init_scale.is_finite()) {
            return Err(Error::Config {
                field: "init_scale",
                reason: format!("{} must be >= 0", self.init_scale),
            });
        }
        let param = for_graph(&self.param)?;
        if matches!(param.guarantee(), Guarantee::Rate(_)) && !(self.param.c > 0.0) {
            return Err(Error::Config {
                field: "c",
                reason: "a continuous-time graph layer needs a rate c > 0 for its certified step"
                    .into(),
            });
        }
        if !(self.gradient == GradientMode::ImplicitCertified || self.gradient.is_approximate()) {
            return Err(Error::Config {
                field: "gradient",
                reason: format!(
                    "\"{}\": the graph layer's gradients are \"implicit_certified\", \"jacobian_free\" and \"phantom\" (a dense adjoint of every node at once is out of reach)",
                    self.gradient.name()
                ),
            });
        }
        self.activation.validate()?;
        self.param.validate()?;
        self.solver.validate()?;
        self.adjoint.validate()?;
        self.phantom.validate()
    }

    /// Refuses a solve or adjoint tolerance below what iterates stored in `dtype` can be
    /// proven to meet at the discrete-time factor rho ([`crate::solver::tolerance_floor`]).
    pub fn check_precision(&self, dtype: candle_core::DType) -> Result<()> {
        let Guarantee::Factor(rho) = for_graph(&self.param)?.guarantee() else {
            return Ok(());
        };
        for (field, tol) in [
            ("solver.tol", self.solver.tol),
            ("adjoint.tol", self.adjoint.tol),
        ] {
            crate::solver::rules::check_tolerance(field, tol, dtype, rho)?;
        }
        Ok(())
    }

    /// What the certificate needs of A: ||A||_2 <= 1 in discrete time (any graph), a
    /// symmetric A with its spectrum in [0, 1] in continuous time.
    pub fn adjacency_condition(&self) -> AdjacencyCondition {
        match for_graph(&self.param).map(|p| p.guarantee()) {
            Ok(Guarantee::Factor(_)) => AdjacencyCondition::NormAtMostOne,
            // (A W without a certificate is refused by `validate`.)
            _ => AdjacencyCondition::SymmetricSpectrumIn(0.0, 1.0),
        }
    }
}

/// A contracting implicit graph layer. Parameters under `vb`: "d" [1, m] and the matrix
/// free variables "k", "l" (discrete time) or "z", "y", "k" (continuous time), [1, m, m].
///
/// ```
/// use std::sync::Arc;
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use contractive_deq::graph::{Adjacency, Normalization};
/// use contractive_deq::layers::graph::{GraphContractiveDeq, GraphDeqConfig};
/// let vm = VarMap::new();
/// let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
/// let deq = GraphContractiveDeq::new(GraphDeqConfig { m: 8, ..Default::default() }, vb)?;
/// let adj = Arc::new(Adjacency::from_edges(5, &[(0, 1), (1, 2), (3, 4)], Normalization::Gcn)?);
/// let f = Tensor::randn(0f32, 1.0, (5, 8), &Device::Cpu)?;
/// let out = deq.forward_from(&adj, &f, None)?;
/// assert_eq!(out.x.dims(), &[5, 8]);
/// assert_eq!(out.stats.converged_fraction(), 1.0);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct GraphContractiveDeq {
    d: Tensor,
    mats: Vec<Tensor>,
    cfg: GraphDeqConfig,
}

impl GraphContractiveDeq {
    /// The layer with its parameters under `vb`.
    pub fn new(cfg: GraphDeqConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        cfg.check_precision(vb.dtype())?;
        let m = cfg.m;
        let s = cfg.init_scale;
        let mats = for_graph(&cfg.param)?
            .matrix_names()
            .iter()
            .map(|name| {
                // (candle's uniform init refuses an empty interval.)
                let init = if s > 0.0 {
                    Init::Uniform { lo: -s, up: s }
                } else {
                    Init::Const(0.0)
                };
                vb.get_with_hints((1, m, m), name, init)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(GraphContractiveDeq {
            d: vb.get_with_hints((1, m), "d", Init::Const(0.0))?,
            mats,
            cfg,
        })
    }

    /// Replaces the forward solve's settings (tolerance, iteration budget).
    pub fn set_solver(&mut self, solver: GraphSolverConfig) -> Result<()> {
        solver.validate()?;
        self.cfg.solver = solver;
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &GraphDeqConfig {
        &self.cfg
    }

    /// Runs on `backend` from now on.
    pub fn set_backend(&mut self, backend: Backend) {
        self.cfg.backend = backend;
    }

    /// W [1, m, m] with its certificate (r with P = r^T r, q with Q = diag(q^-2)).
    pub fn synaptic(&self) -> Result<Synaptic> {
        for_graph(&self.cfg.param)?.synaptic(Some(&self.d), &self.mats, self.cfg.backend)
    }

    /// Checks that `adjacency` is one the certificate admits
    /// ([`GraphDeqConfig::adjacency_condition`]), on its proven bounds.
    pub fn check_adjacency(&self, adjacency: &Adjacency) -> Result<()> {
        adjacency
            .satisfies(self.cfg.adjacency_condition())
            .map_err(|reason| Error::Config {
                field: "normalization",
                reason: if matches!(
                    for_graph(&self.cfg.param).map(|p| p.guarantee()),
                    Ok(Guarantee::Rate(_))
                ) {
                    format!("{reason} (continuous time: an undirected graph with normalization = \"shifted\")")
                } else {
                    reason
                },
            })
    }

    /// Checks the reported error bound of the solve for the bias `f` [nodes, m]: H is found
    /// as [`Self::forward_from`] finds it from zero, then solved again in f64 from H to
    /// `reference_tol` ([`crate::graph::check_bound`]).
    pub fn check_bound(
        &self,
        adjacency: &Arc<Adjacency>,
        f: &Tensor,
        reference_tol: f64,
    ) -> Result<crate::solver::BoundCheck> {
        self.check_adjacency(adjacency)?;
        let syn = self.synaptic()?;
        let cert = contraction(&syn, &self.cfg.param)?;
        let problem = GraphEquilibrium::new(
            adjacency.clone(),
            syn.w.get(0)?.detach(),
            f.detach(),
            self.cfg.activation,
            cert,
        )?
        .with_backend(self.cfg.backend);
        let (h, stats) = solve(&problem, &self.cfg.solver, None)?;
        crate::graph::check_bound(&problem, &h, stats.error_bound[0], reference_tol)
    }

    /// The equilibrium problem of the bias `f` [nodes, m] on `adjacency` (checked against the
    /// certificate), with W as computed from the parameters (on their graph).
    fn problem(
        &self,
        adjacency: &Arc<Adjacency>,
        f: &Tensor,
    ) -> Result<(GraphEquilibrium, Tensor)> {
        self.check_adjacency(adjacency)?;
        let syn = self.synaptic()?;
        let cert = contraction(&syn, &self.cfg.param)?;
        let w = syn.w.get(0)?;
        let problem = GraphEquilibrium::new(
            adjacency.clone(),
            w.detach(),
            f.detach(),
            self.cfg.activation,
            cert,
        )?
        .with_backend(self.cfg.backend);
        Ok((problem, w))
    }

    /// The equilibrium H* [nodes, m] for the bias `f` [nodes, m] and its statistics, from
    /// `x0` (zero by default), detached: [`Self::forward_from`] without the gradient op.
    pub fn solve(
        &self,
        adjacency: &Arc<Adjacency>,
        f: &Tensor,
        x0: Option<&Tensor>,
    ) -> Result<(Tensor, crate::solver::SolveStats)> {
        let (problem, _) = self.problem(adjacency, f)?;
        profile::time(Span::Solve, || solve(&problem, &self.cfg.solver, x0))
    }

    /// The equilibrium H* [nodes, m] for the bias `f` [nodes, m] (the encoded node
    /// features), from `x0` (zero by default), on the graph of the parameters and of `f`.
    pub fn forward_from(
        &self,
        adjacency: &Arc<Adjacency>,
        f: &Tensor,
        x0: Option<&Tensor>,
    ) -> Result<DeqOutput> {
        let (problem, w) = self.problem(adjacency, f)?;
        let (hstar, stats) = profile::time(Span::Solve, || solve(&problem, &self.cfg.solver, x0))?;
        let mut op = GraphImplicitGrad::new(problem, self.cfg.adjoint);
        match self.cfg.gradient {
            GradientMode::JacobianFree => op = op.with_phantom(PhantomConfig::JACOBIAN_FREE)?,
            GradientMode::Phantom => op = op.with_phantom(self.cfg.phantom)?,
            _ => {}
        }
        let x = op.attach(&w, f, &hstar)?;
        Ok(DeqOutput {
            x,
            stats,
            adjoint: op.report(),
            weaker_certificates: 0,
        })
    }
}
