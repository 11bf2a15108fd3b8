//! Inverted dropout with a counter-based mask: element i of a tensor is dropped when a hash
//! of (seed, i) falls below p, so that a training run is a function of its seed alone
//! (candle's CPU RNG cannot be seeded) and the mask never needs to be stored: the backward,
//! and the fused feature layer ([`crate::cpu::feature_layer`]), recompute it.
//!
//! The hash is 32-bit arithmetic on purpose: a key per seed (and per 2^32 elements) from
//! SplitMix64, then per element Wellons' `lowbias32` of (i mod 2^32) xor key, which vectorizes
//! with one multiply instruction per step (a 64-bit hash per element, emulated with three
//! 32-bit multiplies a step, made the mask cost more than the feature layer's product).

use candle_core::{CpuStorage, Layout, Shape, Tensor};

use crate::cpu::Elem;

/// The dropout of `xs` (any shape; the mask is over its elements in row-major order) with
/// rate `p` and the mask of `seed`. On the CPU one custom op applies it (and recomputes the
/// mask in the backward); elsewhere the mask is built on the host and multiplied.
///
/// ```
/// use candle_core::{Device, Tensor};
/// use contractive_deq::layers::dropout::seeded_dropout;
///
/// let x = Tensor::ones((4, 256), candle_core::DType::F32, &Device::Cpu)?;
/// let a = seeded_dropout(&x, 0.3, 7)?;
/// // The same seed, the same mask; kept elements are scaled by 1 / (1 - p).
/// assert_eq!(a.to_vec2::<f32>()?, seeded_dropout(&x, 0.3, 7)?.to_vec2::<f32>()?);
/// let kept = a.flatten_all()?.to_vec1::<f32>()?;
/// assert!(kept.iter().all(|v| *v == 0.0 || (*v - 1.0 / 0.7).abs() < 1e-6));
/// # Ok::<(), candle_core::Error>(())
/// ```
pub fn seeded_dropout(xs: &Tensor, p: f32, seed: u64) -> candle_core::Result<Tensor> {
    seeded_dropout_on(xs, p, seed, crate::backend::Backend::Auto)
}

/// [`seeded_dropout`] on `backend` (the CPU op or a mask tensor: the same values).
pub(crate) fn seeded_dropout_on(
    xs: &Tensor,
    p: f32,
    seed: u64,
    backend: crate::backend::Backend,
) -> candle_core::Result<Tensor> {
    let op = SeededDropout { p, seed };
    op.check()?;
    if p == 0.0 {
        return Ok(xs.clone());
    }
    if backend.cpu_kernels(xs) {
        return xs.contiguous()?.apply_op1(op);
    }
    let mask: Vec<f32> = (0..xs.elem_count()).map(|i| op.factor(i)).collect();
    let mask = Tensor::from_vec(mask, xs.shape(), &candle_core::Device::Cpu)?
        .to_dtype(xs.dtype())?
        .to_device(xs.device())?;
    xs * mask
}

/// The mask of rate `p` and seed `seed`: y = x m, dL/dx = m dL/dy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeededDropout {
    /// The rate, in [0, 1).
    pub p: f32,
    /// The seed of the mask.
    pub seed: u64,
}

impl SeededDropout {
    /// An error unless p is in [0, 1).
    pub(crate) fn check(&self) -> candle_core::Result<()> {
        if !(0.0..1.0).contains(&self.p) {
            candle_core::bail!("dropout: the rate p = {} is outside [0, 1)", self.p)
        }
        Ok(())
    }

    /// The mask's value at element i: 0 or 1 / (1 - p).
    pub fn factor(&self, i: usize) -> f32 {
        let h = lowbias32(i as u32 ^ self.key((i as u64 >> 32) as u32));
        let keep = (h >= self.threshold()) as u8 as f32;
        keep / (1.0 - self.p)
    }

    /// The key of the elements whose index has `high` as its top 32 bits.
    fn key(&self, high: u32) -> u32 {
        (splitmix64(splitmix64(self.seed) ^ high as u64) >> 32) as u32
    }

    /// An element is kept when its hash is at least this (p 2^32, p < 1).
    fn threshold(&self) -> u32 {
        (self.p as f64 * 4294967296.0) as u32
    }

    /// The mask's values at elements `start .. start + out.len()`, exactly [`Self::factor`]'s
    /// (converted to T), with the key, the threshold and the scale computed once and no
    /// division per element.
    pub(crate) fn factors<T: Elem>(&self, start: usize, out: &mut [T]) {
        let scale = T::from_f64((1.0f32 / (1.0 - self.p)) as f64);
        let (mut i, mut rest) = (start as u64, out);
        while !rest.is_empty() {
            // The run of indices with the same top 32 bits (the whole slice, in practice).
            let room = (1u64 << 32) - (i & 0xFFFF_FFFF);
            let n = rest.len().min(room.min(usize::MAX as u64) as usize);
            let (run, tail) = rest.split_at_mut(n);
            let key = self.key((i >> 32) as u32);
            mask_run(i as u32, key, self.threshold(), scale, run);
            (i, rest) = (i + n as u64, tail);
        }
    }

    /// x m, in parallel over chunks of the elements.
    fn apply<T: Elem>(&self, x: &[T]) -> Vec<T> {
        use rayon::prelude::*;
        const CHUNK: usize = 16384;
        let mut out = vec![T::ZERO; x.len()];
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .enumerate()
            .for_each(|(c, (o, x))| {
                self.factors(c * CHUNK, o);
                for (o, v) in o.iter_mut().zip(x) {
                    *o *= *v;
                }
            });
        out
    }
}

impl candle_core::CustomOp1 for SeededDropout {
    fn name(&self) -> &'static str {
        "seeded-dropout"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (a, b) = l
            .contiguous_offsets()
            .ok_or_else(|| candle_core::Error::Msg("dropout: input must be contiguous".into()))?;
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(self.apply(&v[a..b])),
            CpuStorage::F64(v) => CpuStorage::F64(self.apply(&v[a..b])),
            _ => candle_core::bail!("dropout: f32 or f64 expected"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(g.contiguous()?.apply_op1(*self)?))
    }
}

crate::cpu::multiversion! {
    /// out[j] = scale when lowbias32((first + j) xor key) >= threshold, else 0.
    fn mask_run<T>(first: u32, key: u32, threshold: u32, scale: T, out: &mut [T]) {
        for (j, o) in out.iter_mut().enumerate() {
            let h = lowbias32(first.wrapping_add(j as u32) ^ key);
            *o = if h >= threshold { scale } else { T::ZERO };
        }
    }
}

/// Wellons' `lowbias32`: a bijective 32-bit mix (every output bit depends on every input bit).
#[inline(always)]
fn lowbias32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^ (x >> 16)
}

/// The SplitMix64 finalizer: a bijective 64-bit mix.
fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::{seeded_dropout, SeededDropout};
    use candle_core::{Device, Tensor};

    #[test]
    fn dropout_drops_p_of_the_elements_and_is_a_function_of_its_seed() {
        let x = Tensor::ones((128, 1024), candle_core::DType::F32, &Device::Cpu).unwrap();
        let a = seeded_dropout(&x, 0.3, 5).unwrap().flatten_all().unwrap();
        let a: Vec<f32> = a.to_vec1().unwrap();
        let dropped = a.iter().filter(|v| **v == 0.0).count() as f64 / a.len() as f64;
        // 131,072 Bernoulli(0.3) draws: the standard deviation of the share is 0.0013.
        assert!((dropped - 0.3).abs() < 0.006, "dropped {dropped}");
        assert!(a.iter().all(|v| *v == 0.0 || (*v - 1.0 / 0.7).abs() < 1e-6));
        let again: Vec<f32> = seeded_dropout(&x, 0.3, 5)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(a, again);
        // The host mask (the path of other devices) is the same mask.
        let op = SeededDropout { p: 0.3, seed: 5 };
        let host: Vec<f32> = (0..a.len()).map(|i| op.factor(i)).collect();
        assert_eq!(a, host);
        // The backward multiplies by the same mask.
        let v = candle_core::Var::from_tensor(&x).unwrap();
        let g = seeded_dropout(v.as_tensor(), 0.3, 5)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let gx: Vec<f32> = g
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(gx, a);
        let other: Vec<f32> = seeded_dropout(&x, 0.3, 6)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let same = a.iter().zip(&other).filter(|(p, q)| p == q).count() as f64 / a.len() as f64;
        // Independent masks agree on 0.3^2 + 0.7^2 = 58% of the elements.
        assert!(
            (same - 0.58).abs() < 0.01,
            "masks of seeds 5 and 6 agree on {same}"
        );
    }

    #[test]
    fn rates_outside_0_1_are_errors() {
        let x = Tensor::ones(4, candle_core::DType::F32, &Device::Cpu).unwrap();
        for p in [1.0, 1.5, -0.1, f32::NAN] {
            let e = seeded_dropout(&x, p, 1).unwrap_err().to_string();
            assert!(e.contains("outside [0, 1)"), "{p}: {e}");
        }
    }

    #[test]
    fn factors_are_the_mask_of_factor_also_across_2_pow_32_elements() {
        let op = SeededDropout { p: 0.3, seed: 9 };
        for start in [0usize, 1000, (1 << 32) - 700] {
            let mut f32s = vec![0f32; 1500];
            let mut f64s = vec![0f64; 1500];
            op.factors(start, &mut f32s);
            op.factors(start, &mut f64s);
            for (j, (a, b)) in f32s.iter().zip(&f64s).enumerate() {
                let want = op.factor(start + j);
                assert_eq!(*a, want, "element {}", start + j);
                assert_eq!(*b, want as f64, "element {}", start + j);
            }
        }
        // The next 2^32 elements get a mask of their own, not the first one again.
        let (mut a, mut b) = (vec![0f32; 4096], vec![0f32; 4096]);
        op.factors(0, &mut a);
        op.factors(1 << 32, &mut b);
        let same = a.iter().zip(&b).filter(|(p, q)| p == q).count() as f64 / 4096.0;
        assert!((same - 0.58).abs() < 0.04, "agree on {same}");
        // Neighbours are independent: both kept for 0.49 of the pairs.
        let both = a.windows(2).filter(|w| w[0] > 0.0 && w[1] > 0.0).count() as f64 / 4095.0;
        assert!((both - 0.49).abs() < 0.04, "neighbours both kept: {both}");
    }
}
