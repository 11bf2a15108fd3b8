//! No parameterization (`time = "none"`): W straight from its free variable, for comparison.
//! Nothing guarantees an equilibrium; `cdeq certify --search` reports which W happen to
//! contract. r = I and q = 1 stand in for a certificate that does not exist (the P = I,
//! Q = I that `certify` would then check and fail).

use candle_core::Tensor;

use super::{Guarantee, ParamConfig, Parameterization, Synaptic};
use crate::backend::Backend;
use crate::error::Result;

/// W = its free variable "w".
#[derive(Debug, Clone, Copy)]
pub struct Unconstrained(pub ParamConfig);

impl Parameterization for Unconstrained {
    fn config(&self) -> &ParamConfig {
        &self.0
    }

    fn matrix_names(&self) -> &'static [&'static str] {
        &["w"]
    }

    fn has_diagonal(&self) -> bool {
        false
    }

    fn synaptic(
        &self,
        _d: Option<&Tensor>,
        mats: &[Tensor],
        _backend: Backend,
    ) -> Result<Synaptic> {
        let [w] = mats else {
            return Err(super::wrong_count(self, mats.len()));
        };
        let (bs, n, _) = w.dims3()?;
        let r = crate::linalg::batched_eye(bs, n, w.dtype(), w.device())?;
        let q = Tensor::ones((bs, n), w.dtype(), w.device())?;
        Ok(Synaptic { w: w.clone(), r, q })
    }

    fn guarantee(&self) -> Guarantee {
        Guarantee::None
    }

    fn validate(&self) -> Result<()> {
        super::refuse_p_floor(&self.0)
    }
}
