//! Contracting DEQ layers: input-dependent W(u), B(u) from hypernetworks ([`ContractiveDeq`])
//! and one W for the whole batch ([`StaticContractiveDeq`]).

use candle_core::{DType, Module, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::backend::Backend;
use crate::error::{check_shape, Error, Result};
pub use crate::implicit::GradientMode;
use crate::implicit::{AdjointReport, ImplicitGrad};
use crate::layers::mlp::Mlp;
use crate::parameterization::{
    for_layer, no_certificate, Guarantee, Hypernetworks, ParamConfig, Synaptic,
};
use crate::phantom::PhantomConfig;
use crate::profile::{self, Span};
use crate::solver::{
    solve, BoundCheck, CertificateSource, Contraction, Equilibrium, SolveStats, SolverConfig,
    SolverKind,
};

/// Configuration of a contracting DEQ layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeqConfig {
    /// State dimension n.
    pub n: usize,
    /// Hidden sizes of each hypernetwork.
    pub hidden: Vec<usize>,
    /// The MONE activation.
    pub activation: Activation,
    /// The parameterization (rate c, eps, diagonal map).
    pub param: ParamConfig,
    /// Forward solver in training.
    pub solver: SolverConfig,
    /// Forward solver in evaluation (defaults to `solver`).
    pub eval_solver: Option<SolverConfig>,
    /// Gradient mode.
    pub gradient: GradientMode,
    /// Solver of the iterative adjoint (gradient = "implicit_iterative").
    pub adjoint: SolverConfig,
    /// Steps and damping of the phantom gradient (gradient = "phantom").
    pub phantom: PhantomConfig,
    /// Scale of the uniform init of the hypernetworks' last layers.
    pub init_scale: f64,
    /// The CPU kernels of the hypernetworks, the parameterization, the solver and the
    /// adjoint where they apply, or candle's tensor ops everywhere (a run-time choice, not
    /// part of the saved config).
    #[serde(skip)]
    pub backend: Backend,
}

impl Default for DeqConfig {
    fn default() -> Self {
        DeqConfig {
            n: 32,
            hidden: vec![16, 16],
            activation: Activation::Relu,
            param: ParamConfig::default(),
            solver: SolverConfig::default(),
            eval_solver: None,
            gradient: GradientMode::ImplicitDirect,
            adjoint: SolverConfig::default(),
            phantom: PhantomConfig::default(),
            init_scale: 0.01,
            backend: Backend::Auto,
        }
    }
}

impl DeqConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<()> {
        if self.n == 0 {
            return Err(Error::Config {
                field: "n",
                reason: "must be at least 1".into(),
            });
        }
        if self.hidden.contains(&0) {
            return Err(Error::Config {
                field: "hidden",
                reason: "hidden sizes must be at least 1".into(),
            });
        }
        if !(self.init_scale >= 0.0 && self.init_scale.is_finite()) {
            return Err(Error::Config {
                field: "init_scale",
                reason: format!("{} must be >= 0", self.init_scale),
            });
        }
        if self.gradient == GradientMode::ImplicitIterative
            && (self.adjoint.method == SolverKind::Certified
                || self.adjoint.fallback == crate::solver::Fallback::Certified)
        {
            return Err(Error::Config {
                field: "adjoint.method",
                reason: "a certified adjoint is gradient = \"implicit_certified\" (implicit_iterative runs a generic solver on the adjoint problem)".into(),
            });
        }
        let guarantee = for_layer(&self.param).guarantee();
        if self.gradient == GradientMode::ImplicitCertified
            && matches!(guarantee, Guarantee::Rate(_))
            && self.solver.certificate == CertificateSource::Parameterization
        {
            // Measured on results/mnist: gamma rounds to 1 (a-priori bound infinite), no
            // sample's adjoint reached 1e-4 in 5,000 iterations, the gradient was 41% off.
            return Err(Error::Config {
                field: "gradient",
                reason: "\"implicit_certified\" needs a certificate whose factor makes the adjoint converge: the continuous-time parameterization's damped step gives a factor within rounding of 1. Use time = \"discrete\" (the adjoint contracts with factor rho), solver.certificate = \"search\", or gradient = \"implicit_direct\"".into(),
            });
        }
        if guarantee == Guarantee::None {
            let certified = |s: &SolverConfig| {
                s.method == SolverKind::Certified
                    || s.fallback == crate::solver::Fallback::Certified
            };
            let eval_certified = self.eval_solver.as_ref().is_some_and(certified);
            if certified(&self.solver)
                || eval_certified
                || self.gradient == GradientMode::ImplicitCertified
            {
                return Err(no_certificate());
            }
        }
        self.activation.validate()?;
        self.param.validate()?;
        self.solver.validate()?;
        self.adjoint.validate()?;
        self.phantom.validate()?;
        if let Some(s) = &self.eval_solver {
            s.validate()?;
        }
        Ok(())
    }
}

impl DeqConfig {
    /// Refuses a certified tolerance below what iterates stored in `dtype` can be proven to
    /// meet at the discrete-time factor rho ([`crate::solver::tolerance_floor`]); the
    /// continuous-time factor is known only per sample, where an unmet bound is reported as
    /// not converged.
    pub fn check_precision(&self, dtype: DType) -> Result<()> {
        let Guarantee::Factor(rho) = for_layer(&self.param).guarantee() else {
            return Ok(());
        };
        let certified = |s: &SolverConfig| {
            s.method == SolverKind::Certified || s.fallback == crate::solver::Fallback::Certified
        };
        let mut solves = vec![];
        if certified(&self.solver) {
            solves.push(("solver.tol", self.solver.tol));
        }
        if let Some(s) = self.eval_solver.as_ref().filter(|s| certified(s)) {
            solves.push(("eval_solver.tol", s.tol));
        }
        if self.gradient == GradientMode::ImplicitCertified {
            solves.push(("adjoint.tol", self.adjoint.tol));
        }
        for (field, tol) in solves {
            crate::solver::rules::check_tolerance(field, tol, dtype, rho)?;
        }
        Ok(())
    }
}

/// The result of a DEQ layer: the equilibrium and how it was found.
#[derive(Debug, Clone)]
pub struct DeqOutput {
    /// The equilibrium x*, [B, n], on the graph (gradients flow to the parameters).
    pub x: Tensor,
    /// Per-sample solver statistics.
    pub stats: SolveStats,
    /// The adjoint solve's statistics, filled by the backward pass (empty for the direct
    /// and unrolled gradients).
    pub adjoint: AdjointReport,
    /// Samples whose searched certificate was not found and which kept the
    /// parameterization's (weaker) one (`solver.certificate = "search"`; else 0).
    pub weaker_certificates: usize,
}

/// The contraction certificate of the layer's iteration, when a solver or the gradient
/// needs one: plain iteration with factor rho for a discrete-time W, the certified step of
/// the continuous-time certificate otherwise.
pub fn contraction(syn: &Synaptic, param: &ParamConfig) -> Result<Contraction> {
    let syn = Synaptic {
        w: syn.w.detach(),
        r: syn.r.detach(),
        q: syn.q.detach(),
    };
    for_layer(param).guarantee().contraction(&syn)
}

/// The contraction certificate a solve with `solver` uses, when it or the gradient needs
/// one, and the count of samples that kept the parameterization's weaker certificate.
fn solve_certificate(
    syn: &Synaptic,
    cfg: &DeqConfig,
    solver: &SolverConfig,
) -> Result<(Option<Contraction>, usize)> {
    let uses_certificate = |s: &SolverConfig| {
        s.method == SolverKind::Certified || s.fallback == crate::solver::Fallback::Certified
    };
    // The approximate gradients report bounds from the certificate where there is one.
    let bounded_gradient = cfg.gradient == GradientMode::ImplicitCertified
        || (cfg.gradient.is_approximate() && for_layer(&cfg.param).guarantee() != Guarantee::None);
    if !(uses_certificate(solver) || bounded_gradient) {
        return Ok((None, 0));
    }
    let own = contraction(syn, &cfg.param)?;
    Ok(match solver.certificate {
        CertificateSource::Parameterization => (Some(own), 0),
        // It reads W's values only: no graph to detach from.
        CertificateSource::Search => {
            let (c, kept) = Contraction::searched(syn, &own, &Default::default())?;
            (Some(c), kept)
        }
    })
}

/// Solves the equilibrium of (W, B) and attaches the configured gradient.
fn equilibrium(
    syn: &Synaptic,
    b: &Tensor,
    cfg: &DeqConfig,
    train: bool,
    x0: Option<&Tensor>,
) -> Result<DeqOutput> {
    let w = &syn.w;
    let solver = if train {
        cfg.solver
    } else {
        cfg.eval_solver.unwrap_or(cfg.solver)
    };
    let (cert, weaker_certificates) = solve_certificate(syn, cfg, &solver)?;
    match cfg.gradient {
        GradientMode::Unrolled => {
            // Autograd through the damped iteration: the reference the implicit gradient must match.
            let _ = cert;
            let prob = Equilibrium::new_on(w.clone(), b.clone(), cfg.activation, cfg.backend)?;
            let mut x = match x0 {
                Some(x0) => x0.clone(),
                None => Tensor::zeros(b.dims(), b.dtype(), b.device())?,
            };
            let a = solver.damping;
            for _ in 0..solver.max_iter {
                x = ((&x * (1.0 - a))? + (prob.map(&x)? * a)?)?;
            }
            let (_, stats) = solve(
                &Equilibrium::new_on(w.detach(), b.detach(), cfg.activation, cfg.backend)?,
                &crate::solver::SolverConfig {
                    max_iter: 1,
                    fallback: crate::solver::Fallback::None,
                    method: if solver.method == SolverKind::Certified {
                        SolverKind::ForwardIteration
                    } else {
                        solver.method
                    },
                    ..solver
                },
                Some(&x.detach()),
            )?;
            Ok(DeqOutput {
                x,
                stats,
                adjoint: AdjointReport::default(),
                weaker_certificates,
            })
        }
        GradientMode::ImplicitDirect
        | GradientMode::ImplicitIterative
        | GradientMode::ImplicitCertified
        | GradientMode::JacobianFree
        | GradientMode::Phantom => {
            let mut prob =
                Equilibrium::new_on(w.detach(), b.detach(), cfg.activation, cfg.backend)?;
            if let Some(c) = &cert {
                prob = prob.with_contraction(c.clone())?;
            }
            let (xstar, stats) = profile::time(Span::Solve, || {
                solve(&prob, &solver, x0.map(|t| t.detach()).as_ref())
            })?;
            let mode = cfg.gradient;
            let mut op = ImplicitGrad::new(cfg.activation, mode, cfg.adjoint)?
                .with_backend(cfg.backend)
                .with_phantom(cfg.phantom)?;
            if let Some(c) =
                cert.filter(|_| mode == GradientMode::ImplicitCertified || mode.is_approximate())
            {
                op = op.with_contraction(c);
            }
            let x = op.attach(w, b, &xstar)?;
            Ok(DeqOutput {
                x,
                stats,
                adjoint: op.report(),
                weaker_certificates,
            })
        }
    }
}

/// A contracting DEQ with input-dependent weights: hypernetworks map the features u to the
/// free variables of W(u) (d, Z, Y, V for the continuous-time parameterization; d, K, L for
/// the discrete-time one) and to the bias B(u); the layer returns the equilibrium
/// x* = Psi(W(u) x* + B(u)), which is unique because every W(u) is contracting.
///
/// ```
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use contractive_deq::{ContractiveDeq, DeqConfig};
/// let vm = VarMap::new();
/// let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
/// let cfg = DeqConfig { n: 8, ..Default::default() };
/// let deq = ContractiveDeq::new(24, cfg, vb)?;
/// let u = Tensor::randn(0f32, 1.0, (4, 24), &Device::Cpu)?;
/// let out = deq.forward_t(&u, true)?;
/// assert_eq!(out.x.dims(), &[4, 8]);
/// assert_eq!(out.stats.converged_fraction(), 1.0);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct ContractiveDeq {
    /// The network of q (none for an unconstrained W).
    d: Option<Mlp>,
    /// The networks of the matrix free variables: Z, Y, V (continuous time) or K, L
    /// (discrete time).
    mats: Vec<Mlp>,
    b: Mlp,
    input: usize,
    cfg: DeqConfig,
}

impl ContractiveDeq {
    /// A layer taking features of size `input`, with its parameters under `vb`
    /// ("q", "z", "y", "v", "b"; "q", "k", "l", "b" for the discrete-time parameterization).
    pub fn new(input: usize, cfg: DeqConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        cfg.check_precision(vb.dtype())?;
        let (n, h, s) = (cfg.n, &cfg.hidden, cfg.init_scale);
        let param = for_layer(&cfg.param);
        let mats = param
            .matrix_names()
            .iter()
            .map(|name| Mlp::new(input, h, n * n, s, vb.pp(name)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(ContractiveDeq {
            d: if param.has_diagonal() {
                Some(Mlp::new(input, h, n, s, vb.pp("q"))?)
            } else {
                None
            },
            mats,
            b: Mlp::new(input, h, n, s, vb.pp("b"))?,
            input,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DeqConfig {
        &self.cfg
    }

    /// Runs the layer on `backend` from now on (the CPU kernels where they apply, or tensor
    /// ops only).
    pub fn set_backend(&mut self, backend: Backend) {
        self.cfg.backend = backend;
    }

    /// Replaces the phantom gradient's steps and damping.
    pub fn set_phantom(&mut self, phantom: PhantomConfig) -> Result<()> {
        phantom.validate()?;
        self.cfg.phantom = phantom;
        Ok(())
    }

    /// Replaces the solvers and the gradient mode (the parameterization and sizes stay).
    pub fn set_solvers(
        &mut self,
        solver: SolverConfig,
        eval_solver: Option<SolverConfig>,
        gradient: GradientMode,
        adjoint: SolverConfig,
    ) -> Result<()> {
        let cfg = DeqConfig {
            solver,
            eval_solver,
            gradient,
            adjoint,
            ..self.cfg.clone()
        };
        cfg.validate()?;
        self.cfg = cfg;
        Ok(())
    }

    /// W(u) with its certificate, and B(u).
    pub fn synaptic(&self, u: &Tensor) -> Result<(Synaptic, Tensor)> {
        self.synaptic_t(u, true)
    }

    /// [`Self::synaptic`]; without `train`, the CPU kernels keep nothing for a backward (one
    /// that comes anyway recomputes what it needs).
    fn synaptic_t(&self, u: &Tensor, train: bool) -> Result<(Synaptic, Tensor)> {
        check_shape("ContractiveDeq input", u, &[None, Some(self.input)], || {
            format!("[batch, {}]", self.input)
        })?;
        let (bs, n) = (u.dims()[0], self.cfg.n);
        let fast = self.cfg.backend.cpu_kernels(u);
        let params = |nets: &[&Mlp]| -> Result<Tensor> {
            let mut params = Vec::new();
            for net in nets {
                params.extend(net.flat_params()?);
            }
            Ok(Tensor::cat(&params, 0)?)
        };
        let bank = |outputs: Vec<usize>| crate::cpu::hyper::HyperBank {
            input: self.input,
            hidden: self.cfg.hidden.clone(),
            outputs,
        };
        let param = for_layer(&self.cfg.param);
        let nets: Vec<&Mlp> = self.d.iter().chain(&self.mats).collect();
        let mut outputs: Vec<usize> = self.d.iter().map(|_| n).collect();
        outputs.extend(self.mats.iter().map(|_| n * n));
        if fast {
            let u = u.contiguous()?;
            let fused = param.synaptic_from_hypernetworks(Hypernetworks {
                u: &u,
                nets: &nets,
                bank: bank(outputs.clone()),
                train,
            });
            if let Some(syn) = fused {
                // The networks of the free variables and the parameterization in one op (the
                // free variables never become a graph node), and B(u)'s network in another.
                let syn = syn?;
                let b = profile::time(Span::Hypernetworks, || -> Result<_> {
                    Ok(u.apply_op2(&params(&[&self.b])?, bank(vec![n]))?)
                })?;
                return Ok((syn, b));
            }
        }
        let (d, mats, b) = profile::time(Span::Hypernetworks, || -> Result<_> {
            if fast {
                // Every network, B(u)'s included, as one fused op; its outputs side by side.
                let u = u.contiguous()?;
                let mut all = nets.clone();
                all.push(&self.b);
                let mut sizes = outputs.clone();
                sizes.push(n);
                let out = u.apply_op2(&params(&all)?, bank(sizes))?;
                let mut at = 0;
                let mut take = |k: usize| -> Result<Tensor> {
                    let t = out.narrow(1, at, k)?;
                    at += k;
                    Ok(t)
                };
                let d = self.d.as_ref().map(|_| take(n)).transpose()?;
                let mats = (0..self.mats.len())
                    .map(|_| Ok(take(n * n)?.reshape((bs, n, n))?))
                    .collect::<Result<Vec<_>>>()?;
                let b = take(n)?.contiguous()?;
                return Ok((d, mats, b));
            }
            let d = self.d.as_ref().map(|d| d.forward(u)).transpose()?;
            let mats = self
                .mats
                .iter()
                .map(|m| Ok(m.forward(u)?.reshape((bs, n, n))?))
                .collect::<Result<Vec<_>>>()?;
            Ok((d, mats, self.b.forward(u)?))
        })?;
        let syn = profile::time(Span::Parameterization, || {
            param.synaptic(d.as_ref(), &mats, self.cfg.backend)
        })?;
        Ok((syn, b))
    }

    /// The equilibrium for features u [B, input]; `train` picks the training or eval solver.
    pub fn forward_t(&self, u: &Tensor, train: bool) -> Result<DeqOutput> {
        self.forward_from(u, None, train)
    }

    /// Checks the eval solve's reported error bounds on features u [B, input]: the
    /// equilibrium is found as [`Self::forward_t`] finds it in eval mode, then every sample
    /// is solved again in f64 from it to a tolerance of `reference_tol`
    /// ([`crate::solver::check_bounds`]). Needs the certified eval solver (the bound it
    /// reports is what is checked).
    pub fn check_bounds(&self, u: &Tensor, reference_tol: f64) -> Result<BoundCheck> {
        let solver = self.cfg.eval_solver.unwrap_or(self.cfg.solver);
        let (syn, b) = self.synaptic_t(u, false)?;
        let (cert, _) = solve_certificate(&syn, &self.cfg, &solver)?;
        let cert = match (solver.method, cert) {
            (SolverKind::Certified, Some(c)) => c,
            _ => {
                return Err(Error::Config {
                    field: "solver.method",
                    reason: "checking error bounds needs the certified solver (the other solvers report no bound)".into(),
                })
            }
        };
        let prob = Equilibrium::new_on(
            syn.w.detach(),
            b.detach(),
            self.cfg.activation,
            self.cfg.backend,
        )?
        .with_contraction(cert.clone())?;
        let (x, stats) = solve(&prob, &solver, None)?;
        crate::solver::check_bounds(&prob, &cert, &x, &stats.error_bound, reference_tol)
    }

    /// As [`Self::forward_t`], warm-started from `x0` [B, n].
    pub fn forward_from(&self, u: &Tensor, x0: Option<&Tensor>, train: bool) -> Result<DeqOutput> {
        let (syn, b) = self.synaptic_t(u, train)?;
        equilibrium(&syn, &b, &self.cfg, train, x0)
    }
}

impl Module for ContractiveDeq {
    fn forward(&self, u: &Tensor) -> candle_core::Result<Tensor> {
        Ok(self.forward_t(u, false)?.x)
    }
}

/// A contracting DEQ layer with one synaptic matrix for the whole batch (a plain contracting
/// implicit layer): x* = Psi(W x* + U u + b), W from free parameters d, Z, Y, V.
///
/// ```
/// use candle_core::{DType, Device, Module, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use contractive_deq::{DeqConfig, StaticContractiveDeq};
/// let vm = VarMap::new();
/// let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
/// let deq = StaticContractiveDeq::new(10, DeqConfig { n: 6, ..Default::default() }, vb)?;
/// let x = deq.forward(&Tensor::randn(0f32, 1.0, (3, 10), &Device::Cpu)?)?;
/// assert_eq!(x.dims(), &[3, 6]);
/// # Ok::<(), candle_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct StaticContractiveDeq {
    d: Tensor,
    /// Z, Y, V (continuous time) or K, L (discrete time).
    mats: Vec<Tensor>,
    input_map: Linear,
    input: usize,
    cfg: DeqConfig,
}

impl StaticContractiveDeq {
    /// A layer taking inputs of size `input`; parameters "d", "z", "y", "v" ("d", "k", "l"
    /// for the discrete-time parameterization), "u.weight", "u.bias".
    pub fn new(input: usize, cfg: DeqConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        cfg.check_precision(vb.dtype())?;
        let param = for_layer(&cfg.param);
        if param.guarantee() == Guarantee::None {
            return Err(Error::Config {
                field: "time",
                reason: "the static layer is the parameterized one; an unconstrained static W is a plain matrix (solve it with `solver::solve`)".into(),
            });
        }
        let n = cfg.n;
        let init = Init::Randn {
            mean: 0.0,
            stdev: 1.0 / (n as f64).sqrt(),
        };
        let mats = param
            .matrix_names()
            .iter()
            .map(|name| vb.get_with_hints((n, n), name, init))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(StaticContractiveDeq {
            d: vb.get_with_hints(n, "d", Init::Const(0.0))?,
            mats,
            input_map: candle_nn::linear(input, n, vb.pp("u"))?,
            input,
            cfg,
        })
    }

    /// The shared W with its certificate (batch dimension 1).
    pub fn synaptic(&self) -> Result<Synaptic> {
        let mats = self
            .mats
            .iter()
            .map(|m| m.unsqueeze(0))
            .collect::<candle_core::Result<Vec<_>>>()?;
        for_layer(&self.cfg.param).synaptic(Some(&self.d.unsqueeze(0)?), &mats, self.cfg.backend)
    }

    /// The equilibrium for inputs u [B, input].
    pub fn forward_t(&self, u: &Tensor, train: bool) -> Result<DeqOutput> {
        check_shape(
            "StaticContractiveDeq input",
            u,
            &[None, Some(self.input)],
            || format!("[batch, {}]", self.input),
        )?;
        let bs = u.dims()[0];
        let n = self.cfg.n;
        let one = self.synaptic()?;
        let expand = |t: &Tensor| -> Result<Tensor> {
            let mut dims = t.dims().to_vec();
            dims[0] = bs;
            Ok(t.broadcast_as(dims)?.contiguous()?)
        };
        let syn = Synaptic {
            w: expand(&one.w)?,
            r: expand(&one.r)?,
            q: expand(&one.q)?,
        };
        debug_assert_eq!(syn.w.dims(), &[bs, n, n]);
        let b = self.input_map.forward(u)?;
        equilibrium(&syn, &b, &self.cfg, train, None)
    }
}

impl Module for StaticContractiveDeq {
    fn forward(&self, u: &Tensor) -> candle_core::Result<Tensor> {
        Ok(self.forward_t(u, false)?.x)
    }
}
