//! Fast CPU kernels for the CNN trunk, as candle custom ops with their own backward:
//! dense 3x3 and 1x1 convolutions (im2col + faer matrix products), depthwise 3x3
//! convolution, batch norm fused with ReLU, and 2x2 max-pooling; a whole block of them as one
//! op ([`FusedBlock`]) and the trunk's blocks in sequence as one op ([`FusedTrunk`], what the
//! model runs); then the feature layer, dropout -> linear -> ReLU ([`feature_layer`]). NCHW,
//! f32 or f64, parallel over the batch.
//!
//! candle's generic CPU kernels make one MNIST epoch of the reference model take minutes;
//! these are the CPU fast path. Other devices keep candle's ops (see `model::Trunk`).
//!
//! One op per file; this one holds what they share: the element trait, host-slice access,
//! the per-sample matrix product, the run-time AVX2 / AVX-512 selection (`multiversion!`), lane
//! reductions, the split of a batch between threads and the buffer pool.

// Channel loops index several per-channel arrays at once.
#![allow(clippy::needless_range_loop)]

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, DType, Device, Layout, Shape, Tensor, WithDType};
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

mod batch_norm;
mod conv;
mod depthwise;
pub(crate) mod dropout;
pub(crate) mod feature;
mod fused_block;
mod fused_trunk;
pub(crate) mod graph_step;
pub(crate) mod hyper;
pub(crate) mod hyper_synaptic;
pub(crate) mod implicit;
pub(crate) mod optim;
pub(crate) mod param;
pub(crate) mod param_discrete;
pub(crate) mod small;
pub(crate) mod solver;
pub(crate) mod spmm;

pub use batch_norm::*;
#[cfg(test)]
pub use feature::feature_layer;
pub use fused_block::*;
pub use fused_trunk::*;
#[cfg(test)]
pub use testing::*;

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
    + std::ops::DivAssign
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

/// Defines the function `$name` with the given body, compiled three times: as is, for AVX2 +
/// FMA (8 f32 lanes instead of SSE2's 4) and for AVX-512 (16), the widest the CPU has chosen
/// at run time. The body and the `#[inline(always)]` helpers it calls are inlined into the
/// `#[target_feature]` twins, so that their loops (written to vectorize: elementwise, or
/// reductions over independent lanes, selects instead of branches) are compiled for the
/// wider vectors. (A closure handed to a `#[target_feature]` function is not reliably inlined
/// into it: large ones stay baseline code.) The twins give the same numbers to the bit:
/// Rust never contracts a multiply and an add into an FMA, and lane sums keep the order
/// their source gives (training runs are byte-identical, `scripts/ab_binaries.sh`).
///
/// For AVX-512 LLVM vectorizes strided loops (transposes, column exchanges, loops across
/// the rows of a fixed-size matrix) with gathers and scatters, which on the machines
/// measured (Zen 5) ran slower than the AVX2 twin's scalar moves: such helpers are
/// `#[inline(never)]` (compiled for the baseline target wherever they are called from). The
/// gathers left (the transposed operand of `small::mm`) are in twins that measured faster
/// than their AVX2 versions all the same (`cdeq bench`'s parameterization parts).
macro_rules! multiversion {
    ($(#[$attr:meta])* $vis:vis fn $name:ident<$T:ident>($($a:ident: $t:ty),* $(,)?) $body:block) => {
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        #[inline]
        $vis fn $name<$T: $crate::cpu::Elem>($($a: $t),*) {
            #[allow(clippy::too_many_arguments)]
            #[inline(always)]
            fn imp<$T: $crate::cpu::Elem>($($a: $t),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn avx2<$T: $crate::cpu::Elem>($($a: $t),*) {
                    imp($($a),*)
                }
                #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn avx512<$T: $crate::cpu::Elem>($($a: $t),*) {
                    imp($($a),*)
                }
                match $crate::backend::Simd::current() {
                    // SAFETY: the running CPU has the features `avx512` is compiled with
                    // (`Simd::current` is at most what it detected).
                    $crate::backend::Simd::Avx512 => return unsafe { avx512($($a),*) },
                    // SAFETY: likewise for `avx2`.
                    $crate::backend::Simd::Avx2 => return unsafe { avx2($($a),*) },
                    $crate::backend::Simd::Portable => {}
                }
            }
            imp($($a),*)
        }
    };
}
pub(crate) use multiversion;

/// True when the kernels may use AVX2 and FMA ([`crate::backend::Simd::current`]).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn has_avx2() -> bool {
    crate::backend::Simd::current() >= crate::backend::Simd::Avx2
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

/// Adds `b` to every x, then returns (sum x, sum x^2) of the result, over independent lanes:
/// a convolution's bias and its batch-norm sums in one pass over the output.
#[inline(always)]
fn add_lane_sum_sq<T: Elem>(x: &mut [T], b: T) -> (T, T) {
    // LLVM vectorizes the portable loop below with a lane reversal (two shuffles) per vector.
    #[cfg(target_arch = "x86_64")]
    if let (Some(x), Some(&[b])) = (as_f32_mut(x), as_f32(&[b])) {
        if has_avx2() {
            // SAFETY: the CPU has AVX2.
            let (s, s2) = unsafe { add_lane_sum_sq_f32_avx2(x, b) };
            return (T::from_f64(s as f64), T::from_f64(s2 as f64));
        }
    }
    add_lane_sum_sq_portable(x, b)
}

/// [`add_lane_sum_sq`] without intrinsics.
#[inline(always)]
fn add_lane_sum_sq_portable<T: Elem>(x: &mut [T], b: T) -> (T, T) {
    let (mut acc, mut acc2) = ([T::ZERO; LANES], [T::ZERO; LANES]);
    let mut it = x.chunks_exact_mut(LANES);
    for c in &mut it {
        for i in 0..LANES {
            c[i] += b;
            acc[i] += c[i];
            acc2[i] += c[i] * c[i];
        }
    }
    let (mut s, mut s2) = (T::ZERO, T::ZERO);
    for v in it.into_remainder() {
        *v += b;
        s += *v;
        s2 += *v * *v;
    }
    for i in 0..LANES {
        s += acc[i];
        s2 += acc2[i];
    }
    (s, s2)
}

/// [`add_lane_sum_sq`] for f32 with AVX2: the same lanes, the same order of additions
/// (products and sums rounded separately, as the portable loop), so the same result.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn add_lane_sum_sq_f32_avx2(x: &mut [f32], b: f32) -> (f32, f32) {
    use std::arch::x86_64::*;
    let bv = _mm256_set1_ps(b);
    let mut it = x.chunks_exact_mut(LANES);
    let (mut a0, mut a1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let (mut q0, mut q1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    for c in &mut it {
        // SAFETY: a chunk holds LANES = 16 values.
        let (v0, v1) = unsafe {
            let v0 = _mm256_add_ps(_mm256_loadu_ps(c.as_ptr()), bv);
            let v1 = _mm256_add_ps(_mm256_loadu_ps(c.as_ptr().add(8)), bv);
            _mm256_storeu_ps(c.as_mut_ptr(), v0);
            _mm256_storeu_ps(c.as_mut_ptr().add(8), v1);
            (v0, v1)
        };
        a0 = _mm256_add_ps(a0, v0);
        a1 = _mm256_add_ps(a1, v1);
        q0 = _mm256_add_ps(q0, _mm256_mul_ps(v0, v0));
        q1 = _mm256_add_ps(q1, _mm256_mul_ps(v1, v1));
    }
    let (mut s, mut s2) = (0.0f32, 0.0f32);
    for v in it.into_remainder() {
        *v += b;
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

fn dims4(l: &Layout) -> candle_core::Result<(usize, usize, usize, usize)> {
    l.shape().dims4()
}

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

#[cfg(test)]
mod testing;

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX2 twin gives the portable loop's result to the bit (same lanes, same order),
    /// and both the sums of x + b.
    #[test]
    fn add_lane_sum_sq_matches_its_portable_form() {
        let mut seed = 7u32;
        let mut next = || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 * 4.0 - 2.0
        };
        for n in (0..=40).chain([64, 255, 1024, 1029]) {
            let x: Vec<f32> = (0..n).map(|_| next()).collect();
            let b = next();
            let (mut fast, mut slow) = (x.clone(), x.clone());
            let (s, s2) = add_lane_sum_sq(&mut fast, b);
            let (t, t2) = add_lane_sum_sq_portable(&mut slow, b);
            assert_eq!(
                (s.to_bits(), s2.to_bits()),
                (t.to_bits(), t2.to_bits()),
                "n = {n}"
            );
            assert_eq!(fast, slow, "n = {n}");
            let want: Vec<f64> = x.iter().map(|v| (*v + b) as f64).collect();
            let (ws, ws2) = (
                want.iter().sum::<f64>(),
                want.iter().map(|v| v * v).sum::<f64>(),
            );
            assert!(
                (s as f64 - ws).abs() <= 1e-4 * (1.0 + ws.abs()),
                "n = {n}: {s} vs {ws}"
            );
            assert!(
                (s2 as f64 - ws2).abs() <= 1e-4 * (1.0 + ws2),
                "n = {n}: {s2} vs {ws2}"
            );
            let exact: Vec<f32> = x.iter().map(|v| *v + b).collect();
            assert_eq!(fast, exact, "n = {n}");
        }
    }
}
