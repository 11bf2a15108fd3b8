//! Anderson acceleration (type II, memory m, Tikhonov-regularized least squares).

use std::collections::VecDeque;

use candle_core::{DType, Device, Tensor};

use super::rules::anderson_weights;
use super::{Equilibrium, Method};
use crate::error::Result;

pub(super) struct Anderson {
    pub(super) m: usize,
    pub(super) lam: f64,
    pub(super) beta: f64,
    pub(super) a: f64,
    pub(super) xs: VecDeque<Tensor>,
    pub(super) gs: VecDeque<Tensor>,
}

impl Method for Anderson {
    fn step(&mut self, _prob: &Equilibrium, x: &Tensor, fx: &Tensor) -> Result<Tensor> {
        let g = if self.a == 1.0 {
            fx.clone()
        } else {
            ((x * (1.0 - self.a))? + (fx * self.a)?)?
        };
        if self.xs.len() == self.m {
            self.xs.pop_front();
            self.gs.pop_front();
        }
        self.xs.push_back(x.clone());
        self.gs.push_back(g.clone());
        let k = self.xs.len();
        if k == 1 {
            return Ok(g);
        }
        let xs = Tensor::stack(self.xs.make_contiguous(), 1)?; // [B, k, n]
        let gs = Tensor::stack(self.gs.make_contiguous(), 1)?;
        let r = (&gs - &xs)?.to_dtype(DType::F64)?;
        let h = r
            .matmul(&r.transpose(1, 2)?)?
            .flatten_all()?
            .to_vec1::<f64>()?;
        let bs = h.len() / (k * k);
        let mut weights = vec![0.0; bs * k];
        let mut scratch = vec![0.0; k * (k + 1)];
        for (hs, w) in h.chunks_exact(k * k).zip(weights.chunks_exact_mut(k)) {
            if !anderson_weights(hs, k, self.lam, &mut scratch, w) {
                // A singular or non-finite system: fall back to the plain damped step.
                for (i, v) in w.iter_mut().enumerate() {
                    *v = if i + 1 == k { 1.0 } else { 0.0 };
                }
            }
        }
        let alpha = Tensor::from_vec(weights, (bs, 1, k), &Device::Cpu)?
            .to_dtype(x.dtype())?
            .to_device(x.device())?;
        let mixed_g = alpha.matmul(&gs)?.squeeze(1)?;
        if self.beta == 1.0 {
            return Ok(mixed_g);
        }
        let mixed_x = alpha.matmul(&xs)?.squeeze(1)?;
        Ok(((mixed_g * self.beta)? + (mixed_x * (1.0 - self.beta))?)?)
    }
    fn select(&mut self, idx: &Tensor) -> Result<()> {
        for t in self.xs.iter_mut().chain(self.gs.iter_mut()) {
            *t = t.index_select(idx, 0)?;
        }
        Ok(())
    }
}
