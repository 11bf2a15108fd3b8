//! The solver's configuration: method, tolerances, budget, fallback.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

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
    /// Broyden's method with limited memory (`broyden_m` rank-one pairs, the oldest dropped).
    Broyden,
    /// Forward iteration with the step, the factor and the stopping rule of the problem's
    /// contraction certificate ([`super::certified`]): the reported error is a proven bound.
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
    /// Broyden's memory: the rank-one pairs kept (>= 1); its memory is 2 m n a sample
    /// whatever the iteration count.
    pub broyden_m: usize,
    /// A sample whose best residual has not improved by 0.1% in this many iterations is
    /// stopped as stalled (0 disables the check).
    pub stall_patience: usize,
    /// Samples that end without converging are solved again from zero by this method
    /// (flagged in [`super::SolveStats::fell_back`]); `none` disables the second try.
    pub fallback: Fallback,
    /// Where the certified solver's step and factor come from.
    pub certificate: CertificateSource,
}

/// The contraction certificate behind certified forward iteration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum CertificateSource {
    /// The parameterization's own P and Q: the factor rho of a discrete-time W, the
    /// worst-case step of the continuous-time certificate ([`super::Contraction::damped`]).
    #[default]
    Parameterization,
    /// A metric searched per sample for the damped iteration itself
    /// ([`super::Contraction::searched`], [`crate::search::damped_iteration`]): far larger
    /// steps for continuous-time models, about 0.3 s a sample for n = 32.
    Search,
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
    pub(crate) fn kind(self) -> Option<SolverKind> {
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
            broyden_m: 8,
            stall_patience: 30,
            fallback: Fallback::PeacemanRachford,
            certificate: CertificateSource::Parameterization,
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
        if self.broyden_m == 0 {
            return bad("broyden_m", "must be at least 1".into());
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
