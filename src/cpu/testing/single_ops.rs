//! The fused block's stages as single candle ops (dense convolution, depthwise convolution,
//! batch norm + ReLU) and one block as an op: the units the kernel tests check against
//! candle's own ops, one stage at a time. The model runs the whole trunk as one op
//! ([`crate::cpu::FusedTrunk`]); these wrappers exist for the tests only.

use crate::cpu::batch_norm::*;
use crate::cpu::conv::*;
use crate::cpu::depthwise::*;
use crate::cpu::*;
use candle_core::CustomOp3;

// --- conv ---

/// Dense convolution, stride 1, kernel 1 (no padding) or 3 (padding 1), with bias:
/// x [B, Ci, H, W], w [Co, Ci, k, k], b `[Co]` -> [B, Co, H, W].
#[derive(Debug, Clone, Copy)]
pub struct Conv2dDense {
    /// Kernel size: 1 or 3.
    pub k: usize,
}

impl Conv2dDense {
    fn fwd<T: Elem>(
        &self,
        x: &[T],
        w: &[T],
        bias: &[T],
        (b, ci, h, wd): (usize, usize, usize, usize),
        co: usize,
    ) -> Vec<T> {
        let hw = h * wd;
        let kk = ci * self.k * self.k;
        let mut out = vec![T::ZERO; b * co * hw];
        out.par_chunks_mut(co * hw).enumerate().for_each_init(
            || vec![T::ZERO; if self.k == 3 { kk * hw } else { 0 }],
            |col, (s, o)| {
                conv_sample_fwd(
                    &x[s * ci * hw..(s + 1) * ci * hw],
                    w,
                    Some(bias),
                    (ci, co, self.k),
                    h,
                    wd,
                    col,
                    o,
                )
            },
        );
        out
    }

    /// (dx, dw, db) for upstream gradient g (dx empty unless `want_dx`).
    fn bwd<T: Elem>(
        &self,
        x: &[T],
        w: &[T],
        g: &[T],
        (b, ci, h, wd): (usize, usize, usize, usize),
        co: usize,
        want_dx: bool,
    ) -> (Vec<T>, Vec<T>, Vec<T>) {
        let (hw, kk) = (h * wd, ci * self.k * self.k);
        let mut dx = vec![T::ZERO; if want_dx { b * ci * hw } else { b }];
        let dx_chunk = if want_dx { ci * hw } else { 1 };
        // Per-sample weight and bias gradients, reduced afterwards (deterministic order).
        let mut dws = vec![T::ZERO; b * (co * kk + co)];
        let scratch = if self.k == 3 { kk * hw } else { 0 };
        dx.par_chunks_mut(dx_chunk)
            .zip(dws.par_chunks_mut(co * kk + co))
            .enumerate()
            .for_each_init(
                || (vec![T::ZERO; scratch], vec![T::ZERO; scratch]),
                |(col, dcol), (s, (dxs, dwb))| {
                    let (dw, db) = dwb.split_at_mut(co * kk);
                    let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                    let gs = &g[s * co * hw..(s + 1) * co * hw];
                    conv_sample_bwd(
                        xs,
                        w,
                        gs,
                        (ci, co, self.k),
                        h,
                        wd,
                        col,
                        true,
                        dcol,
                        want_dx.then_some(dxs),
                        dw,
                        db,
                    );
                },
            );
        let mut dw = reduce_chunks(&dws, co * kk + co);
        let db = dw.split_off(co * kk);
        (dx, dw, db)
    }
}

impl CustomOp3 for Conv2dDense {
    fn name(&self) -> &'static str {
        "conv2d-dense"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = dims4(l1)?;
        let (co, ci, kh, kw) = dims4(l2)?;
        if ci != d.1 || kh != self.k || kw != self.k {
            candle_core::bail!(
                "conv2d-dense: weight {:?} does not fit input {:?}",
                l2.dims(),
                l1.dims()
            )
        }
        let out = by_dtype!(s1.dtype(), "conv2d-dense", T => T::to_cpu_storage_owned(self.fwd::<T>(
            slice(s1, l1)?,
            slice(s2, l2)?,
            slice(s3, l3)?,
            d,
            co,
        )));
        Ok((out, Shape::from((d.0, co, d.2, d.3))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = x.dims4()?;
        let co = w.dims()[0];
        let want_dx = needs_grad(x);
        let _ = b;
        Ok(by_dtype!(x.dtype(), "conv2d backward", T => {
            let (a, b, c) = with_slices::<T, _>(&[x, w, g], |s| {
                self.bwd::<T>(s[0], s[1], s[2], d, co, want_dx)
            })?;
            (
                if want_dx {
                    Some(tensor(a, x.dims())?)
                } else {
                    None
                },
                Some(tensor(b, w.dims())?),
                Some(tensor(c, &[co])?),
            )
        }))
    }
}

/// Dense convolution (kernel 1 or 3, padding k / 2) with bias, on the fast path.
pub fn conv2d(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let k = w.dims4()?.2;
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, Conv2dDense { k })
}

// --- depthwise ---

/// Depthwise 3x3 convolution, padding 1, with bias: x [B, C, H, W], w [C, 1, 3, 3], b `[C]`.
#[derive(Debug, Clone, Copy)]
pub struct DepthwiseConv3x3;

multiversion! {
    /// [`depthwise_sample_fwd`], vectorized for the CPU.
    pub(super) fn depthwise_fwd<T>(
        x: &[T],
        w: &[T],
        bias: &[T],
        dims: (usize, usize, usize),
        sc: &mut DepthwiseScratch<T>,
        out: &mut [T],
    ) {
        let (c, h, wd) = dims;
        depthwise_sample_fwd(x, w, bias, c, h, wd, sc, out)
    }
}

multiversion! {
    /// [`depthwise_sample_bwd`] with the input gradient, vectorized for the CPU.
    pub(super) fn depthwise_bwd<T>(
        x: &[T],
        w: &[T],
        g: &[T],
        dims: (usize, usize, usize),
        sc: &mut DepthwiseScratch<T>,
        dx: &mut [T],
        dwb: &mut [T],
    ) {
        let (c, h, wd) = dims;
        depthwise_sample_bwd(x, w, g, c, h, wd, sc, Some(dx), dwb)
    }
}

impl DepthwiseConv3x3 {
    fn fwd<T: Elem>(
        x: &[T],
        w: &[T],
        bias: &[T],
        (_, c, h, wd): (usize, usize, usize, usize),
    ) -> Vec<T> {
        let chw = c * h * wd;
        let mut out = vec![T::ZERO; x.len()];
        out.par_chunks_mut(chw).enumerate().for_each_init(
            || DepthwiseScratch::new(h, wd),
            |sc, (s, o)| depthwise_fwd(&x[s * chw..(s + 1) * chw], w, bias, (c, h, wd), sc, o),
        );
        out
    }

    fn bwd<T: Elem>(
        x: &[T],
        w: &[T],
        g: &[T],
        (b, c, h, wd): (usize, usize, usize, usize),
    ) -> (Vec<T>, Vec<T>, Vec<T>) {
        let chw = c * h * wd;
        let mut dx = vec![T::ZERO; x.len()];
        let mut per_sample = vec![T::ZERO; b * c * 10];
        dx.par_chunks_mut(chw)
            .zip(per_sample.par_chunks_mut(c * 10))
            .enumerate()
            .for_each_init(
                || DepthwiseScratch::new(h, wd),
                |sc, (s, (d, acc))| {
                    let (xs, gs) = (&x[s * chw..(s + 1) * chw], &g[s * chw..(s + 1) * chw]);
                    depthwise_bwd(xs, w, gs, (c, h, wd), sc, d, acc)
                },
            );
        let mut dw = reduce_chunks(&per_sample, c * 10);
        let db = dw.split_off(c * 9);
        (dx, dw, db)
    }
}

impl CustomOp3 for DepthwiseConv3x3 {
    fn name(&self) -> &'static str {
        "depthwise-conv3x3"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = dims4(l1)?;
        if l2.dims() != [d.1, 1, 3, 3] {
            candle_core::bail!(
                "depthwise-conv3x3: weight {:?} does not fit input {:?}",
                l2.dims(),
                l1.dims()
            )
        }
        let out = by_dtype!(s1.dtype(), "depthwise-conv3x3", T => T::to_cpu_storage_owned(Self::fwd::<T>(
            slice(s1, l1)?,
            slice(s2, l2)?,
            slice(s3, l3)?,
            d,
        )));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = x.dims4()?;
        let c = d.1;
        let (dx, dw, db) = by_dtype!(x.dtype(), "depthwise-conv3x3 backward", T => {
            let (a, b, cc) =
                with_slices::<T, _>(&[x, w, g], |s| Self::bwd::<T>(s[0], s[1], s[2], d))?;
            (
                tensor(a, x.dims())?,
                tensor(b, w.dims())?,
                tensor(cc, &[c])?,
            )
        });
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// Depthwise 3x3 convolution with bias, on the fast path.
pub fn depthwise_conv3x3(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, DepthwiseConv3x3)
}

// --- batch_norm ---

/// y = relu(scale x + shift) for the C planes of one sample.
#[inline(always)]
pub(super) fn bn_relu_sample<T: Elem>(x: &[T], scale: &[T], shift: &[T], hw: usize, y: &mut [T]) {
    for ch in 0..scale.len() {
        let (k, s) = (scale[ch], shift[ch]);
        for (o, v) in y[ch * hw..(ch + 1) * hw]
            .iter_mut()
            .zip(&x[ch * hw..(ch + 1) * hw])
        {
            let t = k * *v + s;
            *o = if t > T::ZERO { t } else { T::ZERO };
        }
    }
}

/// Per-channel mean and biased variance of x [B, C, HW] (f64 accumulation per sample).
pub(super) fn channel_stats<T: Elem>(
    x: &[T],
    b: usize,
    c: usize,
    hw: usize,
) -> (Vec<f64>, Vec<f64>) {
    let mut partial = vec![0.0f64; b * 2 * c];
    partial
        .par_chunks_mut(2 * c)
        .enumerate()
        .for_each(|(s, part)| {
            for ch in 0..c {
                let (mut a, mut a2) = (0.0f64, 0.0f64);
                for v in &x[(s * c + ch) * hw..(s * c + ch + 1) * hw] {
                    let v = v.to_f64();
                    a += v;
                    a2 += v * v;
                }
                part[ch] = a;
                part[c + ch] = a2;
            }
        });
    finish_stats(&reduce_chunks(&partial, 2 * c), c, (b * hw) as f64)
}

impl BatchNormRelu {
    fn fwd<T: Elem>(
        &self,
        x: &[T],
        gamma: &[T],
        beta: &[T],
        (b, c, h, w): (usize, usize, usize, usize),
    ) -> Vec<T> {
        let hw = h * w;
        let (mean, var) = match &self.running {
            Some(r) => r.clone(),
            None => {
                let st = channel_stats(x, b, c, hw);
                if let Ok(mut g) = self.batch_stats.lock() {
                    *g = Some(st.clone());
                }
                st
            }
        };
        let (scale, shift, _) = bn_scale_shift(gamma, beta, &mean, &var, self.eps);
        let mut out = vec![T::ZERO; x.len()];
        out.par_chunks_mut(c * hw).enumerate().for_each(|(s, o)| {
            bn_relu_sample(&x[s * c * hw..(s + 1) * c * hw], &scale, &shift, hw, o)
        });
        out
    }

    /// Backward (batch statistics in training, running ones in eval): (dx, dgamma, dbeta).
    fn bwd<T: Elem>(
        &self,
        x: &[T],
        gamma: &[T],
        y: &[T],
        g: &[T],
        (b, c, h, w): (usize, usize, usize, usize),
    ) -> (Vec<T>, Vec<T>, Vec<T>) {
        let (hw, chw) = (h * w, c * h * w);
        let (mean, var) = match &self.running {
            Some(r) => r.clone(),
            None => channel_stats(x, b, c, hw),
        };
        let (_, _, invstd) = bn_scale_shift(gamma, gamma, &mean, &var, self.eps);
        // Per sample and channel: sums of g' = g [y > 0] and of g' x (in T, then f64).
        let mut partial = vec![0.0f64; b * 2 * c];
        partial
            .par_chunks_mut(2 * c)
            .enumerate()
            .for_each(|(s, part)| {
                for ch in 0..c {
                    let r = s * chw + ch * hw..s * chw + (ch + 1) * hw;
                    let (mut a, mut ax) = (T::ZERO, T::ZERO);
                    for ((yv, gv), xv) in y[r.clone()].iter().zip(&g[r.clone()]).zip(&x[r]) {
                        let gm = if *yv > T::ZERO { *gv } else { T::ZERO };
                        a += gm;
                        ax += gm * *xv;
                    }
                    part[ch] = a.to_f64();
                    part[c + ch] = ax.to_f64();
                }
            });
        let sums = reduce_chunks(&partial, 2 * c);
        let (coef, dgamma, dbeta) = bn_backward(
            gamma,
            &mean,
            &invstd,
            &sums[..c],
            &sums[c..],
            (b * hw) as f64,
            self.running.is_none(),
        );
        let mut dx = vec![T::ZERO; x.len()];
        dx.par_chunks_mut(hw).enumerate().for_each(|(p, d)| {
            let (k, alpha, beta) = coef[p % c];
            let r = p * hw..(p + 1) * hw;
            for (((dv, yv), gv), xv) in d
                .iter_mut()
                .zip(&y[r.clone()])
                .zip(&g[r.clone()])
                .zip(&x[r])
            {
                let gm = if *yv > T::ZERO { *gv } else { T::ZERO };
                *dv = k * gm + alpha * *xv + beta;
            }
        });
        (
            dx,
            dgamma.into_iter().map(T::from_f64).collect(),
            dbeta.into_iter().map(T::from_f64).collect(),
        )
    }
}

impl CustomOp3 for BatchNormRelu {
    fn name(&self) -> &'static str {
        "batch-norm-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = dims4(l1)?;
        if l2.dims() != [d.1] || l3.dims() != [d.1] {
            candle_core::bail!(
                "batch-norm-relu: gamma {:?} / beta {:?} do not fit input {:?}",
                l2.dims(),
                l3.dims(),
                l1.dims()
            )
        }
        let out = by_dtype!(s1.dtype(), "batch-norm-relu", T => T::to_cpu_storage_owned(self.fwd::<T>(
            slice(s1, l1)?,
            slice(s2, l2)?,
            slice(s3, l3)?,
            d,
        )));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = x.dims4()?;
        let c = d.1;
        let (dx, dg, db) = by_dtype!(x.dtype(), "batch-norm-relu backward", T => {
            let (a, b, cc) = with_slices::<T, _>(&[x, gamma, res, g], |s| {
                self.bwd::<T>(s[0], s[1], s[2], s[3], d)
            })?;
            (tensor(a, x.dims())?, tensor(b, &[c])?, tensor(cc, &[c])?)
        });
        Ok((Some(dx), Some(dg), Some(db)))
    }
}

/// Batch norm + ReLU, on the fast path.
pub fn batch_norm_relu(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    op: BatchNormRelu,
) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)
}

// --- fused_block ---

/// Applies a [`FusedBlock`] to x with its parameters packed in `params`.
pub fn fused_block(x: &Tensor, params: &Tensor, block: FusedBlock) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(&params.contiguous()?, block)
}
