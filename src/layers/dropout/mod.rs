//! Inverted dropout with a counter-based mask: element i of a tensor is dropped when a hash
//! of (seed, i) falls below p, so that a training run is a function of its seed alone
//! (candle's CPU RNG cannot be seeded) and the mask never needs to be stored: the backward,
//! and the fused feature layer (the CPU feature layer), recompute it.
//!
//! The hash is 32-bit arithmetic on purpose: a key per seed (and per 2^32 elements) from
//! SplitMix64, then per element Wellons' `lowbias32` of (i mod 2^32) xor key, which vectorizes
//! with one multiply instruction per step (a 64-bit hash per element, emulated with three
//! 32-bit multiplies a step, made the mask cost more than the feature layer's product).

use candle_core::Tensor;

pub(crate) mod mask;

pub use mask::SeededDropout;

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
    let mask = SeededDropout { p, seed, offset: 0 };
    seeded_dropout_on(xs, mask, crate::backend::Backend::default())
}

/// The dropout `op` of `xs` on `backend` (the CPU op or a mask tensor: the same values).
pub(crate) fn seeded_dropout_on(
    xs: &Tensor,
    op: SeededDropout,
    backend: crate::backend::Backend,
) -> candle_core::Result<Tensor> {
    op.check()?;
    if op.p == 0.0 {
        return Ok(xs.clone());
    }
    if backend.cpu_kernels(xs) {
        return crate::cpu::dropout::apply_op(xs, op);
    }
    let mask: Vec<f32> = (0..xs.elem_count()).map(|i| op.factor(i)).collect();
    let mask = Tensor::from_vec(mask, xs.shape(), &candle_core::Device::Cpu)?
        .to_dtype(xs.dtype())?
        .to_device(xs.device())?;
    xs * mask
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
        let op = SeededDropout {
            p: 0.3,
            seed: 5,
            offset: 0,
        };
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
        let op = SeededDropout {
            p: 0.3,
            seed: 9,
            offset: 0,
        };
        for start in [0usize, 1000, (1 << 32) - 700] {
            let mut f32s = vec![0f32; 1500];
            let mut f64s = vec![0f64; 1500];
            crate::cpu::dropout::factors(&op, start, &mut f32s);
            crate::cpu::dropout::factors(&op, start, &mut f64s);
            for (j, (a, b)) in f32s.iter().zip(&f64s).enumerate() {
                let want = op.factor(start + j);
                assert_eq!(*a, want, "element {}", start + j);
                assert_eq!(*b, want as f64, "element {}", start + j);
            }
        }
        // The next 2^32 elements get a mask of their own, not the first one again.
        let (mut a, mut b) = (vec![0f32; 4096], vec![0f32; 4096]);
        crate::cpu::dropout::factors(&op, 0, &mut a);
        crate::cpu::dropout::factors(&op, 1 << 32, &mut b);
        let same = a.iter().zip(&b).filter(|(p, q)| p == q).count() as f64 / 4096.0;
        assert!((same - 0.58).abs() < 0.04, "agree on {same}");
        // Neighbours are independent: both kept for 0.49 of the pairs.
        let both = a.windows(2).filter(|w| w[0] > 0.0 && w[1] > 0.0).count() as f64 / 4095.0;
        assert!((both - 0.49).abs() < 0.04, "neighbours both kept: {both}");
    }
}
