//! Batch norm fused with ReLU: batch statistics in training, running ones in evaluation.

use super::*;

/// Mean and biased variance per channel from per-sample [sums (C), sums of squares (C)].
pub(super) fn finish_stats(partial: &[f64], c: usize, n: f64) -> (Vec<f64>, Vec<f64>) {
    let tot = reduce_chunks(partial, 2 * c);
    let mean: Vec<f64> = tot[..c].iter().map(|s| s / n).collect();
    let var = (0..c)
        .map(|ch| (tot[c + ch] / n - mean[ch] * mean[ch]).max(0.0))
        .collect();
    (mean, var)
}

/// Batch norm as y = scale x + shift per channel; also 1 / sqrt(var + eps).
pub(super) fn bn_scale_shift<T: Elem>(
    gamma: &[T],
    beta: &[T],
    mean: &[f64],
    var: &[f64],
    eps: f64,
) -> (Vec<T>, Vec<T>, Vec<f64>) {
    let invstd: Vec<f64> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
    let scale = (0..gamma.len())
        .map(|c| T::from_f64(gamma[c].to_f64() * invstd[c]))
        .collect();
    let shift = (0..gamma.len())
        .map(|c| T::from_f64(beta[c].to_f64() - mean[c] * gamma[c].to_f64() * invstd[c]))
        .collect();
    (scale, shift, invstd)
}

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

/// The batch-norm + ReLU backward per channel, from the sums of g' = g [y > 0] and of g' x
/// over the batch: the input gradient is k g' + alpha x + beta, with (k, alpha, beta) returned
/// with dgamma and dbeta. In eval mode (running statistics) alpha = beta = 0.
#[allow(clippy::type_complexity)]
pub(super) fn bn_backward<T: Elem>(
    gamma: &[T],
    mean: &[f64],
    invstd: &[f64],
    sum_g: &[f64],
    sum_gx: &[f64],
    n: f64,
    train: bool,
) -> (Vec<(T, T, T)>, Vec<f64>, Vec<f64>) {
    let dbeta = sum_g.to_vec();
    let dgamma: Vec<f64> = (0..gamma.len())
        .map(|c| (sum_gx[c] - mean[c] * sum_g[c]) * invstd[c])
        .collect();
    let coef = (0..gamma.len())
        .map(|c| {
            let k = gamma[c].to_f64() * invstd[c];
            if train {
                let alpha = -k * invstd[c] * dgamma[c] / n;
                let beta = k * (-dbeta[c] / n + mean[c] * invstd[c] * dgamma[c] / n);
                (T::from_f64(k), T::from_f64(alpha), T::from_f64(beta))
            } else {
                (T::from_f64(k), T::ZERO, T::ZERO)
            }
        })
        .collect();
    (coef, dgamma, dbeta)
}

/// Batch statistics of the last training forward of a [`BatchNormRelu`] op: per-channel
/// mean and biased variance.
pub type BatchStats = Arc<Mutex<Option<(Vec<f64>, Vec<f64>)>>>;

/// Batch norm followed by ReLU: relu(gamma (x - mean) / sqrt(var + eps) + beta), per channel of
/// x [B, C, H, W]. With `running` given, those statistics are used (evaluation); otherwise the
/// batch's (training), which are also written to `batch_stats` for the running averages.
#[derive(Debug, Clone)]
pub struct BatchNormRelu {
    /// Variance epsilon.
    pub eps: f64,
    /// (mean, var) to use instead of the batch's.
    pub running: Option<(Vec<f64>, Vec<f64>)>,
    /// Where the batch statistics of a training forward go.
    pub batch_stats: BatchStats,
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
    finish_stats(&partial, c, (b * hw) as f64)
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
