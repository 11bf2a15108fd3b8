//! 2x2 max-pooling with stride 2.

use crate::cpu::*;
use candle_core::CustomOp1;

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

/// 2x2 max-pooling, on the fast path.
pub fn max_pool2(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(MaxPool2)
}
