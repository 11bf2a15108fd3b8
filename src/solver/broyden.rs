//! Broyden's method with limited memory ("good" Broyden on the inverse Jacobian), as tensor
//! ops ([`Broyden`]) and as the CPU host loop's per-sample step ([`HostBroyden`]).
//!
//! It finds a zero of g(x) = f(x) - x. H approximates the inverse Jacobian of g, starting
//! from H0 = -a I (so the first step, x + a g(x), is the damped forward step), and the
//! iteration is x_{k+1} = x_k - H_k g_k. After each step, with s = x_k - x_{k-1} and
//! y = g_k - g_{k-1}, the good Broyden update
//!
//! ```text
//! H <- H + (s - H y) s^T H / (s^T H y)
//! ```
//!
//! is the rank-one correction that makes H y = s (the secant condition) and changes H only
//! on the direction s^T H. H is stored as H0 + sum_i u_i v_i^T with u = (s - H y) / (s^T H y)
//! and v = H^T s: two vectors a step. **The memory is bounded**: at most `broyden_m` pairs are
//! kept; the oldest is dropped when a new one comes, so a solve of any length holds 2 m n
//! numbers a sample (TorchDEQ's limited-memory Broyden grows to its iteration budget). An
//! update whose denominator s^T H y is zero, tiny against ||s|| ||H y||, or not finite is
//! skipped (its pair stored as zeros), the failure mode other libraries report as a
//! singular system. A sample whose residual ||g|| more than doubles in a step restarts: its
//! pairs are zeroed, so its next step is the damped forward step (which contracts, for a
//! contracting layer, where a quasi-Newton step need not).
//!
//! Broyden reports a residual, not a proven bound: for a certified equilibrium use
//! `method = "certified"`.

// The host step indexes the ring and x at once.
#![allow(clippy::needless_range_loop)]

use std::collections::VecDeque;

use candle_core::{DType, Tensor, D};

use super::rules::ring_push;
use super::{Equilibrium, Method, SolverConfig};
use crate::cpu::{lane_dot, Elem};
use crate::error::Result;

/// An update is skipped when |s^T H y| <= SINGULAR ||s|| ||H y||.
const SINGULAR: f64 = 1e-10;

/// A sample restarts (its pairs zeroed: the next step is the damped forward step) when its
/// residual ||g|| grew beyond RESTART times the previous one.
pub(crate) const RESTART: f64 = 2.0;

pub(super) struct Broyden {
    pub(super) m: usize,
    pub(super) a: f64,
    /// The pairs (u_i, v_i), [B, n] each, oldest first.
    pub(super) us: VecDeque<Tensor>,
    pub(super) vs: VecDeque<Tensor>,
    /// The previous iterate and its g.
    pub(super) prev: Option<(Tensor, Tensor)>,
}

/// Per-sample dot products of [B, n] tensors: [B, 1].
fn dot(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    (a * b)?.sum_keepdim(D::Minus1)
}

impl Broyden {
    /// H z = -a z + sum_i u_i (v_i . z).
    fn apply(&self, z: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = (z * -self.a)?;
        for (u, v) in self.us.iter().zip(&self.vs) {
            h = (h + u.broadcast_mul(&dot(v, z)?)?)?;
        }
        Ok(h)
    }

    /// H^T z = -a z + sum_i v_i (u_i . z).
    fn apply_transpose(&self, z: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = (z * -self.a)?;
        for (u, v) in self.us.iter().zip(&self.vs) {
            h = (h + v.broadcast_mul(&dot(u, z)?)?)?;
        }
        Ok(h)
    }
}

impl Method for Broyden {
    fn step(&mut self, _prob: &Equilibrium, x: &Tensor, fx: &Tensor) -> Result<Tensor> {
        let g = (fx - x)?;
        if let Some((xp, gp)) = self.prev.take() {
            // Restart the samples whose residual grew: zero their pairs.
            let grew: Vec<f64> = dot(&g, &g)?
                .to_dtype(DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?
                .iter()
                .zip(
                    dot(&gp, &gp)?
                        .to_dtype(DType::F64)?
                        .flatten_all()?
                        .to_vec1::<f64>()?,
                )
                .map(|(&now, before)| {
                    if now.sqrt() > RESTART * before.sqrt() {
                        0.0
                    } else {
                        1.0
                    }
                })
                .collect();
            if grew.contains(&0.0) {
                let keep = Tensor::from_vec(grew, (g.dims()[0], 1), &candle_core::Device::Cpu)?
                    .to_dtype(x.dtype())?
                    .to_device(x.device())?;
                for u in self.us.iter_mut() {
                    *u = u.broadcast_mul(&keep)?;
                }
            }
            let s = (x - &xp)?;
            let y = (&g - &gp)?;
            let hy = self.apply(&y)?;
            let den = dot(&s, &hy)?;
            let scale = (dot(&s, &s)?.sqrt()? * dot(&hy, &hy)?.sqrt()?)?;
            // Samples whose update is skipped get u = 0 (a pair that changes nothing).
            let den64 = den.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
            let scale64 = scale
                .to_dtype(DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?;
            let keep: Vec<f64> = den64
                .iter()
                .zip(&scale64)
                .map(|(&d, &sc)| {
                    if d.is_finite() && d.abs() > SINGULAR * sc && sc.is_finite() {
                        1.0 / d
                    } else {
                        0.0
                    }
                })
                .collect();
            let inv = Tensor::from_vec(keep, (den64.len(), 1), &candle_core::Device::Cpu)?
                .to_dtype(x.dtype())?
                .to_device(x.device())?;
            let u = (&s - &hy)?.broadcast_mul(&inv)?;
            let v = self.apply_transpose(&s)?;
            if self.us.len() == self.m {
                self.us.pop_front();
                self.vs.pop_front();
            }
            self.us.push_back(u);
            self.vs.push_back(v);
        }
        let next = (x - self.apply(&g)?)?;
        self.prev = Some((x.clone(), g));
        Ok(next)
    }

    fn select(&mut self, idx: &Tensor) -> Result<()> {
        for t in self.us.iter_mut().chain(self.vs.iter_mut()) {
            *t = t.index_select(idx, 0)?;
        }
        if let Some((x, g)) = &mut self.prev {
            *x = x.index_select(idx, 0)?;
            *g = g.index_select(idx, 0)?;
        }
        Ok(())
    }
}

/// One sample's Broyden step on host slices: the same pairs, order and skipping rule as
/// [`Broyden`], so that both give the same iterates up to rounding.
pub(crate) struct HostBroyden<T> {
    m: usize,
    a: f64,
    /// The ring of pairs: `len` rows of n each, the oldest at `head`.
    us: Vec<T>,
    vs: Vec<T>,
    head: usize,
    len: usize,
    /// The previous iterate and its g (valid when `started`).
    xp: Vec<T>,
    gp: Vec<T>,
    started: bool,
    g: Vec<T>,
    s: Vec<T>,
    y: Vec<T>,
    hy: Vec<T>,
    v: Vec<T>,
}

impl<T: Elem> HostBroyden<T> {
    pub(super) fn new(cfg: &SolverConfig, n: usize) -> Self {
        let m = cfg.broyden_m;
        HostBroyden {
            m,
            a: cfg.damping,
            us: vec![T::ZERO; m * n],
            vs: vec![T::ZERO; m * n],
            head: 0,
            len: 0,
            xp: vec![T::ZERO; n],
            gp: vec![T::ZERO; n],
            started: false,
            g: vec![T::ZERO; n],
            s: vec![T::ZERO; n],
            y: vec![T::ZERO; n],
            hy: vec![T::ZERO; n],
            v: vec![T::ZERO; n],
        }
    }

    /// Forgets the history (the next sample starts afresh).
    pub(crate) fn reset(&mut self) {
        (self.head, self.len, self.started) = (0, 0, false);
    }

    /// out = H z (or H^T z with `transpose`), oldest pair first as the tensor form sums.
    #[inline(always)]
    fn apply(&self, z: &[T], out: &mut [T], transpose: bool) {
        let n = z.len();
        let ma = T::from_f64(-self.a);
        for j in 0..n {
            out[j] = z[j] * ma;
        }
        for i in 0..self.len {
            let o = ((self.head + i) % self.m) * n;
            let (u, v) = (&self.us[o..o + n], &self.vs[o..o + n]);
            let (along, by) = if transpose { (v, u) } else { (u, v) };
            let c = lane_dot(by, z);
            for j in 0..n {
                out[j] += along[j] * c;
            }
        }
    }

    /// The next iterate from x and f(x), written into x.
    #[inline(always)]
    pub(crate) fn step(&mut self, x: &mut [T], fx: &[T]) {
        let n = x.len();
        for j in 0..n {
            self.g[j] = fx[j] - x[j];
        }
        if self.started {
            let (now, before) = (lane_dot(&self.g, &self.g), lane_dot(&self.gp, &self.gp));
            if now.to_f64().sqrt() > RESTART * before.to_f64().sqrt() {
                self.us.fill(T::ZERO);
            }
            for j in 0..n {
                self.s[j] = x[j] - self.xp[j];
                self.y[j] = self.g[j] - self.gp[j];
            }
            let mut hy = std::mem::take(&mut self.hy);
            self.apply(&self.y, &mut hy, false);
            let den = lane_dot(&self.s, &hy).to_f64();
            let scale =
                lane_dot(&self.s, &self.s).to_f64().sqrt() * lane_dot(&hy, &hy).to_f64().sqrt();
            let inv = if den.is_finite() && den.abs() > SINGULAR * scale && scale.is_finite() {
                T::from_f64(1.0 / den)
            } else {
                T::ZERO
            };
            let mut v = std::mem::take(&mut self.v);
            self.apply(&self.s, &mut v, true);
            let slot = ring_push(&mut self.head, &mut self.len, self.m);
            let o = slot * n;
            for j in 0..n {
                self.us[o + j] = (self.s[j] - hy[j]) * inv;
            }
            self.vs[o..o + n].copy_from_slice(&v);
            (self.hy, self.v) = (hy, v);
        }
        self.xp.copy_from_slice(x);
        self.gp.copy_from_slice(&self.g);
        self.started = true;
        // x <- x - H g.
        let mut hg = std::mem::take(&mut self.hy);
        self.apply(&self.g, &mut hg, false);
        for j in 0..n {
            x[j] -= hg[j];
        }
        self.hy = hg;
    }
}
