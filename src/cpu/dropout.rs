//! Seeded dropout on the host: the mask of [`SeededDropout`] computed in runs, applied in
//! parallel; the candle op whose backward recomputes it.

use candle_core::{CpuStorage, Layout, Shape, Tensor};

use crate::cpu::{multiversion, Elem};
use crate::layers::dropout::mask::{lowbias32, SeededDropout};

/// The dropout of `xs` (contiguous, f32 or f64) as one candle op.
pub(crate) fn apply_op(xs: &Tensor, d: SeededDropout) -> candle_core::Result<Tensor> {
    xs.contiguous()?.apply_op1(DropoutOp(d))
}

/// The op: y = x m, dL/dx = m dL/dy.
#[derive(Debug, Clone, Copy)]
struct DropoutOp(SeededDropout);

/// The mask's values at elements `start .. start + out.len()` (after `d.offset`), exactly [`Self::factor`]'s
/// (converted to T), with the key, the threshold and the scale computed once and no
/// division per element.
pub(crate) fn factors<T: Elem>(d: &SeededDropout, start: usize, out: &mut [T]) {
    let scale = T::from_f64((1.0f32 / (1.0 - d.p)) as f64);
    let (mut i, mut rest) = (start as u64 + d.offset, out);
    while !rest.is_empty() {
        // The run of indices with the same top 32 bits (the whole slice, in practice).
        let room = (1u64 << 32) - (i & 0xFFFF_FFFF);
        let n = rest.len().min(room.min(usize::MAX as u64) as usize);
        let (run, tail) = rest.split_at_mut(n);
        let key = d.key((i >> 32) as u32);
        mask_run(i as u32, key, d.threshold(), scale, run);
        (i, rest) = (i + n as u64, tail);
    }
}

/// x m, in parallel over chunks of the elements.
fn apply<T: Elem>(d: &SeededDropout, x: &[T]) -> Vec<T> {
    use rayon::prelude::*;
    const CHUNK: usize = 16384;
    let mut out = vec![T::ZERO; x.len()];
    out.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .enumerate()
        .for_each(|(c, (o, x))| {
            factors(d, c * CHUNK, o);
            for (o, v) in o.iter_mut().zip(x) {
                *o *= *v;
            }
        });
    out
}

impl candle_core::CustomOp1 for DropoutOp {
    fn name(&self) -> &'static str {
        "seeded-dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (a, b) = l
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("dropout: input must be contiguous".into()))?;
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(apply(&self.0, &v[a..b])),
            CpuStorage::F64(v) => CpuStorage::F64(apply(&self.0, &v[a..b])),
            _ => candle_core::bail!("dropout: f32 or f64 expected"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(g.contiguous()?.apply_op1(*self)?))
    }
}

multiversion! {
    /// out[j] = scale when lowbias32((first + j) xor key) >= threshold, else 0.
    fn mask_run<T>(first: u32, key: u32, threshold: u32, scale: T, out: &mut [T]) {
        for (j, o) in out.iter_mut().enumerate() {
            let h = lowbias32(first.wrapping_add(j as u32) ^ key);
            *o = if h >= threshold { scale } else { T::ZERO };
        }
    }
}
