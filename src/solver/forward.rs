//! Damped forward iteration: x <- (1 - a) x + a f(x), as tensor ops ([`ForwardIteration`])
//! and as the CPU host loop's per-sample step ([`HostForward`]).

use candle_core::Tensor;

use super::{Equilibrium, Method};
use crate::cpu::Elem;
use crate::error::Result;

pub(super) struct ForwardIteration {
    pub(super) a: f64,
}

impl Method for ForwardIteration {
    fn step(&mut self, _prob: &Equilibrium, x: &Tensor, fx: &Tensor) -> Result<Tensor> {
        if self.a == 1.0 {
            return Ok(fx.clone());
        }
        Ok(((x * (1.0 - self.a))? + (fx * self.a)?)?)
    }
    fn select(&mut self, _idx: &Tensor) -> Result<()> {
        Ok(())
    }
}

/// One sample's damped step on host slices.
pub(crate) struct HostForward {
    pub(super) a: f64,
}

impl HostForward {
    /// x <- (1 - a) x + a f(x), in place.
    #[inline(always)]
    pub(crate) fn step<T: Elem>(&mut self, x: &mut [T], fx: &[T]) {
        if self.a == 1.0 {
            x.copy_from_slice(fx);
            return;
        }
        let (ca, cb) = (T::from_f64(1.0 - self.a), T::from_f64(self.a));
        for (xi, &fi) in x.iter_mut().zip(fx) {
            *xi = *xi * ca + fi * cb;
        }
    }
}
