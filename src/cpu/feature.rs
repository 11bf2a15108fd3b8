//! The trunk's feature layer, dropout -> linear -> ReLU, as one CPU op with a hand-written
//! backward: u = relu((m h) W^T + b) for the flattened trunk output h [B, F], the dropout
//! mask m of [`SeededDropout`] (recomputed in the backward, never stored), W [H, F] and
//! b `[H]`. On candle's ops the same layer is a dropout op, a product with a transposed
//! weight, a broadcast bias and a ReLU, each a graph node with its own backward and
//! gradient buffers. The batch's rows are split between threads; the weight's gradient is
//! summed from per-thread parts in a fixed order.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{by_dtype, gemm, reduce_chunks, run_len, slice, with_slices, Elem};
use crate::layers::dropout::mask::SeededDropout;

/// The op on (h [B, F], W [H, F], b `[H]`); `dropout` None applies no mask (evaluation).
#[derive(Debug, Clone, Copy)]
pub(crate) struct FeatureLayer {
    pub dropout: Option<SeededDropout>,
}

/// u = relu((m h) W^T + b) as one CPU op, f32 or f64: h [B, F], W [H, F] (candle-nn's
/// `Linear` layout), b `[H]`, m the mask of `dropout` (none in evaluation), the same mask as
/// [`crate::layers::dropout::seeded_dropout`] gives for h. Gradients for all three inputs
/// (checked against candle's ops on the same mask in `kernel_tests.rs`).
pub fn feature_layer(
    h: &Tensor,
    w: &Tensor,
    b: &Tensor,
    dropout: Option<SeededDropout>,
) -> candle_core::Result<Tensor> {
    if let Some(d) = dropout {
        d.check()?;
    }
    h.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, FeatureLayer { dropout })
}

impl FeatureLayer {
    /// (B, F, H) when the inputs' shapes fit each other.
    fn dims(&self, l1: &[usize], l2: &[usize], l3: &[usize]) -> candle_core::Result<Dims> {
        match (l1, l2, l3) {
            (&[b, f], &[h, f2], &[h2]) if f == f2 && h == h2 && f > 0 && h > 0 => {
                Ok(Dims { b, f, h })
            }
            _ => candle_core::bail!(
                "feature layer: input {l1:?}, weight {l2:?} and bias {l3:?} do not fit \
                 ([B, F], [H, F], [H], F and H at least 1)"
            ),
        }
    }

    /// Rows `r0 .. r0 + m` of x (F values each) with the dropout mask applied, in `buf`,
    /// and the mask's factors in `fac`; without dropout the rows themselves (`fac` empty).
    fn masked_rows<'a, T: Elem>(
        &self,
        x: &'a [T],
        (r0, m, f): (usize, usize, usize),
        buf: &'a mut Vec<T>,
        fac: &mut Vec<T>,
    ) -> &'a [T] {
        let rows = &x[r0 * f..(r0 + m) * f];
        match self.dropout {
            Some(d) => {
                fac.resize(m * f, T::ZERO);
                crate::cpu::dropout::factors(&d, r0 * f, fac);
                buf.clear();
                buf.extend(rows.iter().zip(fac.iter()).map(|(v, k)| *v * *k));
                buf
            }
            None => rows,
        }
    }

    fn fwd<T: Elem>(&self, x: &[T], w: &[T], bias: &[T], d: Dims) -> Vec<T> {
        let Dims { b, f, h } = d;
        let run = run_len(b);
        let mut out = vec![T::ZERO; b * h];
        out.par_chunks_mut(run * h)
            .enumerate()
            .for_each(|(t, out)| {
                let m = out.len() / h;
                let (mut buf, mut fac) = (Vec::new(), Vec::new());
                let xm = self.masked_rows(x, (t * run, m, f), &mut buf, &mut fac);
                for row in out.chunks_mut(h) {
                    row.copy_from_slice(bias);
                }
                gemm(out, m, h, f, xm, false, w, true, true);
                for v in out.iter_mut() {
                    if !(*v > T::ZERO) {
                        *v = T::ZERO;
                    }
                }
            });
        out
    }

    /// (dh, dW, db) for the output y and its upstream gradient g.
    fn bwd<T: Elem>(&self, x: &[T], w: &[T], y: &[T], g: &[T], d: Dims) -> [Vec<T>; 3] {
        let Dims { b, f, h } = d;
        let run = run_len(b);
        let part = h * f + h;
        let mut dx = vec![T::ZERO; b * f];
        let mut partial = vec![T::ZERO; b.div_ceil(run) * part];
        dx.par_chunks_mut(run * f)
            .zip(partial.par_chunks_mut(part))
            .enumerate()
            .for_each(|(t, (dx, dp))| {
                let (r0, m) = (t * run, dx.len() / f);
                // Through the ReLU: the output is positive exactly where it passed.
                let gz: Vec<T> = g[r0 * h..(r0 + m) * h]
                    .iter()
                    .zip(&y[r0 * h..(r0 + m) * h])
                    .map(|(g, y)| if *y > T::ZERO { *g } else { T::ZERO })
                    .collect();
                let (mut buf, mut fac) = (Vec::new(), Vec::new());
                let xm = self.masked_rows(x, (r0, m, f), &mut buf, &mut fac);
                let (dw, db) = dp.split_at_mut(h * f);
                // dW += gz^T (m h), db += the column sums of gz, dh = m (gz W).
                gemm(dw, h, f, m, &gz, true, xm, false, false);
                for row in gz.chunks(h) {
                    for (s, v) in db.iter_mut().zip(row) {
                        *s += *v;
                    }
                }
                gemm(dx, m, f, h, &gz, false, w, false, false);
                for (v, m) in dx.iter_mut().zip(&fac) {
                    *v *= *m;
                }
            });
        let total = reduce_chunks(&partial, part);
        let (dw, db) = total.split_at(h * f);
        [dx, dw.to_vec(), db.to_vec()]
    }
}

/// The sizes: batch B, input features F, outputs H.
#[derive(Debug, Clone, Copy)]
struct Dims {
    b: usize,
    f: usize,
    h: usize,
}

impl CustomOp3 for FeatureLayer {
    fn name(&self) -> &'static str {
        "fused-dropout-linear-relu"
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
        let d = self.dims(l1.dims(), l2.dims(), l3.dims())?;
        let out = by_dtype!(s1.dtype(), "feature layer", T => T::to_cpu_storage_owned(
            self.fwd::<T>(slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?, d)
        ));
        Ok((out, Shape::from((d.b, d.h))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims(x.dims(), w.dims(), bias.dims())?;
        let (dx, dw, db) = by_dtype!(x.dtype(), "feature layer", T => {
            let [dx, dw, db] = with_slices::<T, _>(&[x, w, res, g], |s| {
                crate::profile::time(crate::profile::Span::TrunkBackward, || {
                    self.bwd::<T>(s[0], s[1], s[2], s[3], d)
                })
            })?;
            (
                Tensor::from_vec(dx, x.dims(), x.device())?,
                Tensor::from_vec(dw, w.dims(), w.device())?,
                Tensor::from_vec(db, bias.dims(), bias.device())?,
            )
        });
        Ok((Some(dx), Some(dw), Some(db)))
    }
}
