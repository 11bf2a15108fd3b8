//! Anderson acceleration (type II, memory m, Tikhonov-regularized least squares), as tensor
//! ops ([`Anderson`]) and as the CPU host loop's per-sample step ([`HostAnderson`]).

// The host step indexes the ring, the residuals and x at once.
#![allow(clippy::needless_range_loop)]

use std::collections::VecDeque;

use candle_core::{DType, Device, Tensor};

use super::rules::{anderson_weights, ring_push};
use super::{Equilibrium, Method, SolverConfig};
use crate::cpu::{lane_dot, Elem};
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

/// One sample's Anderson step on host slices: the same ring of the last m iterates and
/// damped maps, residual Gram matrix (in f64) and weights as [`Anderson`], so that both give
/// the same iterates up to rounding.
pub(crate) struct HostAnderson<T> {
    m: usize,
    lam: f64,
    beta: f64,
    a: f64,
    /// The ring: `len` rows of n, the oldest at `head`.
    xs: Vec<T>,
    gs: Vec<T>,
    head: usize,
    len: usize,
    g: Vec<T>,
    r: Vec<f64>,
    h: Vec<f64>,
    lu: Vec<f64>,
    weights: Vec<f64>,
}

impl<T: Elem> HostAnderson<T> {
    pub(super) fn new(cfg: &SolverConfig, n: usize) -> Self {
        let m = cfg.anderson_m;
        HostAnderson {
            m,
            lam: cfg.anderson_lam,
            beta: cfg.anderson_beta,
            a: cfg.damping,
            xs: vec![T::ZERO; m * n],
            gs: vec![T::ZERO; m * n],
            head: 0,
            len: 0,
            g: vec![T::ZERO; n],
            r: vec![0.0; m * n],
            h: vec![0.0; m * m],
            lu: vec![0.0; m * (m + 1)],
            weights: vec![0.0; m],
        }
    }

    /// Forgets the history (the next sample starts afresh).
    pub(crate) fn reset(&mut self) {
        (self.head, self.len) = (0, 0);
    }

    /// Pushes (x, g(x)), g the damped map, into the ring (dropping the oldest when full),
    /// then writes the mixed iterate into x.
    #[inline(always)]
    pub(crate) fn step(&mut self, x: &mut [T], fx: &[T]) {
        let (n, m) = (x.len(), self.m);
        if self.a == 1.0 {
            self.g.copy_from_slice(fx);
        } else {
            let (ca, cb) = (T::from_f64(1.0 - self.a), T::from_f64(self.a));
            for i in 0..n {
                self.g[i] = x[i] * ca + fx[i] * cb;
            }
        }
        let slot = ring_push(&mut self.head, &mut self.len, m);
        self.xs[slot * n..(slot + 1) * n].copy_from_slice(x);
        self.gs[slot * n..(slot + 1) * n].copy_from_slice(&self.g);
        let k = self.len;
        if k == 1 {
            x.copy_from_slice(&self.g);
            return;
        }
        // Rows in age order (oldest first), as the tensor-op solver stacks them.
        let head = self.head;
        let row = |i: usize| ((head + i) % m) * n;
        for i in 0..k {
            let (o, rr) = (row(i), &mut self.r[i * n..(i + 1) * n]);
            for j in 0..n {
                rr[j] = (self.gs[o + j] - self.xs[o + j]).to_f64();
            }
        }
        for i in 0..k {
            for j in 0..=i {
                let v = lane_dot(&self.r[i * n..(i + 1) * n], &self.r[j * n..(j + 1) * n]);
                self.h[i * k + j] = v;
                self.h[j * k + i] = v;
            }
        }
        if !anderson_weights(
            &self.h[..k * k],
            k,
            self.lam,
            &mut self.lu,
            &mut self.weights,
        ) {
            // A singular or non-finite system: the plain damped step.
            for (i, v) in self.weights[..k].iter_mut().enumerate() {
                *v = if i + 1 == k { 1.0 } else { 0.0 };
            }
        }
        // x <- sum_i w_i (beta g_i + (1 - beta) x_i) (x itself is in the ring already).
        let (cb, cx) = (T::from_f64(self.beta), T::from_f64(1.0 - self.beta));
        x.fill(T::ZERO);
        for i in 0..k {
            let (o, wt) = (row(i), T::from_f64(self.weights[i]));
            let (gi, xi) = (&self.gs[o..o + n], &self.xs[o..o + n]);
            if self.beta == 1.0 {
                for j in 0..n {
                    x[j] += wt * gi[j];
                }
            } else {
                for j in 0..n {
                    x[j] += wt * (gi[j] * cb + xi[j] * cx);
                }
            }
        }
    }
}
