//! Damped forward iteration: x <- (1 - a) x + a f(x).

use candle_core::Tensor;

use super::{Equilibrium, Method};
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
