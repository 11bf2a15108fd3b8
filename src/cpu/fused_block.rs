//! One trunk block as one op: [depthwise 3x3 ->] conv -> batch norm -> ReLU -> 2x2 max-pool.

use super::conv::*;
use super::depthwise::*;
use super::*;

/// One trunk block fused into a single op: [depthwise 3x3 ->] dense conv (k x k) -> batch
/// norm -> ReLU -> 2x2 max-pool. Its parameters come packed in one vector
/// ([dw weight, dw bias,] conv weight, conv bias, gamma, beta), so that candle's graph holds
/// only the block's pooled output. A training forward keeps the convolution outputs and the
/// position of each pooled maximum for its backward (see [`SavedActivations`]); the
/// batch-norm sums of the backward then run at the pooled resolution.
#[derive(Debug, Clone)]
pub struct FusedBlock {
    /// Input channels.
    pub ci: usize,
    /// Output channels.
    pub co: usize,
    /// Kernel size of the dense convolution (1 or 3).
    pub k: usize,
    /// A depthwise 3x3 convolution comes first.
    pub depthwise: bool,
    /// Batch norm (eps, running statistics in eval mode, batch statistics out in training).
    pub bn: BatchNormRelu,
    /// The intermediates a training forward keeps for its backward.
    pub saved: SavedActivations,
}

/// Blocks without the depthwise stage whose convolution has at most this many inputs per
/// output (ci k k) train from their input's Gram statistics instead of keeping the
/// convolution output ([`FusedBlock::gram_forward`]). Measured (`cdeq bench`, `examples/ops`):
/// MNIST's first block (ci k k = 9) trains faster that way (training step 5,556 against
/// 4,869 images/s in one session); CIFAR-10's (27) does not, as the 27 x 27 Gram product costs
/// what the saved memory traffic gains.
pub(super) const GRAM_MAX_K: usize = 9;

/// Samples whose parameter gradients a block's backward sums in one buffer.
pub(super) const GRAD_GROUP: usize = 8;

/// A block's intermediates for one batch.
pub(super) struct Activations<T> {
    /// Convolution outputs (before batch norm), B x Co x H x W.
    h2: Vec<T>,
    /// Depthwise outputs, B x Ci x H x W (empty without the depthwise stage).
    h1: Vec<T>,
    /// Position (0..4, row-major in the 2x2 window) of each pooled maximum, B x Co x H/2 x W/2.
    argmax: Vec<u8>,
    /// The convolution output at each pooled maximum, B x Co x H/2 x W/2.
    hmax: Vec<T>,
    /// Without the depthwise stage: the input's Gram statistics (G = sum cols cols^T, K x K,
    /// and m = sum cols, K) instead of h2 (see [`FusedBlock::gram_forward`]).
    gram: Option<(Vec<f64>, Vec<f64>)>,
}

impl<T: Elem> Activations<T> {
    fn recycle(self) {
        pool::give(self.h2);
        pool::give(self.h1);
        pool::give(self.argmax);
        pool::give(self.hmax);
    }
}

pub(super) struct Packed<'a, T> {
    dw_w: &'a [T],
    dw_b: &'a [T],
    w: &'a [T],
    b: &'a [T],
    gamma: &'a [T],
    beta: &'a [T],
}

/// relu(k h + s) of one plane, max-pooled 2x2 into `out`, with the position (0..4 in the
/// window, the first maximum) of each maximum in `argmax` and the value of h there in `hmax`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn bn_relu_pool_plane<T: Elem>(
    h2: &[T],
    k: T,
    s: T,
    h: usize,
    w: usize,
    out: &mut [T],
    argmax: &mut [u8],
    hmax: &mut [T],
) {
    let (oh, ow) = (h / 2, w / 2);
    let relu = |v: T| {
        let t = k * v + s;
        if t > T::ZERO {
            t
        } else {
            T::ZERO
        }
    };
    for y in 0..oh {
        let (o, am) = (
            &mut out[y * ow..(y + 1) * ow],
            &mut argmax[y * ow..(y + 1) * ow],
        );
        let hm = &mut hmax[y * ow..(y + 1) * ow];
        let (h0, h1) = (
            &h2[2 * y * w..2 * y * w + 2 * ow],
            &h2[(2 * y + 1) * w..(2 * y + 1) * w + 2 * ow],
        );
        // Selects only (no branches, no indexing by the result), so that it vectorizes.
        for xx in 0..ow {
            let (va, vb, vc, vd) = (h0[2 * xx], h0[2 * xx + 1], h1[2 * xx], h1[2 * xx + 1]);
            let (a, b, c, d) = (relu(va), relu(vb), relu(vc), relu(vd));
            let (m1, i1, h1v) = if b > a { (b, 1u8, vb) } else { (a, 0u8, va) };
            let (m2, i2, h2v) = if d > c { (d, 3u8, vd) } else { (c, 2u8, vc) };
            let (m, i, hv) = if m2 > m1 {
                (m2, i2, h2v)
            } else {
                (m1, i1, h1v)
            };
            o[xx] = m;
            am[xx] = i;
            hm[xx] = hv;
        }
    }
}

/// One plane's gradient before its batch norm -> ReLU -> 2x2 max-pool, from the pooled
/// gradient g: o = alpha h + beta (`affine` = Some((h, alpha, beta)); else 0), plus k g[q] at
/// the maximum of each window q whose output y[q] the ReLU passed; h x w the plane.
#[inline(always)]
pub(super) fn unpool_grad_plane<T: Elem>(
    o: &mut [T],
    affine: Option<(&[T], T, T)>,
    pooled: (&[u8], &[T], &[T]),
    k: T,
    h: usize,
    w: usize,
) {
    #[cfg(target_arch = "x86_64")]
    {
        let f32_affine = match affine {
            Some((hv, a, b)) => {
                as_f32(hv).map(|hv| Some((hv, a.to_f64() as f32, b.to_f64() as f32)))
            }
            None => Some(None),
        };
        let (am, y, g) = pooled;
        let (oh, ow) = (h / 2, w / 2);
        if let (Some(o), Some(affine), Some(y), Some(g)) =
            (as_f32_mut(o), f32_affine, as_f32(y), as_f32(g))
        {
            let fits = o.len() >= h * w
                && affine.is_none_or(|(hv, _, _)| hv.len() >= h * w)
                && am.len() >= oh * ow
                && y.len() >= oh * ow
                && g.len() >= oh * ow;
            // Rows of fewer than 8 windows (CIFAR-10's block 3) scatter as fast.
            if has_avx2() && fits && ow >= 8 {
                let k = k.to_f64() as f32;
                // SAFETY: the CPU has AVX2 and FMA, and the lengths were checked above.
                unsafe { unpool_grad_plane_f32_avx2(o, affine, (am, y, g), k, h, w) };
                return;
            }
        }
    }
    let ow = w / 2;
    match affine {
        Some((hv, alpha, beta)) => {
            for (o, hv) in o[..h * w].iter_mut().zip(hv) {
                *o = alpha * *hv + beta;
            }
        }
        None => o[..h * w].fill(T::ZERO),
    }
    let (argmax, y, g) = pooled;
    for yy in 0..h / 2 {
        for xx in 0..ow {
            let q = yy * ow + xx;
            let a = argmax[q] as usize;
            let pos = (2 * yy + (a >> 1)) * w + 2 * xx + (a & 1);
            // A 0/1 factor instead of a branch: half the windows pass, unpredictably.
            let on = T::from_f64((y[q] > T::ZERO) as u8 as f64);
            o[pos] += on * k * g[q];
        }
    }
}

/// [`unpool_grad_plane`] for f32 with AVX2, densely: for each pooled row, both input rows are
/// written in full, runs of 8 windows at a time, the pooled gradient selected into
/// the window position that held the maximum by comparing the argmax codes, and the two
/// columns of each window interleaved (LLVM leaves this select-and-interleave scalar, with
/// branches; the portable path scatters instead).
///
/// # Safety
/// The CPU must have AVX2 and FMA; `o` (and h, when given) must hold h w values, the pooled
/// slices (h / 2) (w / 2).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn unpool_grad_plane_f32_avx2(
    o: &mut [f32],
    affine: Option<(&[f32], f32, f32)>,
    (argmax, y, g): (&[u8], &[f32], &[f32]),
    k: f32,
    h: usize,
    w: usize,
) {
    use std::arch::x86_64::*;
    let (oh, ow) = (h / 2, w / 2);
    let base = |i: usize| affine.map_or(0.0, |(hv, a, b)| a.mul_add(hv[i], b));
    for yy in 0..oh {
        let pr = yy * ow;
        for r in 0..2 {
            let row = (2 * yy + r) * w;
            let (left, right) = (2 * r as i32, 2 * r as i32 + 1);
            let mut xx = 0;
            // SAFETY (all loads and stores below): pooled indices pr + xx .. + 8 are within
            // the row's ow windows, plane indices row + 2 xx .. + 16 within its 2 ow columns;
            // argmax is read 8 bytes at a time from the same windows.
            unsafe {
                while xx + 8 <= ow {
                    let a = _mm256_cvtepu8_epi32(_mm_loadl_epi64(
                        argmax.as_ptr().add(pr + xx).cast::<__m128i>(),
                    ));
                    let yv = _mm256_loadu_ps(y.as_ptr().add(pr + xx));
                    let kg =
                        _mm256_mul_ps(_mm256_set1_ps(k), _mm256_loadu_ps(g.as_ptr().add(pr + xx)));
                    let v = _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(yv, _mm256_setzero_ps()), kg);
                    let el = _mm256_and_ps(
                        _mm256_castsi256_ps(_mm256_cmpeq_epi32(a, _mm256_set1_epi32(left))),
                        v,
                    );
                    let er = _mm256_and_ps(
                        _mm256_castsi256_ps(_mm256_cmpeq_epi32(a, _mm256_set1_epi32(right))),
                        v,
                    );
                    let (lo, hi) = (_mm256_unpacklo_ps(el, er), _mm256_unpackhi_ps(el, er));
                    let mut e0 = _mm256_permute2f128_ps::<0x20>(lo, hi);
                    let mut e1 = _mm256_permute2f128_ps::<0x31>(lo, hi);
                    let at = row + 2 * xx;
                    if let Some((hv, alpha, beta)) = affine {
                        let (av, bv) = (_mm256_set1_ps(alpha), _mm256_set1_ps(beta));
                        let h0 = _mm256_loadu_ps(hv.as_ptr().add(at));
                        let h1 = _mm256_loadu_ps(hv.as_ptr().add(at + 8));
                        e0 = _mm256_add_ps(_mm256_fmadd_ps(av, h0, bv), e0);
                        e1 = _mm256_add_ps(_mm256_fmadd_ps(av, h1, bv), e1);
                    }
                    _mm256_storeu_ps(o.as_mut_ptr().add(at), e0);
                    _mm256_storeu_ps(o.as_mut_ptr().add(at + 8), e1);
                    xx += 8;
                }
            }
            for xx in xx..ow {
                let q = pr + xx;
                let v = if y[q] > 0.0 { k * g[q] } else { 0.0 };
                let a = argmax[q] as i32;
                let at = row + 2 * xx;
                o[at] = base(at) + if a == left { v } else { 0.0 };
                o[at + 1] = base(at + 1) + if a == right { v } else { 0.0 };
            }
            // An odd width's last column is in no window.
            for x in 2 * ow..w {
                o[row + x] = base(row + x);
            }
        }
    }
    // So is an odd height's last row.
    for i in 2 * oh * w..h * w {
        o[i] = base(i);
    }
}

impl FusedBlock {
    /// Why an input of dims `d` (B, C, H, W) does not fit the block; None when it does.
    pub(super) fn input_mismatch(&self, d: (usize, usize, usize, usize)) -> Option<String> {
        if d.1 != self.ci {
            Some(format!("takes {} channels, its input has {}", self.ci, d.1))
        } else if d.2 < 2 || d.3 < 2 {
            Some(format!(
                "input {}x{} is smaller than the pooling window",
                d.2, d.3
            ))
        } else {
            None
        }
    }

    /// The output dims for input dims `d`.
    pub(super) fn output_dims(
        &self,
        d: (usize, usize, usize, usize),
    ) -> (usize, usize, usize, usize) {
        (d.0, self.co, d.2 / 2, d.3 / 2)
    }

    /// Length of the packed parameter vector.
    pub fn packed_len(&self) -> usize {
        let dw = if self.depthwise {
            self.ci * 9 + self.ci
        } else {
            0
        };
        dw + self.co * self.ci * self.k * self.k + 3 * self.co
    }

    fn unpack<'a, T>(&self, p: &'a [T]) -> Packed<'a, T> {
        let dwl = if self.depthwise { self.ci * 9 } else { 0 };
        let dwb = if self.depthwise { self.ci } else { 0 };
        let (dw_w, r) = p.split_at(dwl);
        let (dw_b, r) = r.split_at(dwb);
        let (w, r) = r.split_at(self.co * self.ci * self.k * self.k);
        let (b, r) = r.split_at(self.co);
        let (gamma, beta) = r.split_at(self.co);
        Packed {
            dw_w,
            dw_b,
            w,
            b,
            gamma,
            beta,
        }
    }

    fn scale_shift<T: Elem>(
        &self,
        p: &Packed<T>,
        mean: &[f64],
        var: &[f64],
    ) -> (Vec<T>, Vec<T>, Vec<f64>) {
        bn_scale_shift(p.gamma, p.beta, mean, var, self.bn.eps)
    }

    pub(super) fn fwd<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        d: (usize, usize, usize, usize),
    ) -> Vec<T> {
        let p = self.unpack(params);
        let (b, ci, h, w) = d;
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let run = run_len(b);
        if let Some((mean, var)) = &self.bn.running {
            // Every element is written by the pooling.
            let mut out = pool::take::<T>(b * co * ohw);
            // Evaluation: one pass per sample, all in cache.
            let (scale, shift, _) = self.scale_shift(&p, mean, var);
            let ss = (&scale[..], &shift[..]);
            out.par_chunks_mut(run * co * ohw)
                .enumerate()
                .for_each(|(t, chunk)| {
                    let mut sc = Scratch::new(self, h, w);
                    let mut h1 = vec![T::ZERO; if self.depthwise { ci * hw } else { 0 }];
                    let mut h2 = vec![T::ZERO; co * hw];
                    let (mut am, mut hm) = (vec![0u8; co * ohw], vec![T::ZERO; co * ohw]);
                    for (i, o) in chunk.chunks_mut(co * ohw).enumerate() {
                        let s = t * run + i;
                        let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                        let mut part = [0.0f64; 0];
                        conv_sample(self, xs, &p, (h, w), &mut sc, &mut h1, &mut h2, &mut part);
                        pool_sample(self, &h2, ss, (h, w), o, &mut am, &mut hm);
                    }
                });
            return out;
        }
        // Training: every element is written by the pooling pass; a [`FusedTrunk`] hands
        // its intermediate outputs back to the pool after the backward.
        let mut out = pool::take::<T>(b * co * ohw);
        let acts = if !self.depthwise && ci * self.k * self.k <= GRAM_MAX_K {
            self.gram_forward(x, &p, d, &mut out)
        } else {
            self.train_forward(x, &p, d, &mut out)
        };
        keep(&self.saved, acts);
        out
    }

    /// The training forward of a block without the depthwise stage (the first block) from the
    /// Gram statistics of its input: h2 = W cols + b, so the batch-norm statistics follow from
    /// G = sum cols cols^T and m = sum cols (K = ci k k values each), and the convolution is
    /// then recomputed in cache for the pooling pass instead of being stored: at 32 x 32 with
    /// one to three input channels, the 16 MB of h2 cost more to write and reread than the
    /// convolution costs to redo.
    fn gram_forward<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        (b, ci, h, w): (usize, usize, usize, usize),
        out: &mut [T],
    ) -> Activations<T> {
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let kk = ci * self.k * self.k;
        let run = run_len(b);
        let chunks = b.div_ceil(run);
        // Per thread: G (K x K) and m (K), in f64.
        let mut partial = vec![0.0f64; chunks * (kk * kk + kk)];
        partial
            .par_chunks_mut(kk * kk + kk)
            .enumerate()
            .for_each(|(t, part)| {
                let mut col = vec![T::ZERO; kk * hw];
                let mut gs = vec![T::ZERO; kk * kk];
                for s in t * run..((t + 1) * run).min(b) {
                    let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                    gram_sample(xs, (ci, self.k, h, w), &mut col, &mut gs, part);
                }
            });
        let sums = reduce_chunks(&partial, kk * kk + kk);
        let (g, m) = sums.split_at(kk * kk);
        let n = (b * hw) as f64;
        let (mut mean, mut var) = (vec![0.0; co], vec![0.0; co]);
        for c in 0..co {
            let wc: Vec<f64> = p.w[c * kk..(c + 1) * kk]
                .iter()
                .map(|v| v.to_f64())
                .collect();
            let bc = p.b[c].to_f64();
            let wm: f64 = wc.iter().zip(m).map(|(a, b)| a * b).sum();
            let mut wgw = 0.0;
            for i in 0..kk {
                let gi = &g[i * kk..(i + 1) * kk];
                wgw += wc[i] * wc.iter().zip(gi).map(|(a, b)| a * b).sum::<f64>();
            }
            mean[c] = (wm + n * bc) / n;
            let e2 = (wgw + 2.0 * bc * wm + n * bc * bc) / n;
            var[c] = (e2 - mean[c] * mean[c]).max(0.0);
        }
        let mut acts = Activations {
            h2: Vec::new(),
            h1: Vec::new(),
            argmax: pool::take::<u8>(b * co * ohw),
            hmax: pool::take::<T>(b * co * ohw),
            gram: Some((g.to_vec(), m.to_vec())),
        };
        let (scale, shift, _) = self.scale_shift(p, &mean, &var);
        let ss = (&scale[..], &shift[..]);
        out.par_chunks_mut(run * co * ohw)
            .zip(acts.argmax.par_chunks_mut(run * co * ohw))
            .zip(acts.hmax.par_chunks_mut(run * co * ohw))
            .enumerate()
            .for_each(|(t, ((o, am), hm))| {
                let mut sc = Scratch::new(self, h, w);
                let mut h2 = vec![T::ZERO; co * hw];
                for (i, ((o, am), hm)) in o
                    .chunks_mut(co * ohw)
                    .zip(am.chunks_mut(co * ohw))
                    .zip(hm.chunks_mut(co * ohw))
                    .enumerate()
                {
                    let s = t * run + i;
                    let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                    let mut nopart = [0.0f64; 0];
                    conv_sample(self, xs, p, (h, w), &mut sc, &mut [], &mut h2, &mut nopart);
                    pool_sample(self, &h2, ss, (h, w), o, am, hm);
                }
            });
        if let Ok(mut st) = self.bn.batch_stats.lock() {
            *st = Some((mean, var));
        }
        acts
    }

    /// The backward of [`Self::gram_forward`] (training, no input gradient): with gh2 =
    /// k g' + alpha h2 + beta, dW = k-part + alpha (W G + b m^T) + beta m^T, where only the
    /// sparse k g' (at the pooled maxima) meets the input's columns; h2 is never needed.
    #[allow(clippy::too_many_arguments)]
    fn gram_backward<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        y: &[T],
        g: &[T],
        acts: Activations<T>,
        (mean, var): (&[f64], &[f64]),
        (b, ci, h, w): (usize, usize, usize, usize),
    ) -> Vec<T> {
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let kk = ci * self.k * self.k;
        let n = (b * hw) as f64;
        let (_, _, invstd) = self.scale_shift(p, mean, var);
        let mut partial = vec![0.0f64; b * 2 * co];
        partial
            .par_chunks_mut(2 * co)
            .enumerate()
            .for_each(|(s, part)| {
                let r = s * co * ohw..(s + 1) * co * ohw;
                bn_sums_sample(&y[r.clone()], &g[r.clone()], &acts.hmax[r], (co, ohw), part);
            });
        let sums = reduce_chunks(&partial, 2 * co);
        let (coef, dgamma, dbeta) =
            bn_backward(p.gamma, mean, &invstd, &sums[..co], &sums[co..], n, true);
        // A = sum_s (k g')_s cols_s^T, per thread.
        let run = run_len(b);
        let chunks = b.div_ceil(run);
        let mut a_part = vec![T::ZERO; chunks * co * kk];
        a_part
            .par_chunks_mut(co * kk)
            .enumerate()
            .for_each(|(t, a)| {
                let mut col = vec![T::ZERO; kk * hw];
                let mut gsp = vec![T::ZERO; co * hw];
                for s in t * run..((t + 1) * run).min(b) {
                    let pooled = s * co * ohw..(s + 1) * co * ohw;
                    sparse_grad_sample(
                        &x[s * ci * hw..(s + 1) * ci * hw],
                        (&acts.argmax[pooled.clone()], &y[pooled.clone()], &g[pooled]),
                        &coef,
                        (ci, co, self.k, h, w),
                        (&mut col, &mut gsp),
                        a,
                    );
                }
            });
        let a = reduce_chunks(&a_part, co * kk);
        let (gm, m) = acts
            .gram
            .as_ref()
            .map(|(g, m)| (&g[..], &m[..]))
            .unwrap_or((&[], &[]));
        let mut dwc = vec![T::ZERO; co * kk];
        let mut db = vec![T::ZERO; co];
        for c in 0..co {
            let (_, alpha, beta) = coef[c];
            let (alpha, beta) = (alpha.to_f64(), beta.to_f64());
            let wc: Vec<f64> = p.w[c * kk..(c + 1) * kk]
                .iter()
                .map(|v| v.to_f64())
                .collect();
            let bc = p.b[c].to_f64();
            for j in 0..kk {
                // (W G)[c][j], G symmetric.
                let wg: f64 = (0..kk).map(|i| wc[i] * gm[i * kk + j]).sum();
                let v = a[c * kk + j].to_f64() + alpha * (wg + bc * m[j]) + beta * m[j];
                dwc[c * kk + j] = T::from_f64(v);
            }
            let wm: f64 = wc.iter().zip(m).map(|(a, b)| a * b).sum();
            let k = coef[c].0.to_f64();
            db[c] = T::from_f64(k * sums[c] + alpha * (wm + bc * n) + beta * n);
        }
        acts.recycle();
        // Packed order: conv weight, conv bias, gamma, beta.
        let mut dp = dwc;
        dp.extend(db);
        dp.extend(dgamma.iter().map(|v| T::from_f64(*v)));
        dp.extend(dbeta.iter().map(|v| T::from_f64(*v)));
        dp
    }

    /// The training forward: batch statistics (written to `bn.batch_stats`), the pooled output
    /// into `out`, and the intermediates the backward needs.
    fn train_forward<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        d: (usize, usize, usize, usize),
        out: &mut [T],
    ) -> Activations<T> {
        let (mut acts, (mean, var)) = self.conv_pass(x, p, d);
        self.pool_pass(&mut acts, p, (&mean, &var), d, out);
        if let Ok(mut g) = self.bn.batch_stats.lock() {
            *g = Some((mean, var));
        }
        acts
    }

    /// The convolutions of all samples, and the batch's per-channel mean and biased variance.
    /// The pooling results are left to [`Self::pool_pass`].
    fn conv_pass<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        (b, ci, h, w): (usize, usize, usize, usize),
    ) -> (Activations<T>, (Vec<f64>, Vec<f64>)) {
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let h1_len = if self.depthwise { ci * hw } else { 0 };
        let mut acts = Activations {
            h2: pool::take::<T>(b * co * hw),
            h1: pool::take::<T>(b * h1_len),
            argmax: pool::take::<u8>(b * co * ohw),
            hmax: pool::take::<T>(b * co * ohw),
            gram: None,
        };
        let run = run_len(b);
        let mut partial = vec![0.0f64; b * 2 * co];
        let mut h1_dummy = vec![T::ZERO; b];
        let h1_chunks = if self.depthwise {
            acts.h1.par_chunks_mut(run * h1_len)
        } else {
            h1_dummy.par_chunks_mut(run)
        };
        partial
            .par_chunks_mut(run * 2 * co)
            .zip(acts.h2.par_chunks_mut(run * co * hw))
            .zip(h1_chunks)
            .enumerate()
            .for_each(|(t, ((parts, h2s), h1s))| {
                let mut sc = Scratch::new(self, h, w);
                for (i, (part, h2)) in parts
                    .chunks_mut(2 * co)
                    .zip(h2s.chunks_mut(co * hw))
                    .enumerate()
                {
                    let s = t * run + i;
                    let h1 = if self.depthwise {
                        &mut h1s[i * h1_len..(i + 1) * h1_len]
                    } else {
                        &mut h1s[..0]
                    };
                    let xs = &x[s * ci * hw..(s + 1) * ci * hw];
                    conv_sample(self, xs, p, (h, w), &mut sc, h1, h2, part);
                }
            });
        let stats = finish_stats(&partial, co, (b * hw) as f64);
        (acts, stats)
    }

    /// Batch norm with `stats` -> ReLU -> pool of every sample into `out`, and where each
    /// maximum was (and the convolution's value there) into `acts`.
    fn pool_pass<T: Elem>(
        &self,
        acts: &mut Activations<T>,
        p: &Packed<T>,
        (mean, var): (&[f64], &[f64]),
        (b, _, h, w): (usize, usize, usize, usize),
        out: &mut [T],
    ) {
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let (scale, shift, _) = self.scale_shift(p, mean, var);
        let ss = (&scale[..], &shift[..]);
        let run = run_len(b);
        out.par_chunks_mut(run * co * ohw)
            .zip(acts.argmax.par_chunks_mut(run * co * ohw))
            .zip(acts.hmax.par_chunks_mut(run * co * ohw))
            .zip(acts.h2.par_chunks(run * co * hw))
            .for_each(|(((o, am), hm), h2)| {
                for (((o, am), hm), h2) in o
                    .chunks_mut(co * ohw)
                    .zip(am.chunks_mut(co * ohw))
                    .zip(hm.chunks_mut(co * ohw))
                    .zip(h2.chunks(co * hw))
                {
                    pool_sample(self, h2, ss, (h, w), o, am, hm);
                }
            });
    }

    /// (dx or empty, dparams) for upstream g, with `y` the forward's pooled output.
    pub(super) fn bwd<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        y: &[T],
        g: &[T],
        d: (usize, usize, usize, usize),
        want_dx: bool,
    ) -> (Vec<T>, Vec<T>) {
        let p = self.unpack(params);
        let (b, ci, h, w) = d;
        let (hw, ohw, co) = (h * w, (h / 2) * (w / 2), self.co);
        let n = (b * hw) as f64;
        let train = self.bn.running.is_none();
        let h1_len = if self.depthwise { ci * hw } else { 0 };
        // The intermediates: kept by the training forward, else recomputed (the forward with
        // the statistics it normalized with).
        let kept: Option<Activations<T>> = take_kept(&self.saved);
        let stats = self.bn.batch_stats.lock().ok().and_then(|g| g.clone());
        let kept = match (kept, &stats) {
            (Some(a), Some(st)) if a.gram.is_some() && train && !want_dx => {
                let dp = self.gram_backward(x, &p, y, g, a, (&st.0, &st.1), d);
                return (Vec::new(), dp);
            }
            (kept, _) => kept.filter(|a| a.h2.len() == b * co * hw && a.h1.len() == b * h1_len),
        };
        let (acts, (mean, var)) = match (kept, stats) {
            (Some(a), Some(st)) if train => (a, st),
            (kept, _) => {
                if let Some(a) = kept {
                    a.recycle();
                }
                self.recompute(x, &p, d)
            }
        };
        let (_, _, invstd) = self.scale_shift(&p, &mean, &var);
        // Pass 1, at the pooled resolution: g' (g where the pooled output is positive, at its
        // maximum) and, per channel, the sums of g' and of g' h2.
        let mut partial = vec![0.0f64; b * 2 * co];
        partial
            .par_chunks_mut(2 * co)
            .enumerate()
            .for_each(|(s, part)| {
                let r = s * co * ohw..(s + 1) * co * ohw;
                bn_sums_sample(&y[r.clone()], &g[r.clone()], &acts.hmax[r], (co, ohw), part);
            });
        let sums = reduce_chunks(&partial, 2 * co);
        // gh2 = k g' + alpha h2 + beta per channel.
        let (coef, dgamma, dbeta) =
            bn_backward(p.gamma, &mean, &invstd, &sums[..co], &sums[co..], n, train);
        // Pass 2: per sample, the convolution's parameter gradients and the input gradient.
        let kk = ci * self.k * self.k;
        let dw_len = if self.depthwise { ci * 10 } else { 0 };
        let plen = dw_len + co * kk + co;
        // Parameter gradients summed over fixed groups of samples, then the groups in order:
        // the same sums whatever the number of threads.
        let groups = b.div_ceil(GRAD_GROUP);
        let mut pgrads = vec![T::ZERO; groups * plen];
        // Every element of dx is written (the convolutions' input gradients overwrite).
        let mut dx = pool::take::<T>(if want_dx { b * ci * hw } else { b });
        let dx_chunk = if want_dx { ci * hw } else { 1 };
        dx.par_chunks_mut(GRAD_GROUP * dx_chunk)
            .zip(pgrads.par_chunks_mut(plen))
            .enumerate()
            .for_each_init(
                || (BwdScratch::new(self, h, w, want_dx), vec![T::ZERO; plen]),
                |(sb, pg), (t, (dxs, acc))| {
                    for (i, dxs) in dxs.chunks_mut(dx_chunk).enumerate() {
                        let s = t * GRAD_GROUP + i;
                        let pooled = s * co * ohw..(s + 1) * co * ohw;
                        sample_bwd(
                            self,
                            &x[s * ci * hw..(s + 1) * ci * hw],
                            &acts.h2[s * co * hw..(s + 1) * co * hw],
                            &acts.h1[s * h1_len..(s + 1) * h1_len],
                            (&acts.argmax[pooled.clone()], &y[pooled.clone()], &g[pooled]),
                            &p,
                            &coef,
                            (h, w),
                            sb,
                            want_dx.then_some(dxs),
                            pg,
                        );
                        acc.iter_mut().zip(pg.iter()).for_each(|(a, v)| *a += *v);
                    }
                },
            );
        acts.recycle();
        let mut dp = reduce_chunks(&pgrads, plen);
        // Packed order: [dw weight, dw bias,] conv weight, conv bias, gamma, beta.
        dp.extend(dgamma.iter().map(|v| T::from_f64(*v)));
        dp.extend(dbeta.iter().map(|v| T::from_f64(*v)));
        if !want_dx {
            dx.clear();
        }
        (dx, dp)
    }

    /// The intermediates and statistics of the forward that produced the output, recomputed
    /// (a backward without a kept training forward, or of an evaluation forward).
    fn recompute<T: Elem>(
        &self,
        x: &[T],
        p: &Packed<T>,
        d: (usize, usize, usize, usize),
    ) -> (Activations<T>, (Vec<f64>, Vec<f64>)) {
        let (mut acts, batch) = self.conv_pass(x, p, d);
        let stats = self.bn.running.clone().unwrap_or(batch);
        let mut out = vec![T::ZERO; d.0 * self.co * (d.2 / 2) * (d.3 / 2)];
        self.pool_pass(&mut acts, p, (&stats.0, &stats.1), d, &mut out);
        (acts, stats)
    }
}

multiversion! {
    /// Adds one sample's Gram statistics of its convolution columns to `part` = [G (K x K),
    /// m (K)] (f64); `col` (K x HW) and `gs` (K x K) are scratch.
    pub(super) fn gram_sample<T>(
        xs: &[T],
        dims: (usize, usize, usize, usize),
        col: &mut [T],
        gs: &mut [T],
        part: &mut [f64],
    ) {
        let (ci, k, h, w) = dims;
        let (hw, kk) = (h * w, ci * k * k);
        let cols: &[T] = if k == 3 {
            im2col3(xs, ci, h, w, col);
            col
        } else {
            xs
        };
        gemm(gs, kk, kk, hw, cols, false, cols, true, false);
        let (pg, pm) = part.split_at_mut(kk * kk);
        for (a, v) in pg.iter_mut().zip(gs.iter()) {
            *a += v.to_f64();
        }
        for (j, a) in pm.iter_mut().enumerate() {
            *a += lane_sum(&cols[j * hw..(j + 1) * hw]).to_f64();
        }
    }
}

multiversion! {
    /// Adds one sample's (k g') cols^T to `a` (Co x K), with k g' scattered to the pooled
    /// maxima the ReLU passed; `col` and `gsp` (Co x HW) are scratch.
    pub(super) fn sparse_grad_sample<T>(
        xs: &[T],
        pooled: (&[u8], &[T], &[T]),
        coef: &[(T, T, T)],
        dims: (usize, usize, usize, usize, usize),
        scratch: (&mut [T], &mut [T]),
        a: &mut [T],
    ) {
        let (argmax, y, g) = pooled;
        let (ci, co, k, h, w) = dims;
        let (col, gsp) = scratch;
        let (hw, ohw, kk) = (h * w, (h / 2) * (w / 2), ci * k * k);
        for ch in 0..co {
            let kc = coef[ch].0;
            let o = &mut gsp[ch * hw..(ch + 1) * hw];
            let pl = ch * ohw..(ch + 1) * ohw;
            let pooled = (&argmax[pl.clone()], &y[pl.clone()], &g[pl]);
            unpool_grad_plane(o, None, pooled, kc, h, w);
        }
        let cols: &[T] = if k == 3 {
            im2col3(xs, ci, h, w, col);
            col
        } else {
            xs
        };
        gemm(a, co, kk, hw, gsp, false, cols, true, true);
    }
}

multiversion! {
    /// One sample's [depthwise ->] convolution into h1 (the depthwise output, when there is
    /// one) and h2, and, when `part` has room (2 co), its per-channel sums and sums of squares.
    pub(super) fn conv_sample<T>(
        blk: &FusedBlock,
        xs: &[T],
        p: &Packed<'_, T>,
        hw: (usize, usize),
        sc: &mut Scratch<T>,
        h1: &mut [T],
        h2: &mut [T],
        part: &mut [f64],
    ) {
        let (h, w) = hw;
        let (ci, co, hw) = (blk.ci, blk.co, h * w);
        if blk.depthwise {
            depthwise_sample_fwd(xs, p.dw_w, p.dw_b, ci, h, w, &mut sc.dw, h1);
        }
        let src: &[T] = if blk.depthwise { h1 } else { xs };
        if part.len() == 2 * co {
            // The product first, then the bias added in the pass that sums for batch norm:
            // filling the output with the bias before the product is a pass of its own over
            // the large output buffer, not yet in cache (7% of block 1's training forward).
            conv_sample_fwd(src, p.w, None, (ci, co, blk.k), h, w, &mut sc.col, h2);
            for ch in 0..co {
                let (a, a2) = add_lane_sum_sq(&mut h2[ch * hw..(ch + 1) * hw], p.b[ch]);
                part[ch] = a.to_f64();
                part[co + ch] = a2.to_f64();
            }
        } else {
            conv_sample_fwd(src, p.w, Some(p.b), (ci, co, blk.k), h, w, &mut sc.col, h2);
        }
    }
}

multiversion! {
    /// Batch norm (scale, shift) -> ReLU -> pool of one sample's convolution output, with the
    /// position of each maximum and the convolution's value there.
    pub(super) fn pool_sample<T>(
        blk: &FusedBlock,
        h2: &[T],
        ss: (&[T], &[T]),
        hw: (usize, usize),
        out: &mut [T],
        argmax: &mut [u8],
        hmax: &mut [T],
    ) {
        let (scale, shift) = ss;
        let (h, w) = hw;
        let (hw, ohw) = (h * w, (h / 2) * (w / 2));
        with_fixed_width!(w, {
            for ch in 0..blk.co {
                bn_relu_pool_plane(
                    &h2[ch * hw..(ch + 1) * hw],
                    scale[ch],
                    shift[ch],
                    h,
                    w,
                    &mut out[ch * ohw..(ch + 1) * ohw],
                    &mut argmax[ch * ohw..(ch + 1) * ohw],
                    &mut hmax[ch * ohw..(ch + 1) * ohw],
                );
            }
        })
    }
}

multiversion! {
    /// One sample's batch-norm backward sums per channel: [sum g', sum g' h2] with g' = g where
    /// the pooled output y is positive, from the pooled-resolution y, g and h2 at the maxima.
    pub(super) fn bn_sums_sample<T>(
        y: &[T],
        g: &[T],
        hmax: &[T],
        dims: (usize, usize),
        part: &mut [f64],
    ) {
        let (co, ohw) = dims;
        // g' first (an elementwise select, which vectorizes), then two lane reductions.
        let mut gm = [T::ZERO; 256];
        for ch in 0..co {
            let (mut a, mut ah) = (T::ZERO, T::ZERO);
            let mut start = ch * ohw;
            while start < (ch + 1) * ohw {
                let len = gm.len().min((ch + 1) * ohw - start);
                let r = start..start + len;
                let (yr, gr, hr) = (&y[r.clone()], &g[r.clone()], &hmax[r]);
                let gm = &mut gm[..len];
                for ((o, yv), gv) in gm.iter_mut().zip(yr).zip(gr) {
                    *o = if *yv > T::ZERO { *gv } else { T::ZERO };
                }
                a += lane_sum(gm);
                ah += lane_dot(gm, hr);
                start += len;
            }
            part[ch] = a.to_f64();
            part[co + ch] = ah.to_f64();
        }
    }
}

multiversion! {
    /// One sample's backward from the batch-norm coefficients: parameter gradients into `pg`,
    /// the input gradient into `dx` when given.
    pub(super) fn sample_bwd<T>(
        blk: &FusedBlock,
        xs: &[T],
        h2: &[T],
        h1: &[T],
        pooled: (&[u8], &[T], &[T]),
        p: &Packed<'_, T>,
        coef: &[(T, T, T)],
        hw: (usize, usize),
        sb: &mut BwdScratch<T>,
        dx: Option<&mut [T]>,
        pg: &mut [T],
    ) {
        let (argmax, y, g) = pooled;
        let (h, w) = hw;
        let (ci, co) = (blk.ci, blk.co);
        let (hw, ohw) = (h * w, (h / 2) * (w / 2));
        // gh2 = alpha h2 + beta, plus k g at each maximum the ReLU passed.
        with_fixed_width!(w, {
            for ch in 0..co {
                let (k, alpha, beta) = coef[ch];
                let (o, hv) = (
                    &mut sb.gh2[ch * hw..(ch + 1) * hw],
                    &h2[ch * hw..(ch + 1) * hw],
                );
                let pl = ch * ohw..(ch + 1) * ohw;
                let pooled = (&argmax[pl.clone()], &y[pl.clone()], &g[pl]);
                unpool_grad_plane(o, Some((hv, alpha, beta)), pooled, k, h, w);
            }
        });
        let kk = ci * blk.k * blk.k;
        let dw_len = if blk.depthwise { ci * 10 } else { 0 };
        let (dwp, rest) = pg.split_at_mut(dw_len);
        let (dconv, dbias) = rest.split_at_mut(co * kk);
        if blk.depthwise {
            // The 1x1 convolution's backward gives gh1, then the depthwise backward.
            conv_sample_bwd(
                h1,
                p.w,
                &sb.gh2,
                (ci, co, 1),
                h,
                w,
                &mut sb.col,
                false,
                &mut sb.dcol,
                Some(&mut sb.gh1),
                dconv,
                dbias,
            );
            depthwise_sample_bwd(xs, p.dw_w, &sb.gh1, ci, h, w, &mut sb.dw, dx, dwp);
        } else {
            conv_sample_bwd(
                xs,
                p.w,
                &sb.gh2,
                (ci, co, blk.k),
                h,
                w,
                &mut sb.col,
                true,
                &mut sb.dcol,
                dx,
                dconv,
                dbias,
            );
        }
    }
}

/// Per-thread buffers of one sample's forward.
pub(super) struct Scratch<T> {
    col: Vec<T>,
    dw: DepthwiseScratch<T>,
}

impl<T: Elem> Scratch<T> {
    fn new(blk: &FusedBlock, h: usize, w: usize) -> Self {
        let kk = blk.ci * blk.k * blk.k;
        Scratch {
            col: vec![T::ZERO; if blk.k == 3 { kk * h * w } else { 0 }],
            dw: DepthwiseScratch::new(h, w),
        }
    }
}

/// Per-thread buffers of one sample's backward.
pub(super) struct BwdScratch<T> {
    col: Vec<T>,
    dw: DepthwiseScratch<T>,
    gh2: Vec<T>,
    gh1: Vec<T>,
    dcol: Vec<T>,
}

impl<T: Elem> BwdScratch<T> {
    fn new(blk: &FusedBlock, h: usize, w: usize, want_dx: bool) -> Self {
        let hw = h * w;
        let kk = blk.ci * blk.k * blk.k;
        let z = |n: usize| vec![T::ZERO; n];
        BwdScratch {
            col: z(if blk.k == 3 { kk * hw } else { 0 }),
            dw: DepthwiseScratch::new(h, w),
            gh2: z(blk.co * hw),
            gh1: z(if blk.depthwise { blk.ci * hw } else { 0 }),
            dcol: z(if blk.k == 3 && want_dx { kk * hw } else { 0 }),
        }
    }
}

/// The backward of an op (x, packed parameters) -> y on slices: (dx, or empty when
/// `want_dx` is false, and the packed parameters' gradient).
pub(super) trait PackedBackward {
    #[allow(clippy::too_many_arguments)]
    fn backward_slices<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        y: &[T],
        g: &[T],
        d: (usize, usize, usize, usize),
        want_dx: bool,
    ) -> (Vec<T>, Vec<T>);
}

impl PackedBackward for FusedBlock {
    fn backward_slices<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        y: &[T],
        g: &[T],
        d: (usize, usize, usize, usize),
        want_dx: bool,
    ) -> (Vec<T>, Vec<T>) {
        self.bwd(x, params, y, g, d, want_dx)
    }
}

/// `CustomOp2::bwd` of the trunk ops: the slices' backward in the trunk-backward profile
/// span, dx only when x needs a gradient (the images do not).
pub(super) fn packed_backward<O: PackedBackward>(
    op: &O,
    x: &Tensor,
    params: &Tensor,
    res: &Tensor,
    g: &Tensor,
) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
    let d = x.dims4()?;
    let want_dx = needs_grad(x);
    Ok(by_dtype!(x.dtype(), "trunk backward", T => {
        let (dx, dp) = with_slices::<T, _>(&[x, params, res, g], |s| {
            crate::profile::time(crate::profile::Span::TrunkBackward, || {
                op.backward_slices::<T>(s[0], s[1], s[2], s[3], d, want_dx)
            })
        })?;
        let dx = if want_dx {
            Some(tensor(dx, x.dims())?)
        } else {
            None
        };
        (dx, Some(tensor(dp, params.dims())?))
    }))
}

impl candle_core::CustomOp2 for FusedBlock {
    fn name(&self) -> &'static str {
        "fused-conv-bn-relu-pool"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = dims4(l1)?;
        if l2.dims() != [self.packed_len()] {
            candle_core::bail!(
                "fused block: parameters {:?}, expected [{}]",
                l2.dims(),
                self.packed_len()
            )
        }
        if let Some(why) = self.input_mismatch(d) {
            candle_core::bail!("fused block: {why}")
        }
        let out = by_dtype!(s1.dtype(), "fused block", T => T::to_cpu_storage_owned(
            self.fwd::<T>(slice(s1, l1)?, slice(s2, l2)?, d)
        ));
        Ok((out, Shape::from(self.output_dims(d))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        packed_backward(self, x, params, res, g)
    }
}
