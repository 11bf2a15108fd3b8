//! MONE activations (slope-restricted in [0, 1]) for the equilibrium x = Psi(W x + b).

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// A diagonal activation whose slopes lie in [0, 1] (MONE), so that the S-contraction
/// certificate of the synaptic matrix applies to the network.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Activation {
    /// max(x, 0): the projection onto the non-negative orthant.
    #[default]
    Relu,
    /// x for x >= 0, `slope * x` otherwise, with slope in [0, 1].
    LeakyRelu {
        /// Slope on the negative half-line.
        slope: f64,
    },
    /// tanh(x), slopes in (0, 1].
    Tanh,
    /// 1 / (1 + e^-x), slopes in (0, 1/4].
    Sigmoid,
    /// The identity (slope 1): turns the equilibrium into a linear system.
    Identity,
}

impl Activation {
    /// Checks the parameters (the leaky slope must lie in [0, 1] to stay MONE).
    pub fn validate(&self) -> crate::Result<()> {
        if let Activation::LeakyRelu { slope } = self {
            if !(0.0..=1.0).contains(slope) {
                return Err(crate::Error::Config {
                    field: "activation.slope",
                    reason: format!(
                        "{slope} is outside [0, 1]; a MONE activation needs slopes in [0, 1]"
                    ),
                });
            }
        }
        Ok(())
    }

    /// Psi(z), elementwise.
    pub fn apply(&self, z: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Relu => z.relu(),
            Activation::LeakyRelu { slope } => {
                let neg = (z.minimum(0.0)? * *slope)?;
                z.relu()? + neg
            }
            Activation::Tanh => z.tanh(),
            Activation::Sigmoid => candle_nn::ops::sigmoid(z),
            Activation::Identity => Ok(z.clone()),
        }
    }

    /// Psi'(z), elementwise (the right derivative at the kinks of relu and leaky relu is
    /// replaced by the left one at exactly zero: relu'(0) = 0, as autograd does).
    pub fn derivative(&self, z: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Relu => z.gt(0.0)?.to_dtype(z.dtype()),
            Activation::LeakyRelu { slope } => {
                let pos = z.gt(0.0)?.to_dtype(z.dtype())?;
                // slope + (1 - slope) * [z > 0]
                (pos * (1.0 - *slope))? + *slope
            }
            Activation::Tanh => {
                let t = z.tanh()?;
                1.0 - t.sqr()?
            }
            Activation::Sigmoid => {
                let s = candle_nn::ops::sigmoid(z)?;
                &s * (1.0 - &s)?
            }
            Activation::Identity => z.ones_like(),
        }
    }

    /// The proximal map prox_{alpha f} of the convex f whose prox is Psi, for the activations
    /// where it has a closed form. Peaceman-Rachford splitting needs it.
    /// Psi'(z) at one value, as [`Self::derivative`] elementwise (ReLU's derivative at 0 is
    /// taken as 0).
    pub(crate) fn derivative_at(&self, z: f64) -> f64 {
        match self {
            Activation::Relu => f64::from(u8::from(z > 0.0)),
            Activation::LeakyRelu { slope } => slope + (1.0 - slope) * f64::from(u8::from(z > 0.0)),
            Activation::Tanh => {
                let t = z.tanh();
                1.0 - t * t
            }
            Activation::Sigmoid => {
                let s = 1.0 / (1.0 + (-z).exp());
                s * (1.0 - s)
            }
            Activation::Identity => 1.0,
        }
    }

    pub(crate) fn scaled_prox(&self, v: &Tensor, alpha: f64) -> Option<Result<Tensor>> {
        match self {
            // Indicator of the orthant: its prox is the projection for every alpha.
            Activation::Relu => Some(v.relu()),
            // f = 0: the prox is the identity.
            Activation::Identity => Some(Ok(v.clone())),
            // f(x) = (1/s - 1) x^2 / 2 on x < 0: prox_{alpha f}(v) = v / (1 + alpha (1/s - 1)) there.
            Activation::LeakyRelu { slope } if *slope > 0.0 => {
                let k = 1.0 / (1.0 + alpha * (1.0 / slope - 1.0));
                Some(v.relu().and_then(|p| p + (v.minimum(0.0)? * k)?))
            }
            Activation::LeakyRelu { .. } => Some(v.relu()),
            Activation::Tanh | Activation::Sigmoid => None,
        }
    }

    /// The name used in configs and messages.
    pub fn name(&self) -> &'static str {
        match self {
            Activation::Relu => "relu",
            Activation::LeakyRelu { .. } => "leaky_relu",
            Activation::Tanh => "tanh",
            Activation::Sigmoid => "sigmoid",
            Activation::Identity => "identity",
        }
    }
}
