//! The parameterization's configuration: time domain, rate or factor, the maps of S, P and
//! q, with its validation.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How the free vector `d` becomes the positive diagonal `q` (Q = diag(q^-2)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum DiagonalMap {
    /// q = e^{d} with d softly bounded to [-bound, bound] by `bound * tanh(d / bound)`:
    /// the paper's e^d, with the conditioning of Q capped at e^{4 bound}. `bound = inf` is
    /// the paper's exact q = e^d, unbounded.
    Exp {
        /// Bound on |log q|; the condition number of Q is at most e^{4 bound} (inf: none).
        bound: f64,
    },
    /// q = max(d, floor): the reference implementation's clamp (floor 1e-5 there).
    Clamped {
        /// The smallest value of q.
        floor: f64,
    },
}

impl Default for DiagonalMap {
    fn default() -> Self {
        DiagonalMap::Exp { bound: 2.0 }
    }
}

/// Which certificate of Table I every W satisfies by construction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TimeDomain {
    /// The continuous-time MONE certificate (eq. fr_cts_mone, S-contraction) with rate `c`:
    /// the ODE x' = -x + Psi(W x + b) contracts; the map x -> Psi(W x + b) need not.
    #[default]
    Continuous,
    /// The discrete-time MONE certificate (eq. fr_disc_mone) with factor `rho`: the map
    /// x -> Psi(W x + b) itself contracts with factor rho ([`super::discrete`]).
    Discrete,
    /// No certificate (`time = "none"`): W straight from its hypernetwork, for comparison.
    /// Nothing guarantees an equilibrium; `cdeq certify --search` reports which W(u) happen
    /// to contract. The certified solver and adjoint are refused.
    #[serde(rename = "none")]
    Unconstrained,
}

/// How the contraction S (||S||_2 <= 1) of the continuous-time form is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SForm {
    /// S = (I + M)^-1 (I - M), M = Z^T Z + eps I + Y - Y^T (Cayley; one solve).
    #[default]
    Cayley,
    /// S = X (I + X^T X)^{-1/2}, X = Z: the paper's remark "Unconstrained Optimization
    /// Formulation" (an eigendecomposition per sample; CPU only).
    Normalized,
}

/// How P of the continuous-time form is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PForm {
    /// P = R^2 with R = V^T V + eps I (bounded by `r_max`).
    #[default]
    Square,
    /// P = V^T V + eps I, R = P^{1/2}: the paper's remark (an eigendecomposition per sample;
    /// CPU only; `r_max` does not apply).
    Gram,
}

/// Settings of the parameterization.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ParamConfig {
    /// Continuous-time (rate `c`) or discrete-time (factor `rho`) certificate.
    pub time: TimeDomain,
    /// Contraction factor rho in (0, 1) of the discrete-time parameterization.
    pub rho: f64,
    /// Contraction rate c in [0, 1) of the continuous-time FRNN.
    pub c: f64,
    /// The continuous-time form's S.
    pub s_form: SForm,
    /// The continuous-time form's P.
    pub p_form: PForm,
    /// The eps added to Z^T Z and V^T V (keeps M and R well conditioned).
    pub eps: f64,
    /// How q is made positive.
    pub diagonal: DiagonalMap,
    /// Bound on ||R - eps I||_2: V^T V is scaled by r_max / (r_max + ||V||_F^2), which leaves
    /// small V as they are and keeps R, hence W, bounded for any V. Infinity (`inf` in TOML):
    /// R = V^T V + eps I unbounded, as the reference (whose W(u) grows to norms of 1e3 and
    /// more in training).
    pub r_max: f64,
    /// Room the construction leaves inside the certificate, so that it survives rounding W
    /// to the model's precision. Continuous time: W is built at rate `c + margin` and
    /// certified at `c`, so the Schur complement of the LMI's Q-block is at most
    /// `-2 margin P`. Discrete time: W is built at factor `sqrt(rho^2 - margin (1 + rho^2))`
    /// with P scaled by `1 - margin`, and the LMI at `rho` is at most
    /// `-margin / (1 - margin) diag(P, P)` ([`super::discrete`]). 0: the boundary of the
    /// certified set is reachable (the paper's construction).
    pub margin: f64,
    /// Floor on the discrete-time metric: P >= 2 p_floor Q, so that P's condition number is
    /// at most cond(Q) / p_floor. 0: none (P is singular when I + K is). The
    /// continuous-time P is bounded by `eps` and `r_max` instead.
    pub p_floor: f64,
}

impl Default for ParamConfig {
    fn default() -> Self {
        ParamConfig {
            time: TimeDomain::Continuous,
            rho: 0.9,
            c: 0.01,
            s_form: SForm::Cayley,
            p_form: PForm::Square,
            eps: 0.001,
            diagonal: DiagonalMap::default(),
            r_max: 8.0,
            margin: 0.0,
            p_floor: 0.0,
        }
    }
}

impl ParamConfig {
    /// The discrete-time parameterization at factor `rho`, the other settings default.
    pub fn discrete(rho: f64) -> Self {
        ParamConfig {
            time: TimeDomain::Discrete,
            rho,
            ..Default::default()
        }
    }

    /// True for the forms the fused CPU kernel computes (Cayley S, P = R^2).
    pub fn is_fused_form(&self) -> bool {
        self.s_form == SForm::Cayley && self.p_form == PForm::Square
    }

    /// The rate the continuous-time W is built at: `c + margin`.
    pub fn construction_rate(&self) -> f64 {
        self.c + self.margin
    }

    /// The factor the discrete-time W is built at: `sqrt(rho^2 - margin (1 + rho^2))`.
    pub fn construction_factor(&self) -> f64 {
        (self.rho * self.rho - self.margin * (1.0 + self.rho * self.rho)).sqrt()
    }

    fn validate_margin(&self) -> Result<()> {
        if !(self.margin >= 0.0 && self.margin.is_finite()) {
            return Err(Error::Config {
                field: "margin",
                reason: format!("{} must be a number >= 0", self.margin),
            });
        }
        if !(0.0..1.0).contains(&self.p_floor) {
            return Err(Error::Config {
                field: "p_floor",
                reason: format!("{} is outside [0, 1)", self.p_floor),
            });
        }
        Ok(())
    }

    /// Checks ranges: c in [0, 1), eps > 0, positive floor or bound, then what the
    /// parameterization `time` names asks of the config
    /// ([`super::Parameterization::validate`]: the margin inside its certificate, the
    /// settings it takes).
    pub fn validate(&self) -> Result<()> {
        if !(self.rho > 0.0 && self.rho < 1.0) {
            return Err(Error::Config {
                field: "rho",
                reason: format!("{} is outside (0, 1)", self.rho),
            });
        }
        if !(0.0..1.0).contains(&self.c) {
            return Err(Error::Config {
                field: "c",
                reason: format!("{} is outside [0, 1)", self.c),
            });
        }
        self.validate_margin()?;
        if !(self.eps > 0.0 && self.eps.is_finite()) {
            return Err(Error::Config {
                field: "eps",
                reason: format!("{} must be a positive number", self.eps),
            });
        }
        if !(self.r_max > 0.0) {
            return Err(Error::Config {
                field: "r_max",
                reason: format!("{} must be positive (inf for no bound)", self.r_max),
            });
        }
        match self.diagonal {
            DiagonalMap::Exp { bound } if !(bound > 0.0) => Err(Error::Config {
                field: "diagonal.bound",
                reason: format!(
                    "{bound} must be positive (inf: q = e^d unbounded, the paper's form)"
                ),
            }),
            DiagonalMap::Clamped { floor } if !(floor > 0.0 && floor.is_finite()) => {
                Err(Error::Config {
                    field: "diagonal.floor",
                    reason: format!("{floor} must be a positive number"),
                })
            }
            _ => Ok(()),
        }?;
        super::for_layer(self).validate()
    }
}
