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
