//! Parameterizations: maps from unconstrained free variables to a synaptic matrix W with the
//! certificate it satisfies by construction (Theorem "Parameterization of weight matrices"
//! and its discrete-time and graph counterparts). Each is one implementation of
//! [`Parameterization`], in its own file:
//!
//! - [`continuous`]: the S-contracting parameterization, continuous-time MONE certificate
//!   (Table I, eq. fr_cts_mone) at rate c: W = 2 sqrt(1 - c) diag(q) S R - diag(q^2) R^2,
//!   with the Cayley S and square R, or the paper's exact S and R (`paper.rs`: remark
//!   "Unconstrained Optimization Formulation"; `s_form = "normalized"`, `p_form = "gram"`);
//! - [`discrete`]: the discrete-time MONE certificate (eq. fr_disc_mone) at factor rho, under
//!   which plain forward iteration contracts;
//! - [`graph`]: the continuous-time graph form of Theorem "Contraction of Graph FRNN";
//! - [`unconstrained`]: W straight from its free variable, no certificate (for comparison).
//!
//! [`for_layer`] and [`for_graph`] pick one from a [`ParamConfig`]: the only place that
//! matches on its time domain.

pub mod config;
pub mod continuous;
pub mod discrete;
pub mod graph;
mod paper;
pub mod unconstrained;

pub use config::{DiagonalMap, PForm, ParamConfig, SForm, TimeDomain};

pub use continuous::{synaptic_matrix, synaptic_matrix_with_ops, FreeVariables, SContracting};

pub use discrete::{discrete_synaptic, Discrete, DiscreteFreeVariables};
pub use graph::{graph_synaptic, GraphContinuous, GraphFreeVariables};
pub use unconstrained::Unconstrained;

use candle_core::{DType, Tensor};

use crate::backend::Backend;
use crate::certificates::Certificate;
use crate::error::{check_float, check_shape, Error, Result};
use crate::solver::Contraction;

/// A synaptic matrix with its certificate: W [B, n, n], a factor r of P = r^T r [B, n, n],
/// q [B, n] with Q = diag(q^-2).
#[derive(Debug, Clone)]
pub struct Synaptic {
    /// The synaptic matrix W, [B, n, n].
    pub w: Tensor,
    /// A factor of the certificate's P = r^T r, [B, n, n]: the symmetric R = P^{1/2} of
    /// the continuous-time parameterization, K of the discrete-time one. ||r x||_2 is the
    /// norm in which the network contracts.
    pub r: Tensor,
    /// The positive diagonal q, [B, n]; the certificate's Q is diag(q^-2).
    pub q: Tensor,
}

/// What every W of a parameterization satisfies by construction: the certificate `certify`
/// checks and the certified solver and adjoint iterate with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Guarantee {
    /// The continuous-time MONE certificate (eq. fr_cts_mone) at rate c: the ODE
    /// x' = -x + Psi(W x + b) contracts; iteration needs the certificate's damped step.
    Rate(f64),
    /// The discrete-time MONE certificate (eq. fr_disc_mone) at factor rho: the map
    /// x -> Psi(W x + b) itself contracts.
    Factor(f64),
    /// None: nothing guarantees an equilibrium.
    None,
}

impl Guarantee {
    /// The row of Table I it is ([`Certificate`]), None without one.
    pub fn certificate(&self) -> Option<Certificate> {
        match *self {
            Guarantee::Rate(c) => Some(Certificate::s_contraction(c)),
            Guarantee::Factor(rho) => Some(Certificate {
                model: crate::certificates::Model::FiringRate,
                nonlinearity: crate::certificates::Nonlinearity::Mone,
                time: crate::certificates::Time::Discrete { rho },
            }),
            Guarantee::None => None,
        }
    }

    /// The contraction of the layer's iteration it gives for `syn` (plain iteration with
    /// factor rho, or the continuous-time certificate's damped step).
    pub fn contraction(&self, syn: &Synaptic) -> Result<Contraction> {
        match *self {
            Guarantee::Rate(c) => Contraction::damped(syn, c),
            Guarantee::Factor(rho) => Contraction::discrete(syn, rho),
            Guarantee::None => Err(no_certificate()),
        }
    }
}

/// The error of a certified solve, fallback or adjoint asked of a W without a certificate.
pub fn no_certificate() -> Error {
    Error::Config {
        field: "time",
        reason: "an unconstrained W (time = \"none\") has no certificate: the certified solver, fallback and adjoint need time = \"continuous\" or \"discrete\"".into(),
    }
}

/// A map from free variables to a synaptic matrix W with the certificate it satisfies by
/// construction. The layers ([`crate::layers`]) own the free variables (hypernetwork outputs
/// or static matrices, named by [`Self::matrix_names`]) and call this; nothing outside this
/// module matches on the time domain. Adding one: a file with its free variables, its map
/// and its [`Guarantee`], and one line in [`for_layer`] (docs/design.md shows an example).
pub trait Parameterization: std::fmt::Debug + Send + Sync {
    /// Its settings.
    fn config(&self) -> &ParamConfig;

    /// The names of the matrix free variables, each n x n, in the order [`Self::synaptic`]
    /// takes them (the diagonal one, when there is one, is "q" or "d").
    fn matrix_names(&self) -> &'static [&'static str];

    /// Whether it has the diagonal free variable d [B, n] (q = map(d) > 0).
    fn has_diagonal(&self) -> bool {
        true
    }

    /// W [B, n, n] with its certificate (r with P = r^T r, q with Q = diag(q^-2)) from the
    /// free variables d [B, n] and the matrices [B, n, n]; `backend` picks the CPU kernels
    /// where they apply. Differentiable in the free variables.
    fn synaptic(&self, d: Option<&Tensor>, mats: &[Tensor], backend: Backend) -> Result<Synaptic>;

    /// W straight from a layer's features through its hypernetworks, as one CPU op, where
    /// this parameterization has one; None: the layer runs the networks and then
    /// [`Self::synaptic`].
    fn synaptic_from_hypernetworks(&self, _nets: Hypernetworks) -> Option<Result<Synaptic>> {
        None
    }

    /// What every W satisfies.
    fn guarantee(&self) -> Guarantee;

    /// What this parameterization asks of its config beyond the shared ranges of
    /// [`ParamConfig::validate`] (which calls it): settings it does not take are refused by
    /// name, the margin must fit inside its certificate.
    fn validate(&self) -> Result<()> {
        Ok(())
    }

    /// The certificate in words, as reports print it.
    fn label(&self) -> String {
        match self.guarantee() {
            Guarantee::Rate(c) => format!("fr_cts_mone, c = {c}"),
            Guarantee::Factor(rho) => format!("fr_disc_mone, rho = {rho}"),
            Guarantee::None => "none".into(),
        }
    }

    /// A bound k with P <= k Q that the guarantee also needs (the graph form's condition of
    /// Theorem "Contraction of Graph FRNN"), checked by `certify`; None: no such condition.
    fn metric_bound(&self) -> Option<f64> {
        None
    }
}

/// A layer's features with its hypernetworks (d's network, then the matrices'), as the CPU
/// kernels take them; built by the layers.
pub struct Hypernetworks<'a> {
    pub(crate) u: &'a Tensor,
    pub(crate) nets: &'a [&'a crate::layers::mlp::Mlp],
    pub(crate) bank: crate::cpu::hyper::HyperBank,
    pub(crate) train: bool,
}

impl Hypernetworks<'_> {
    /// The networks' parameters as one flat tensor, in their order.
    pub(crate) fn params(&self) -> Result<Tensor> {
        let mut params = Vec::new();
        for net in self.nets {
            params.extend(net.flat_params()?);
        }
        Ok(Tensor::cat(&params, 0)?)
    }
}

/// The parameterization of an image (or any vector) DEQ layer that `cfg` names: the one
/// registration of every parameterization a [`crate::ContractiveDeq`] takes.
pub fn for_layer(cfg: &ParamConfig) -> Box<dyn Parameterization> {
    match cfg.time {
        TimeDomain::Continuous => Box::new(SContracting(*cfg)),
        TimeDomain::Discrete => Box::new(Discrete(*cfg)),
        TimeDomain::Unconstrained => Box::new(Unconstrained(*cfg)),
    }
}

/// The parameterization of a graph layer that `cfg` names (the graph registration): the
/// discrete-time one is the image layer's, the continuous-time one the graph form; an
/// unconstrained W is refused (the graph layer is solved by certified iteration).
pub fn for_graph(cfg: &ParamConfig) -> Result<Box<dyn Parameterization>> {
    match cfg.time {
        TimeDomain::Discrete => Ok(Box::new(Discrete(*cfg))),
        TimeDomain::Continuous => Ok(Box::new(GraphContinuous(*cfg))),
        TimeDomain::Unconstrained => Err(Error::Config {
            field: "time",
            reason: "the graph layer is solved by certified forward iteration and needs a certificate: time = \"continuous\" or \"discrete\"".into(),
        }),
    }
}

/// `p_floor` is a discrete-time setting: refused by the other parameterizations.
pub(crate) fn refuse_p_floor(cfg: &ParamConfig) -> Result<()> {
    if cfg.p_floor > 0.0 {
        return Err(Error::Config {
            field: "p_floor",
            reason: "applies to the discrete-time parameterization (time = \"discrete\"); the continuous-time P is bounded by eps and r_max".into(),
        });
    }
    Ok(())
}

/// The continuous-time margin: the W is built at rate c + margin, which must be below 1.
pub(crate) fn check_rate_margin(cfg: &ParamConfig) -> Result<()> {
    if cfg.construction_rate() >= 1.0 {
        return Err(Error::Config {
            field: "margin",
            reason: format!("c + margin = {} + {} must be below 1", cfg.c, cfg.margin),
        });
    }
    refuse_p_floor(cfg)
}

/// d, which a parameterization with a diagonal needs.
pub(crate) fn need_diagonal(d: Option<&Tensor>) -> Result<&Tensor> {
    d.ok_or(Error::Config {
        field: "d",
        reason: "this parameterization needs its diagonal free variable d".into(),
    })
}

/// The error of a wrong number of matrix free variables.
pub(crate) fn wrong_count(p: &dyn Parameterization, got: usize) -> Error {
    Error::Config {
        field: "free variables",
        reason: format!(
            "{} matrices given, the parameterization takes {:?}",
            got,
            p.matrix_names()
        ),
    }
}

/// Checks that d is a float [batch, n]: (batch, n).
pub(crate) fn check_d(d: &Tensor) -> Result<(usize, usize)> {
    check_float("free variable d", d)?;
    match d.dims() {
        &[b, n] => Ok((b, n)),
        dims => Err(Error::Shape {
            what: "free variable d",
            expected: "[batch, n]".into(),
            actual: dims.to_vec(),
        }),
    }
}

/// Checks that every free matrix is [b, n, n] with the dtype of d.
pub(crate) fn check_matrices(
    items: &[(&'static str, &Tensor)],
    (b, n): (usize, usize),
    dtype: DType,
) -> Result<()> {
    for &(what, t) in items {
        check_shape(what, t, &[Some(b), Some(n), Some(n)], || {
            format!("[{b}, {n}, {n}]")
        })?;
        if t.dtype() != dtype {
            return Err(Error::DType {
                what,
                expected: "the dtype of d",
                actual: t.dtype(),
            });
        }
    }
    Ok(())
}

/// q = map(d), elementwise.
pub fn diagonal(d: &Tensor, map: DiagonalMap) -> Result<Tensor> {
    Ok(match map {
        DiagonalMap::Exp { bound } if bound.is_infinite() => d.exp()?,
        DiagonalMap::Exp { bound } => ((d / bound)?.tanh()? * bound)?.exp()?,
        DiagonalMap::Clamped { floor } => d.maximum(floor)?,
    })
}

/// The certificate's P = r^T r (R^2 for the symmetric R) and Q = diag(q^-2) for sample `i`,
/// in f64 row-major.
pub fn certificate_matrices(syn: &Synaptic, i: usize) -> Result<(Vec<f64>, Vec<f64>, Vec<f64>)> {
    let w = syn.w.get(i)?.to_dtype(DType::F64)?;
    let r = syn.r.get(i)?.to_dtype(DType::F64)?;
    let p = r.t()?.matmul(&r)?;
    let q = syn.q.get(i)?.to_dtype(DType::F64)?.sqr()?.recip()?;
    Ok((
        w.flatten_all()?.to_vec1()?,
        p.flatten_all()?.to_vec1()?,
        q.to_vec1()?,
    ))
}
