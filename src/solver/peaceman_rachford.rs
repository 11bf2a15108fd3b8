//! Peaceman-Rachford splitting with the resolvent ((1 + a) I - a W)^-1.

use candle_core::Tensor;

use super::{matvec, Equilibrium, Method};
use crate::error::{Error, Result};
use crate::linalg::{batched_eye, batched_solve_on};

pub(super) struct PeacemanRachford {
    alpha: f64,
    /// ((1 + alpha) I - alpha W)^-1, per sample.
    resolvent: Tensor,
    u: Tensor,
}

impl PeacemanRachford {
    pub(super) fn new(prob: &Equilibrium, x0: &Tensor, alpha: f64) -> Result<Self> {
        if prob.activation.scaled_prox(x0, alpha).is_none() {
            return Err(Error::Config {
                field: "solver.method",
                reason: format!(
                    "Peaceman-Rachford needs the proximal map of the activation, known for relu, leaky_relu and identity, not {}; use forward_iteration or anderson",
                    prob.activation.name()
                ),
            });
        }
        let (b, n) = (prob.batch(), prob.dim());
        let eye = batched_eye(b, n, prob.w.dtype(), prob.w.device())?;
        let a = ((&eye * (1.0 + alpha))? - (&prob.w * alpha)?)?;
        let resolvent = batched_solve_on(&a, &eye.contiguous()?, prob.backend)?;
        Ok(PeacemanRachford {
            alpha,
            resolvent,
            u: x0.clone(),
        })
    }
}

impl Method for PeacemanRachford {
    fn step(&mut self, prob: &Equilibrium, x: &Tensor, _fx: &Tensor) -> Result<Tensor> {
        let u_half = ((x * 2.0)? - &self.u)?;
        let z = matvec(&self.resolvent, &(&u_half + (&prob.b * self.alpha)?)?)?;
        self.u = ((z * 2.0)? - &u_half)?;
        match prob.activation.scaled_prox(&self.u, self.alpha) {
            Some(r) => Ok(r?),
            None => unreachable!("checked in PeacemanRachford::new"),
        }
    }
    fn select(&mut self, idx: &Tensor) -> Result<()> {
        self.resolvent = self.resolvent.index_select(idx, 0)?;
        self.u = self.u.index_select(idx, 0)?;
        Ok(())
    }
}
