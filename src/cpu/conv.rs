//! Dense 3x3 and 1x1 convolutions: im2col + faer matrix products per sample.

use super::*;

/// im2col of one C x H x W image for a 3x3 kernel with padding 1: (C*9) x (H*W).
#[inline(always)]
pub(super) fn im2col3<T: Elem>(x: &[T], c: usize, h: usize, w: usize, col: &mut [T]) {
    let hw = h * w;
    for ci in 0..c {
        let plane = &x[ci * hw..(ci + 1) * hw];
        for ky in 0..3 {
            // Output rows y0..y1 read input rows y0 + ky - 1 ..: one contiguous block each way
            // (a row of copies of w values each was a libc call per row).
            let (y0, y1) = (1usize.saturating_sub(ky), (h + 1 - ky).min(h));
            for kx in 0..3 {
                let row = &mut col[((ci * 9) + ky * 3 + kx) * hw..][..hw];
                row[..y0 * w].fill(T::ZERO);
                row[y1 * w..].fill(T::ZERO);
                if y1 <= y0 {
                    continue;
                }
                let out = &mut row[y0 * w..y1 * w];
                let src = &plane[(y0 + ky - 1) * w..(y1 + ky - 1) * w];
                let n = out.len();
                // Shifted by one column, then the column that wrapped around is the padding.
                match kx {
                    0 => {
                        out[1..].copy_from_slice(&src[..n - 1]);
                        out.iter_mut().step_by(w).for_each(|v| *v = T::ZERO);
                    }
                    1 => out.copy_from_slice(src),
                    _ => {
                        out[..n - 1].copy_from_slice(&src[1..]);
                        out.iter_mut()
                            .skip(w - 1)
                            .step_by(w)
                            .for_each(|v| *v = T::ZERO);
                    }
                }
            }
        }
    }
}

/// The adjoint of [`im2col3`]: accumulates (C*9) x (H*W) columns into a C x H x W image.
#[inline(always)]
pub(super) fn col2im3<T: Elem>(col: &[T], c: usize, h: usize, w: usize, x: &mut [T]) {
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
/// im2col of src (into `col`) or src itself for a 1x1 kernel; without `bias`, W cols(src) alone
/// (a caller that adds the bias in a later pass of its own).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn conv_sample_fwd<T: Elem>(
    src: &[T],
    w: &[T],
    bias: Option<&[T]>,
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
    if let Some(bias) = bias {
        for (c, row) in out.chunks_mut(hw).enumerate() {
            row.fill(bias[c]);
        }
    }
    gemm(
        out,
        co,
        hw,
        ci * k * k,
        w,
        false,
        cols,
        false,
        bias.is_some(),
    );
}

/// One sample's dense-convolution backward for upstream g (Co x HW): dw (Co x Ci k k) and db
/// (Co) are overwritten; dx (Ci x HW), when given, receives the input gradient. `col` must
/// hold the im2col of src when k = 3 (as `conv_sample_fwd` leaves it) unless `fill_col`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn conv_sample_bwd<T: Elem>(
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
