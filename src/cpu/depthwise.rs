//! Depthwise 3x3 convolution (padding 1): a padded plane and nine taps per channel.

use super::*;

/// Copies an h x w plane into `pad` ((h + 2) x (w + 2)) inside a zero border.
#[inline(always)]
pub(super) fn pad_plane<T: Elem>(src: &[T], h: usize, w: usize, pad: &mut [T]) {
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
pub(super) fn corr3<T: Elem>(pad: &[T], h: usize, w: usize, k: &[T], bias: T, out: &mut [T]) {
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
pub(super) fn corr3_weight_grad<T: Elem>(g: &[T], pad: &[T], h: usize, w: usize, dw: &mut [T]) {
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

/// [`corr3_weight_grad`] for f32 with AVX2: nine accumulator registers over runs of 8
/// columns, one load of g per run, unaligned loads of the three shifted padded rows.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `g` must hold h w values, `pad` (h + 2) (w + 2), `dw` 9.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn corr3_weight_grad_f32_avx2(
    g: &[f32],
    pad: &[f32],
    h: usize,
    w: usize,
    dw: &mut [f32],
) {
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

/// Buffers of the depthwise helpers: a padded plane.
pub(super) struct DepthwiseScratch<T> {
    pad: Vec<T>,
}

impl<T: Elem> DepthwiseScratch<T> {
    pub(super) fn new(h: usize, w: usize) -> Self {
        DepthwiseScratch {
            pad: vec![T::ZERO; (h + 2) * (w + 2)],
        }
    }
}

/// One sample's depthwise 3x3 convolution (C planes, padding 1): out = bias + w * x.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn depthwise_sample_fwd<T: Elem>(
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
pub(super) fn depthwise_sample_bwd<T: Elem>(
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
