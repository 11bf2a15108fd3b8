//! One trunk block as one op: [depthwise 3x3 ->] conv -> batch norm -> ReLU -> 2x2 max-pool.

use super::conv::*;
use super::depthwise::*;
use super::*;

mod passes;
mod samples;

use samples::*;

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
/// convolution output ([`FusedBlock::gram_forward`]). Measured (`cdeq bench`):
/// MNIST's first block (ci k k = 9) trains faster that way (training step 5,556 against
/// 4,869 images/s in one session); CIFAR-10's (27) too on a Zen 5 with the AVX-512 twins
/// (trunk backward 8.7-9.8 against 9.2-11.0 ms a step, 4 rounds alternated), where on an
/// earlier machine the 27 x 27 Gram product cost what the saved memory traffic gained.
pub(super) const GRAM_MAX_K: usize = 27;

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
