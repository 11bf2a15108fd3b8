//! Fast CPU kernels for the CNN trunk, as candle custom ops with their own backward:
//! dense 3x3 and 1x1 convolutions (im2col + faer matrix products), depthwise 3x3
//! convolution, batch norm fused with ReLU, and 2x2 max-pooling; a whole block of them as one
//! op ([`FusedBlock`]) and the trunk's blocks in sequence as one op ([`FusedTrunk`], what the
//! model runs); then the feature layer, dropout -> linear -> ReLU ([`feature_layer`]). NCHW,
//! f32 or f64, parallel over the batch.
//!
//! candle's generic CPU kernels make one MNIST epoch of the reference model take minutes;
//! these are the CPU fast path. Other devices keep candle's ops (see `model::Trunk`).

// Channel loops index several per-channel arrays at once.
#![allow(clippy::needless_range_loop)]

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{
    CpuStorage, CustomOp1, CustomOp3, DType, Device, Layout, Shape, Tensor, WithDType,
};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

pub use crate::feature_kernel::feature_layer;

/// The element types the kernels run on.
pub trait Elem:
    WithDType
    + faer::traits::RealField
    + Copy
    + Send
    + Sync
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::AddAssign
    + std::ops::SubAssign
    + std::ops::MulAssign
    + Default
{
    /// Zero.
    const ZERO: Self;
    /// self * a + b with one rounding: one instruction where the CPU has FMA, a slow
    /// library call where it does not (the kernels check for FMA first).
    fn fused_mul_add(self, a: Self, b: Self) -> Self;
}
impl Elem for f32 {
    const ZERO: Self = 0.0;
    #[inline(always)]
    fn fused_mul_add(self, a: Self, b: Self) -> Self {
        self.mul_add(a, b)
    }
}
impl Elem for f64 {
    const ZERO: Self = 0.0;
    #[inline(always)]
    fn fused_mul_add(self, a: Self, b: Self) -> Self {
        self.mul_add(a, b)
    }
}

pub(crate) fn slice<'a, T: Elem>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => candle_core::bail!("a fast-path kernel's inputs must be contiguous"),
    }
}

/// Runs `f` on the host slices of CPU tensors, without copying the contiguous ones.
pub(crate) fn with_slices<T: Elem, R>(
    ts: &[&Tensor],
    f: impl FnOnce(&[&[T]]) -> R,
) -> candle_core::Result<R> {
    let owned: Vec<Tensor> = ts
        .iter()
        .map(|t| t.contiguous())
        .collect::<candle_core::Result<_>>()?;
    let guards: Vec<_> = owned.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices: Vec<&[T]> = Vec::with_capacity(guards.len());
    for (g, l) in &guards {
        match &**g {
            candle_core::Storage::Cpu(c) => slice_into(c, l, &mut slices)?,
            _ => candle_core::bail!("the fast kernels run on the CPU only"),
        }
    }
    Ok(f(&slices))
}

fn slice_into<'a, T: Elem>(
    c: &'a CpuStorage,
    l: &Layout,
    out: &mut Vec<&'a [T]>,
) -> candle_core::Result<()> {
    out.push(slice::<T>(c, l)?);
    Ok(())
}

/// Runs `$body` with `$t` the element type of `$dtype` (f32 or f64); other dtypes are an
/// error naming the op.
macro_rules! by_dtype {
    ($dtype:expr, $op:expr, $t:ident => $body:expr) => {
        match $dtype {
            DType::F32 => {
                type $t = f32;
                $body
            }
            DType::F64 => {
                type $t = f64;
                $body
            }
            dt => candle_core::bail!("{}: unsupported dtype {dt:?}", $op),
        }
    };
}
pub(crate) use by_dtype;

/// True when gradients must flow into `t` (a variable or the result of tracked ops).
pub(crate) fn needs_grad(t: &Tensor) -> bool {
    t.is_variable() || t.track_op()
}

fn tensor<T: Elem>(v: Vec<T>, shape: &[usize]) -> candle_core::Result<Tensor> {
    Tensor::from_vec(v, shape, &Device::Cpu)
}

/// dst (m x n, row-major) (+)= a (m x k, row-major or its transpose) * b (k x n, row-major or
/// its transpose), sequential (callers parallelize over the batch).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm<T: Elem>(
    dst: &mut [T],
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    a_t: bool,
    b: &[T],
    b_t: bool,
    accumulate: bool,
) {
    let am = if a_t {
        MatRef::from_row_major_slice(a, k, m).transpose()
    } else {
        MatRef::from_row_major_slice(a, m, k)
    };
    let bm = if b_t {
        MatRef::from_row_major_slice(b, n, k).transpose()
    } else {
        MatRef::from_row_major_slice(b, k, n)
    };
    let dm = MatMut::from_row_major_slice_mut(dst, m, n);
    let acc = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    faer::linalg::matmul::matmul(dm, acc, am, bm, T::from_f64(1.0), Par::Seq);
}

/// im2col of one C x H x W image for a 3x3 kernel with padding 1: (C*9) x (H*W).
#[inline(always)]
fn im2col3<T: Elem>(x: &[T], c: usize, h: usize, w: usize, col: &mut [T]) {
    for ci in 0..c {
        let plane = &x[ci * h * w..(ci + 1) * h * w];
        for ky in 0..3 {
            for kx in 0..3 {
                let row = &mut col[((ci * 9) + ky * 3 + kx) * h * w..][..h * w];
                for y in 0..h {
                    let sy = y as isize + ky as isize - 1;
                    let out = &mut row[y * w..(y + 1) * w];
                    if sy < 0 || sy >= h as isize {
                        out.fill(T::ZERO);
                        continue;
                    }
                    let src = &plane[sy as usize * w..(sy as usize + 1) * w];
                    match kx {
                        0 => {
                            out[0] = T::ZERO;
                            out[1..].copy_from_slice(&src[..w - 1]);
                        }
                        1 => out.copy_from_slice(src),
                        _ => {
                            out[..w - 1].copy_from_slice(&src[1..]);
                            out[w - 1] = T::ZERO;
                        }
                    }
                }
            }
        }
    }
}

/// The adjoint of [`im2col3`]: accumulates (C*9) x (H*W) columns into a C x H x W image.
#[inline(always)]
fn col2im3<T: Elem>(col: &[T], c: usize, h: usize, w: usize, x: &mut [T]) {
    x.fill(T::ZERO);
    for ci in 0..c {
        let plane = &mut x[ci * h * w..(ci + 1) * h * w];
        for ky in 0..3 {
            for kx in 0..3 {
                let row = &col[((ci * 9) + ky * 3 + kx) * h * w..][..h * w];
                for y in 0..h {
                    let sy = y as isize + ky as isize - 1;
                    if sy < 0 || sy >= h as isize {
                        continue;
                    }
                    let dst = &mut plane[sy as usize * w..(sy as usize + 1) * w];
                    let src = &row[y * w..(y + 1) * w];
                    match kx {
                        0 => dst[..w - 1]
                            .iter_mut()
                            .zip(&src[1..])
                            .for_each(|(d, s)| *d += *s),
                        1 => dst.iter_mut().zip(src).for_each(|(d, s)| *d += *s),
                        _ => dst[1..]
                            .iter_mut()
                            .zip(&src[..w - 1])
                            .for_each(|(d, s)| *d += *s),
                    }
                }
            }
        }
    }
}

/// Shared per-sample building blocks: the standalone ops and the fused block are made of
/// these, so each computation is written once.
///
/// One sample's dense convolution: out (Co x HW) = bias + W cols(src), where cols is the 3x3
/// im2col of src (into `col`) or src itself for a 1x1 kernel.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn conv_sample_fwd<T: Elem>(
    src: &[T],
    w: &[T],
    bias: &[T],
    (ci, co, k): (usize, usize, usize),
    h: usize,
    wd: usize,
    col: &mut [T],
    out: &mut [T],
) {
    let hw = h * wd;
    if k == 3 {
        im2col3(src, ci, h, wd, col);
    }
    let cols: &[T] = if k == 3 { col } else { src };
    for (c, row) in out.chunks_mut(hw).enumerate() {
        row.fill(bias[c]);
    }
    gemm(out, co, hw, ci * k * k, w, false, cols, false, true);
}

/// One sample's dense-convolution backward for upstream g (Co x HW): dw (Co x Ci k k) and db
/// (Co) are overwritten; dx (Ci x HW), when given, receives the input gradient. `col` must
/// hold the im2col of src when k = 3 (as `conv_sample_fwd` leaves it) unless `fill_col`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn conv_sample_bwd<T: Elem>(
    src: &[T],
    w: &[T],
    g: &[T],
    (ci, co, k): (usize, usize, usize),
    h: usize,
    wd: usize,
    col: &mut [T],
    fill_col: bool,
    dcol: &mut [T],
    dx: Option<&mut [T]>,
    dw: &mut [T],
    db: &mut [T],
) {
    let (hw, kk) = (h * wd, ci * k * k);
    for (c, d) in db.iter_mut().enumerate() {
        *d = lane_sum(&g[c * hw..(c + 1) * hw]);
    }
    if k == 3 && fill_col {
        im2col3(src, ci, h, wd, col);
    }
    let cols: &[T] = if k == 3 { col } else { src };
    gemm(dw, co, kk, hw, g, false, cols, true, false);
    match dx {
        Some(dx) if k == 3 => {
            gemm(dcol, kk, hw, co, w, true, g, false, false);
            col2im3(dcol, ci, h, wd, dx);
        }
        Some(dx) => gemm(dx, kk, hw, co, w, true, g, false, false),
        None => {}
    }
}

/// Defines the function `$name` with the given body, compiled twice: as is, and for AVX2 + FMA
/// (8 f32 lanes instead of SSE2's 4), the latter chosen at run time when the CPU has them.
/// The body and the `#[inline(always)]` helpers it calls are inlined into the
/// `#[target_feature]` twin, so that their loops (written to vectorize: elementwise, or
/// reductions over independent lanes, selects instead of branches) are compiled for AVX2. (A
/// closure handed to a `#[target_feature]` function is not reliably inlined into it: large
/// ones stay baseline code.)
macro_rules! multiversion {
    ($(#[$attr:meta])* fn $name:ident<$T:ident>($($a:ident: $t:ty),* $(,)?) $body:block) => {
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        #[inline]
        fn $name<$T: $crate::kernels::Elem>($($a: $t),*) {
            #[allow(clippy::too_many_arguments)]
            #[inline(always)]
            fn imp<$T: $crate::kernels::Elem>($($a: $t),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn avx2<$T: $crate::kernels::Elem>($($a: $t),*) {
                    imp($($a),*)
                }
                if $crate::kernels::has_avx2() {
                    // SAFETY: the running CPU has the features `avx2` is compiled with.
                    return unsafe { avx2($($a),*) };
                }
            }
            imp($($a),*)
        }
    };
}
pub(crate) use multiversion;

/// True when the CPU has AVX2 and FMA (detected once, then cached by std).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn has_avx2() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// True when [`Elem::fused_mul_add`] is one instruction: x86-64 with FMA (the CPUs the AVX2
/// twins of [`multiversion`] run on), and AArch64.
#[inline(always)]
pub(crate) fn has_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    return has_avx2();
    #[cfg(target_arch = "aarch64")]
    return true;
    #[allow(unreachable_code)]
    false
}

/// Independent accumulators of the lane reductions (two AVX2 f32 vectors).
const LANES: usize = 16;

/// sum x, over independent lanes (vectorizes; a single accumulator would not).
#[inline(always)]
pub(crate) fn lane_sum<T: Elem>(x: &[T]) -> T {
    let mut acc = [T::ZERO; LANES];
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for i in 0..LANES {
            acc[i] += c[i];
        }
    }
    let mut s = T::ZERO;
    for v in it.remainder() {
        s += *v;
    }
    acc.iter().fold(s, |a, v| a + *v)
}

/// sum a b, over independent lanes.
#[inline(always)]
pub(crate) fn lane_dot<T: Elem>(a: &[T], b: &[T]) -> T {
    let mut acc = [T::ZERO; LANES];
    let (mut ia, mut ib) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    for (ca, cb) in (&mut ia).zip(&mut ib) {
        for i in 0..LANES {
            acc[i] += ca[i] * cb[i];
        }
    }
    let mut s = T::ZERO;
    for (x, y) in ia.remainder().iter().zip(ib.remainder()) {
        s += *x * *y;
    }
    acc.iter().fold(s, |a, v| a + *v)
}

/// (sum x, sum x^2), over independent lanes.
#[inline(always)]
fn lane_sum_sq<T: Elem>(x: &[T]) -> (T, T) {
    // LLVM vectorizes the portable loop below with a lane reversal (two shuffles) per vector.
    #[cfg(target_arch = "x86_64")]
    if let Some(x) = as_f32(x) {
        if has_avx2() {
            // SAFETY: the CPU has AVX2.
            let (s, s2) = unsafe { lane_sum_sq_f32_avx2(x) };
            return (T::from_f64(s as f64), T::from_f64(s2 as f64));
        }
    }
    let (mut acc, mut acc2) = ([T::ZERO; LANES], [T::ZERO; LANES]);
    let mut it = x.chunks_exact(LANES);
    for c in &mut it {
        for i in 0..LANES {
            acc[i] += c[i];
            acc2[i] += c[i] * c[i];
        }
    }
    let (mut s, mut s2) = (T::ZERO, T::ZERO);
    for v in it.remainder() {
        s += *v;
        s2 += *v * *v;
    }
    for i in 0..LANES {
        s += acc[i];
        s2 += acc2[i];
    }
    (s, s2)
}

/// [`lane_sum_sq`] for f32 with AVX2: the same lanes, the same order of additions (products
/// and sums rounded separately, as the portable loop), so the same result.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn lane_sum_sq_f32_avx2(x: &[f32]) -> (f32, f32) {
    use std::arch::x86_64::*;
    let mut it = x.chunks_exact(LANES);
    let (mut a0, mut a1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let (mut q0, mut q1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    for c in &mut it {
        // SAFETY: a chunk holds LANES = 16 values.
        let (v0, v1) = unsafe {
            (
                _mm256_loadu_ps(c.as_ptr()),
                _mm256_loadu_ps(c.as_ptr().add(8)),
            )
        };
        a0 = _mm256_add_ps(a0, v0);
        a1 = _mm256_add_ps(a1, v1);
        q0 = _mm256_add_ps(q0, _mm256_mul_ps(v0, v0));
        q1 = _mm256_add_ps(q1, _mm256_mul_ps(v1, v1));
    }
    let (mut s, mut s2) = (0.0f32, 0.0f32);
    for v in it.remainder() {
        s += *v;
        s2 += *v * *v;
    }
    let (mut acc, mut acc2) = ([0.0f32; LANES], [0.0f32; LANES]);
    // SAFETY: both arrays hold 16 values.
    unsafe {
        _mm256_storeu_ps(acc.as_mut_ptr(), a0);
        _mm256_storeu_ps(acc.as_mut_ptr().add(8), a1);
        _mm256_storeu_ps(acc2.as_mut_ptr(), q0);
        _mm256_storeu_ps(acc2.as_mut_ptr().add(8), q1);
    }
    for i in 0..LANES {
        s += acc[i];
        s2 += acc2[i];
    }
    (s, s2)
}

/// Copies an h x w plane into `pad` ((h + 2) x (w + 2)) inside a zero border.
#[inline(always)]
fn pad_plane<T: Elem>(src: &[T], h: usize, w: usize, pad: &mut [T]) {
    let pw = w + 2;
    pad[..pw].fill(T::ZERO);
    pad[(h + 1) * pw..(h + 2) * pw].fill(T::ZERO);
    for y in 0..h {
        let row = &mut pad[(y + 1) * pw..(y + 2) * pw];
        row[0] = T::ZERO;
        row[w + 1] = T::ZERO;
        row[1..=w].copy_from_slice(&src[y * w..(y + 1) * w]);
    }
}

/// out[y][x] = bias + sum_{ky, kx} k[ky][kx] pad[y + ky][x + kx]: the 3x3 correlation of a
/// padded plane (a depthwise convolution with padding 1).
#[inline(always)]
fn corr3<T: Elem>(pad: &[T], h: usize, w: usize, k: &[T], bias: T, out: &mut [T]) {
    let pw = w + 2;
    let k = [k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]];
    for y in 0..h {
        let o = &mut out[y * w..(y + 1) * w];
        let (r0, r1, r2) = (
            &pad[y * pw..(y + 1) * pw],
            &pad[(y + 1) * pw..(y + 2) * pw],
            &pad[(y + 2) * pw..(y + 3) * pw],
        );
        let (a0, a1, a2) = (&r0[..w], &r0[1..w + 1], &r0[2..w + 2]);
        let (b0, b1, b2) = (&r1[..w], &r1[1..w + 1], &r1[2..w + 2]);
        let (c0, c1, c2) = (&r2[..w], &r2[1..w + 1], &r2[2..w + 2]);
        for x in 0..w {
            o[x] = bias
                + k[0] * a0[x]
                + k[1] * a1[x]
                + k[2] * a2[x]
                + k[3] * b0[x]
                + k[4] * b1[x]
                + k[5] * b2[x]
                + k[6] * c0[x]
                + k[7] * c1[x]
                + k[8] * c2[x];
        }
    }
}

/// dw[ky][kx] = sum_{y, x} g[y][x] pad[y + ky][x + kx]: the gradient of a 3x3 correlation
/// with respect to its kernel. Nine accumulators of 8 lanes (one AVX2 register each for f32)
/// over runs of 8 columns, so that each run of g is loaded once for the nine taps and nothing
/// is stored until the end (accumulators in memory cost a load and a store per product).
#[inline(always)]
fn corr3_weight_grad<T: Elem>(g: &[T], pad: &[T], h: usize, w: usize, dw: &mut [T]) {
    // LLVM's SLP vectorizer turns the portable loop below, once inlined into a caller whose
    // plane width is a constant, into shuffles across the nine taps with the accumulators
    // spilled to the stack (a third of a depthwise block's backward); the intrinsics keep
    // one register per tap.
    #[cfg(target_arch = "x86_64")]
    if let (Some(g), Some(pad), Some(dw)) = (as_f32(g), as_f32(pad), as_f32_mut(dw)) {
        if has_avx2() && g.len() >= h * w && pad.len() >= (h + 2) * (w + 2) && dw.len() >= 9 {
            // SAFETY: the CPU has AVX2 and FMA, and the lengths were checked above.
            unsafe { corr3_weight_grad_f32_avx2(g, pad, h, w, dw) };
            return;
        }
    }
    const L: usize = 8;
    /// a += g s over one run of L columns.
    #[inline(always)]
    fn run<T: Elem>(a: &mut [T; L], g: &[T; L], s: &[T]) {
        let s: &[T; L] = s[..L].try_into().expect("a run of L columns");
        for l in 0..L {
            a[l] += g[l] * s[l];
        }
    }
    let pw = w + 2;
    let full = w - w % L;
    let mut acc = [[T::ZERO; L]; 9];
    let mut tail = [T::ZERO; 9];
    for y in 0..h {
        let gr = &g[y * w..(y + 1) * w];
        let (r0, r1, r2) = (
            &pad[y * pw..(y + 1) * pw],
            &pad[(y + 1) * pw..(y + 2) * pw],
            &pad[(y + 2) * pw..(y + 3) * pw],
        );
        let [a0, a1, a2, a3, a4, a5, a6, a7, a8] = &mut acc;
        for (c, gv) in gr[..full].chunks_exact(L).enumerate() {
            let gv: &[T; L] = gv.try_into().expect("chunks of L");
            let x = c * L;
            run(a0, gv, &r0[x..]);
            run(a1, gv, &r0[x + 1..]);
            run(a2, gv, &r0[x + 2..]);
            run(a3, gv, &r1[x..]);
            run(a4, gv, &r1[x + 1..]);
            run(a5, gv, &r1[x + 2..]);
            run(a6, gv, &r2[x..]);
            run(a7, gv, &r2[x + 1..]);
            run(a8, gv, &r2[x + 2..]);
        }
        for x in full..w {
            for (ky, r) in [r0, r1, r2].iter().enumerate() {
                for kx in 0..3 {
                    tail[ky * 3 + kx] += gr[x] * r[x + kx];
                }
            }
        }
    }
    for k in 0..9 {
        dw[k] = acc[k].iter().fold(tail[k], |s, v| s + *v);
    }
}

/// `s` as f32 when T is f32.
#[inline(always)]
fn as_f32<T: Elem>(s: &[T]) -> Option<&[f32]> {
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>())
        // SAFETY: T is f32.
        .then(|| unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<f32>(), s.len()) })
}

/// `s` as f32 when T is f32.
#[inline(always)]
fn as_f32_mut<T: Elem>(s: &mut [T]) -> Option<&mut [f32]> {
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>())
        // SAFETY: T is f32.
        .then(|| unsafe { std::slice::from_raw_parts_mut(s.as_mut_ptr().cast::<f32>(), s.len()) })
}

/// [`corr3_weight_grad`] for f32 with AVX2: nine accumulator registers over runs of 8
/// columns, one load of g per run, unaligned loads of the three shifted padded rows.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `g` must hold h w values, `pad` (h + 2) (w + 2), `dw` 9.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn corr3_weight_grad_f32_avx2(g: &[f32], pad: &[f32], h: usize, w: usize, dw: &mut [f32]) {
    use std::arch::x86_64::*;
    let pw = w + 2;
    let full = w - w % 8;
    let mut acc = [_mm256_setzero_ps(); 9];
    let mut tail = [0.0f32; 9];
    for y in 0..h {
        let gr = &g[y * w..(y + 1) * w];
        let rows = [
            &pad[y * pw..(y + 1) * pw],
            &pad[(y + 1) * pw..(y + 2) * pw],
            &pad[(y + 2) * pw..(y + 3) * pw],
        ];
        let mut x = 0;
        while x < full {
            // SAFETY: x + 8 <= w, and x + 2 + 8 <= w + 2 = pw for the shifted rows.
            unsafe {
                let gv = _mm256_loadu_ps(gr.as_ptr().add(x));
                for (ky, r) in rows.iter().enumerate() {
                    for kx in 0..3 {
                        let s = _mm256_loadu_ps(r.as_ptr().add(x + kx));
                        acc[ky * 3 + kx] = _mm256_fmadd_ps(gv, s, acc[ky * 3 + kx]);
                    }
                }
            }
            x += 8;
        }
        for x in full..w {
            for (ky, r) in rows.iter().enumerate() {
                for kx in 0..3 {
                    tail[ky * 3 + kx] += gr[x] * r[x + kx];
                }
            }
        }
    }
    for k in 0..9 {
        let mut lanes = [0.0f32; 8];
        // SAFETY: `lanes` holds 8 f32.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc[k]) };
        dw[k] = lanes.iter().fold(tail[k], |s, v| s + *v);
    }
}

/// Runs `$body` with `$w` (a row length: a trunk plane's, or n of the parameterization's
/// n x n matrices) known at compile time for 8, 16 and 32, else as is: the row loops inlined
/// into the body are then fully unrolled and vectorized for short rows (8 or 16 elements,
/// where a loop of unknown length runs its scalar or 4-lane remainder code).
macro_rules! with_fixed_width {
    ($w:ident, $body:block) => {
        match $w {
            8 => {
                let $w: usize = 8;
                $body
            }
            16 => {
                let $w: usize = 16;
                $body
            }
            32 => {
                let $w: usize = 32;
                $body
            }
            _ => $body,
        }
    };
}
pub(crate) use with_fixed_width;

/// Buffers of the depthwise helpers: a padded plane.
struct DepthwiseScratch<T> {
    pad: Vec<T>,
}

impl<T: Elem> DepthwiseScratch<T> {
    fn new(h: usize, w: usize) -> Self {
        DepthwiseScratch {
            pad: vec![T::ZERO; (h + 2) * (w + 2)],
        }
    }
}

/// One sample's depthwise 3x3 convolution (C planes, padding 1): out = bias + w * x.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn depthwise_sample_fwd<T: Elem>(
    x: &[T],
    w: &[T],
    bias: &[T],
    c: usize,
    h: usize,
    wd: usize,
    sc: &mut DepthwiseScratch<T>,
    out: &mut [T],
) {
    let hw = h * wd;
    with_fixed_width!(wd, {
        for ch in 0..c {
            pad_plane(&x[ch * hw..(ch + 1) * hw], h, wd, &mut sc.pad);
            corr3(
                &sc.pad,
                h,
                wd,
                &w[ch * 9..ch * 9 + 9],
                bias[ch],
                &mut out[ch * hw..(ch + 1) * hw],
            );
        }
    })
}

/// One sample's depthwise backward for upstream g: `dwb` = [dw (C x 9), db (C)] is
/// overwritten; dx, when given, receives the input gradient (the correlation of g with the
/// flipped kernel).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn depthwise_sample_bwd<T: Elem>(
    x: &[T],
    w: &[T],
    g: &[T],
    c: usize,
    h: usize,
    wd: usize,
    sc: &mut DepthwiseScratch<T>,
    mut dx: Option<&mut [T]>,
    dwb: &mut [T],
) {
    let hw = h * wd;
    let (dw, db) = dwb.split_at_mut(c * 9);
    with_fixed_width!(wd, {
        for ch in 0..c {
            let gp = &g[ch * hw..(ch + 1) * hw];
            db[ch] = lane_sum(gp);
            pad_plane(&x[ch * hw..(ch + 1) * hw], h, wd, &mut sc.pad);
            corr3_weight_grad(gp, &sc.pad, h, wd, &mut dw[ch * 9..ch * 9 + 9]);
            if let Some(d) = dx.as_deref_mut() {
                let k = &w[ch * 9..ch * 9 + 9];
                let flipped = [k[8], k[7], k[6], k[5], k[4], k[3], k[2], k[1], k[0]];
                pad_plane(gp, h, wd, &mut sc.pad);
                corr3(
                    &sc.pad,
                    h,
                    wd,
                    &flipped,
                    T::ZERO,
                    &mut d[ch * hw..(ch + 1) * hw],
                );
            }
        }
    })
}

/// The samples each rayon thread takes, as one contiguous run (so that per-thread buffers
/// are allocated once per call, not once per work item).
pub(crate) fn run_len(b: usize) -> usize {
    b.div_ceil(rayon::current_num_threads().max(1)).max(1)
}
/// Sums per-sample partial results (chunks of `len`) in sample order (deterministic).
pub(crate) fn reduce_chunks<T: Elem>(parts: &[T], len: usize) -> Vec<T> {
    let mut acc = vec![T::ZERO; len];
    for chunk in parts.chunks(len) {
        acc.iter_mut().zip(chunk).for_each(|(a, v)| *a += *v);
    }
    acc
}

/// Mean and biased variance per channel from per-sample [sums (C), sums of squares (C)].
fn finish_stats(partial: &[f64], c: usize, n: f64) -> (Vec<f64>, Vec<f64>) {
    let tot = reduce_chunks(partial, 2 * c);
    let mean: Vec<f64> = tot[..c].iter().map(|s| s / n).collect();
    let var = (0..c)
        .map(|ch| (tot[c + ch] / n - mean[ch] * mean[ch]).max(0.0))
        .collect();
    (mean, var)
}

/// Batch norm as y = scale x + shift per channel; also 1 / sqrt(var + eps).
fn bn_scale_shift<T: Elem>(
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
fn bn_relu_sample<T: Elem>(x: &[T], scale: &[T], shift: &[T], hw: usize, y: &mut [T]) {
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
fn bn_backward<T: Elem>(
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

/// Dense convolution, stride 1, kernel 1 (no padding) or 3 (padding 1), with bias:
/// x [B, Ci, H, W], w [Co, Ci, k, k], b [Co] -> [B, Co, H, W].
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
                    bias,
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

fn dims4(l: &Layout) -> candle_core::Result<(usize, usize, usize, usize)> {
    l.shape().dims4()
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
        macro_rules! go {
            ($t:ty) => {{
                let (a, b, c) = with_slices::<$t, _>(&[x, w, g], |s| {
                    self.bwd::<$t>(s[0], s[1], s[2], d, co, want_dx)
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
            }};
        }
        Ok(match x.dtype() {
            DType::F32 => go!(f32),
            _ => go!(f64),
        })
    }
}

/// Depthwise 3x3 convolution, padding 1, with bias: x [B, C, H, W], w [C, 1, 3, 3], b [C].
#[derive(Debug, Clone, Copy)]
pub struct DepthwiseConv3x3;

multiversion! {
    /// [`depthwise_sample_fwd`], vectorized for the CPU.
    fn depthwise_fwd<T>(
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
    fn depthwise_bwd<T>(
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
        macro_rules! go {
            ($t:ty) => {{
                let (a, b, cc) =
                    with_slices::<$t, _>(&[x, w, g], |s| Self::bwd::<$t>(s[0], s[1], s[2], d))?;
                (
                    tensor(a, x.dims())?,
                    tensor(b, w.dims())?,
                    tensor(cc, &[c])?,
                )
            }};
        }
        let (dx, dw, db) = match x.dtype() {
            DType::F32 => go!(f32),
            _ => go!(f64),
        };
        Ok((Some(dx), Some(dw), Some(db)))
    }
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
fn channel_stats<T: Elem>(x: &[T], b: usize, c: usize, hw: usize) -> (Vec<f64>, Vec<f64>) {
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
        macro_rules! go {
            ($t:ty) => {{
                let (a, b, cc) = with_slices::<$t, _>(&[x, gamma, res, g], |s| {
                    self.bwd::<$t>(s[0], s[1], s[2], s[3], d)
                })?;
                (tensor(a, x.dims())?, tensor(b, &[c])?, tensor(cc, &[c])?)
            }};
        }
        let (dx, dg, db) = match x.dtype() {
            DType::F32 => go!(f32),
            _ => go!(f64),
        };
        Ok((Some(dx), Some(dg), Some(db)))
    }
}

/// 2x2 max-pooling with stride 2 (an odd last row or column is dropped, as candle and PyTorch
/// do); the gradient goes to the first maximum.
#[derive(Debug, Clone, Copy)]
pub struct MaxPool2;

impl MaxPool2 {
    fn fwd<T: Elem>(x: &[T], h: usize, w: usize) -> Vec<T> {
        let (oh, ow) = (h / 2, w / 2);
        let planes = x.len() / (h * w);
        let mut out = vec![T::ZERO; planes * oh * ow];
        out.par_chunks_mut(oh * ow).enumerate().for_each(|(p, o)| {
            let src = &x[p * h * w..(p + 1) * h * w];
            for y in 0..oh {
                let (r0, r1) = (
                    &src[2 * y * w..(2 * y + 1) * w],
                    &src[(2 * y + 1) * w..(2 * y + 2) * w],
                );
                for xx in 0..ow {
                    let mut m = r0[2 * xx];
                    for v in [r0[2 * xx + 1], r1[2 * xx], r1[2 * xx + 1]] {
                        if v > m {
                            m = v;
                        }
                    }
                    o[y * ow + xx] = m;
                }
            }
        });
        out
    }

    fn bwd<T: Elem>(x: &[T], g: &[T], h: usize, w: usize) -> Vec<T> {
        let (oh, ow) = (h / 2, w / 2);
        let mut dx = vec![T::ZERO; x.len()];
        dx.par_chunks_mut(h * w).enumerate().for_each(|(p, d)| {
            let src = &x[p * h * w..(p + 1) * h * w];
            let gp = &g[p * oh * ow..(p + 1) * oh * ow];
            for y in 0..oh {
                for xx in 0..ow {
                    let cand = [
                        (2 * y) * w + 2 * xx,
                        (2 * y) * w + 2 * xx + 1,
                        (2 * y + 1) * w + 2 * xx,
                        (2 * y + 1) * w + 2 * xx + 1,
                    ];
                    let mut best = cand[0];
                    for &i in &cand[1..] {
                        if src[i] > src[best] {
                            best = i;
                        }
                    }
                    d[best] = gp[y * ow + xx];
                }
            }
        });
        dx
    }
}

impl CustomOp1 for MaxPool2 {
    fn name(&self) -> &'static str {
        "max-pool2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = dims4(l)?;
        if h < 2 || w < 2 {
            candle_core::bail!("max-pool2: the input {h}x{w} is smaller than the window")
        }
        let out = by_dtype!(s.dtype(), "max-pool2", T => T::to_cpu_storage_owned(Self::fwd::<T>(slice(s, l)?, h, w)));
        Ok((out, Shape::from((b, c, h / 2, w / 2))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (_, _, h, w) = x.dims4()?;
        let dx = match x.dtype() {
            DType::F32 => tensor(
                with_slices::<f32, _>(&[x, g], |s| Self::bwd::<f32>(s[0], s[1], h, w))?,
                x.dims(),
            )?,
            _ => tensor(
                with_slices::<f64, _>(&[x, g], |s| Self::bwd::<f64>(s[0], s[1], h, w))?,
                x.dims(),
            )?,
        };
        Ok(Some(dx))
    }
}

/// Dense convolution (kernel 1 or 3, padding k / 2) with bias, on the fast path.
pub fn conv2d(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let k = w.dims4()?.2;
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, Conv2dDense { k })
}

/// Depthwise 3x3 convolution with bias, on the fast path.
pub fn depthwise_conv3x3(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, DepthwiseConv3x3)
}

/// 2x2 max-pooling, on the fast path.
pub fn max_pool2(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(MaxPool2)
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
const GRAM_MAX_K: usize = 9;

/// Samples whose parameter gradients a block's backward sums in one buffer.
const GRAD_GROUP: usize = 8;

/// What an op's forward keeps for its backward (a [`FusedBlock`]'s activations, a
/// [`FusedTrunk`]'s intermediate outputs, the parameterization's per-sample factors), so
/// that the backward does not recompute it; type-erased, as the element type is known only
/// when the op runs.
pub type SavedActivations = Arc<Mutex<Option<Box<dyn std::any::Any + Send>>>>;

/// Stores `v` in `slot`, replacing what it held.
pub(crate) fn keep<V: std::any::Any + Send>(slot: &SavedActivations, v: V) {
    if let Ok(mut g) = slot.lock() {
        *g = Some(Box::new(v));
    }
}

/// Takes the value in `slot` if it is a `V` (the slot is empty afterwards either way).
pub(crate) fn take_kept<V: std::any::Any>(slot: &SavedActivations) -> Option<V> {
    let held = slot.lock().ok()?.take()?;
    held.downcast::<V>().ok().map(|b| *b)
}

/// A block's intermediates for one batch.
struct Activations<T> {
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

/// Reuse of the large per-batch buffers between steps: freshly allocated ones of this size
/// come from the OS and are page-faulted (and zeroed) on every step.
pub(crate) mod pool {
    use std::any::Any;
    use std::sync::Mutex;

    static FREE: Mutex<Vec<Box<dyn Any + Send>>> = Mutex::new(Vec::new());
    /// Largest total kept, in elements of any type.
    const CAP: usize = 64 << 20;

    /// A buffer of length `n`. Its contents are unspecified (old values): callers overwrite
    /// all of it.
    pub(crate) fn take<T: Copy + Default + Send + 'static>(n: usize) -> Vec<T> {
        let found = FREE.lock().ok().and_then(|mut free| {
            let i = free
                .iter()
                .position(|b| b.downcast_ref::<Vec<T>>().is_some_and(|v| v.len() == n))?;
            free.remove(i).downcast::<Vec<T>>().ok()
        });
        match found {
            Some(v) => *v,
            None => vec![T::default(); n],
        }
    }

    /// Hands a buffer back for a later [`take`]. Over the cap, the oldest buffers go first
    /// (so that buffers nobody takes again cannot crowd out those a step reuses).
    pub(crate) fn give<T: Copy + Default + Send + 'static>(v: Vec<T>) {
        if v.is_empty() || v.len() > CAP {
            return;
        }
        let len = |b: &Box<dyn Any + Send>| {
            b.downcast_ref::<Vec<f32>>()
                .map(|v| v.len())
                .or_else(|| b.downcast_ref::<Vec<f64>>().map(|v| v.len()))
                .or_else(|| b.downcast_ref::<Vec<u8>>().map(|v| v.len()))
                .unwrap_or(0)
        };
        if let Ok(mut free) = FREE.lock() {
            let mut held: usize = free.iter().map(len).sum();
            while held + v.len() > CAP && !free.is_empty() {
                held -= len(&free.remove(0));
            }
            free.push(Box::new(v));
        }
    }
}

struct Packed<'a, T> {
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
fn bn_relu_pool_plane<T: Elem>(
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
fn unpool_grad_plane<T: Elem>(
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
unsafe fn unpool_grad_plane_f32_avx2(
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
    fn input_mismatch(&self, d: (usize, usize, usize, usize)) -> Option<String> {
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
    fn output_dims(&self, d: (usize, usize, usize, usize)) -> (usize, usize, usize, usize) {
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

    fn fwd<T: Elem>(&self, x: &[T], params: &[T], d: (usize, usize, usize, usize)) -> Vec<T> {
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
    fn bwd<T: Elem>(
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
    fn gram_sample<T>(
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
    fn sparse_grad_sample<T>(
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
    fn conv_sample<T>(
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
        conv_sample_fwd(src, p.w, p.b, (ci, co, blk.k), h, w, &mut sc.col, h2);
        if part.len() == 2 * co {
            for ch in 0..co {
                let (a, a2) = lane_sum_sq(&h2[ch * hw..(ch + 1) * hw]);
                part[ch] = a.to_f64();
                part[co + ch] = a2.to_f64();
            }
        }
    }
}

multiversion! {
    /// Batch norm (scale, shift) -> ReLU -> pool of one sample's convolution output, with the
    /// position of each maximum and the convolution's value there.
    fn pool_sample<T>(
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
    fn bn_sums_sample<T>(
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
    fn sample_bwd<T>(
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
struct Scratch<T> {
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
struct BwdScratch<T> {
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
trait PackedBackward {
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

impl PackedBackward for FusedTrunk {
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
fn packed_backward<O: PackedBackward>(
    op: &O,
    x: &Tensor,
    params: &Tensor,
    res: &Tensor,
    g: &Tensor,
) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
    let d = x.dims4()?;
    let want_dx = needs_grad(x);
    macro_rules! go {
        ($t:ty) => {{
            let (dx, dp) = with_slices::<$t, _>(&[x, params, res, g], |s| {
                crate::profile::time(crate::profile::Span::TrunkBackward, || {
                    op.backward_slices::<$t>(s[0], s[1], s[2], s[3], d, want_dx)
                })
            })?;
            let dx = if want_dx {
                Some(tensor(dx, x.dims())?)
            } else {
                None
            };
            (dx, Some(tensor(dp, params.dims())?))
        }};
    }
    Ok(match x.dtype() {
        DType::F32 => go!(f32),
        _ => go!(f64),
    })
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

/// Applies a [`FusedBlock`] to x with its parameters packed in `params`.
pub fn fused_block(x: &Tensor, params: &Tensor, block: FusedBlock) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(&params.contiguous()?, block)
}

/// Blocks applied in sequence as one op, their parameters packed end to end (each block's
/// [`FusedBlock::packed_len`] values in turn): x -> block 1 -> ... -> the last block's pooled
/// output. The intermediate outputs and their gradients stay inside the op: as separate graph
/// nodes, each intermediate gradient would be allocated, zeroed and added to by candle's
/// backward (some 12 MB of memory traffic per CIFAR-10 training step).
#[derive(Clone)]
pub struct FusedTrunk {
    /// The blocks, first to last; each block's input channels are the previous one's outputs.
    pub blocks: Vec<FusedBlock>,
    /// The intermediate outputs of a training forward (type-erased `Vec<Vec<T>>`), kept for
    /// the backward.
    pub saved: SavedActivations,
}

impl FusedTrunk {
    /// The op for `blocks`.
    pub fn new(blocks: Vec<FusedBlock>) -> Self {
        FusedTrunk {
            blocks,
            saved: Default::default(),
        }
    }

    /// Length of the packed parameter vector.
    pub fn packed_len(&self) -> usize {
        self.blocks.iter().map(FusedBlock::packed_len).sum()
    }

    /// Each block's input dims, for an input of dims `d`.
    fn dims(&self, d: (usize, usize, usize, usize)) -> Vec<(usize, usize, usize, usize)> {
        let mut out = Vec::with_capacity(self.blocks.len());
        let mut d = d;
        for blk in &self.blocks {
            out.push(d);
            d = blk.output_dims(d);
        }
        out
    }

    /// Each block's slice of the packed parameters.
    fn split<'a, T>(&self, p: &'a [T]) -> Vec<&'a [T]> {
        let mut rest = p;
        self.blocks
            .iter()
            .map(|blk| {
                let (mine, r) = rest.split_at(blk.packed_len());
                rest = r;
                mine
            })
            .collect()
    }

    /// Every block's output (the last is the op's).
    fn forward_all<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        d: (usize, usize, usize, usize),
    ) -> Vec<Vec<T>> {
        let mut outs: Vec<Vec<T>> = Vec::with_capacity(self.blocks.len());
        for ((blk, p), d) in self.blocks.iter().zip(self.split(params)).zip(self.dims(d)) {
            let input: &[T] = outs.last().map(|v| &v[..]).unwrap_or(x);
            let y = blk.fwd(input, p, d);
            outs.push(y);
        }
        outs
    }

    fn fwd<T: Elem>(&self, x: &[T], params: &[T], d: (usize, usize, usize, usize)) -> Vec<T> {
        let mut outs = self.forward_all(x, params, d);
        let last = outs.pop().unwrap_or_default();
        let training = self.blocks.iter().any(|b| b.bn.running.is_none());
        if training {
            keep(&self.saved, outs);
        } else {
            // Evaluation needs no intermediate output again: the next batch reuses them.
            for m in outs {
                pool::give(m);
            }
        }
        last
    }

    /// (dx or empty, dparams) for upstream g, with `y` the forward's output.
    fn bwd<T: Elem>(
        &self,
        x: &[T],
        params: &[T],
        y: &[T],
        g: &[T],
        d: (usize, usize, usize, usize),
        want_dx: bool,
    ) -> (Vec<T>, Vec<T>) {
        let n = self.blocks.len();
        let kept = take_kept::<Vec<Vec<T>>>(&self.saved).filter(|v| v.len() + 1 == n);
        let mids = match kept {
            Some(v) => v,
            None => {
                // No kept training forward: redo it (each block then keeps its own
                // intermediates and statistics again).
                let mut all = self.forward_all(x, params, d);
                all.pop();
                all
            }
        };
        let (dims, ps) = (self.dims(d), self.split(params));
        let mut dparams: Vec<Vec<T>> = vec![Vec::new(); n];
        // The gradient with respect to block i's output: g for the last block, else the
        // input gradient of block i + 1.
        let mut grad: Vec<T> = Vec::new();
        for i in (0..n).rev() {
            let input: &[T] = if i == 0 { x } else { &mids[i - 1] };
            let (out, gi): (&[T], &[T]) = if i + 1 == n {
                (y, g)
            } else {
                (&mids[i], &grad)
            };
            let need_dx = i > 0 || want_dx;
            let (dx, dp) = self.blocks[i].bwd(input, ps[i], out, gi, dims[i], need_dx);
            dparams[i] = dp;
            pool::give(std::mem::replace(&mut grad, dx));
        }
        for m in mids {
            pool::give(m);
        }
        (if want_dx { grad } else { Vec::new() }, dparams.concat())
    }
}

impl candle_core::CustomOp2 for FusedTrunk {
    fn name(&self) -> &'static str {
        "fused-trunk"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = dims4(l1)?;
        let last = self
            .blocks
            .last()
            .ok_or_else(|| candle_core::Error::Msg("fused trunk: no blocks".into()))?;
        if l2.dims() != [self.packed_len()] {
            candle_core::bail!(
                "fused trunk: parameters {:?}, expected [{}]",
                l2.dims(),
                self.packed_len()
            )
        }
        let dims = self.dims(d);
        for (i, (blk, bd)) in self.blocks.iter().zip(&dims).enumerate() {
            if let Some(why) = blk.input_mismatch(*bd) {
                candle_core::bail!("fused trunk: block {} {why}", i + 1)
            }
        }
        let out_d = last.output_dims(dims[dims.len() - 1]);
        let out = by_dtype!(s1.dtype(), "fused trunk", T => T::to_cpu_storage_owned(
            self.fwd::<T>(slice(s1, l1)?, slice(s2, l2)?, d)
        ));
        Ok((out, Shape::from(out_d)))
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

/// Applies a [`FusedTrunk`] to x with all its blocks' parameters packed in `params`.
pub fn fused_trunk(x: &Tensor, params: &Tensor, trunk: FusedTrunk) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op2(&params.contiguous()?, trunk)
}
