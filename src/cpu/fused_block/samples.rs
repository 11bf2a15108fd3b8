//! The block's per-sample kernels (compiled for AVX-512, AVX2 + FMA and portably, by
//! `multiversion!`): Gram statistics, convolution, pooling, batch-norm sums, the backward.

use super::*;

multiversion! {
    /// Adds one sample's Gram statistics of its convolution columns to `part` = [G (K x K),
    /// m (K)] (f64); `col` (K x HW) and `gs` (K x K) are scratch.
    pub(in crate::cpu) fn gram_sample<T>(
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
    pub(in crate::cpu) fn sparse_grad_sample<T>(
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
    pub(in crate::cpu) fn conv_sample<T>(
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
    pub(in crate::cpu) fn pool_sample<T>(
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
    pub(in crate::cpu) fn bn_sums_sample<T>(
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
    pub(in crate::cpu) fn sample_bwd<T>(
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
