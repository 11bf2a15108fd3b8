//! The mask: element i is dropped when a hash of (seed, i) falls below p.

/// The mask of rate `p` and seed `seed`: y = x m, dL/dx = m dL/dy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeededDropout {
    /// The rate, in [0, 1).
    pub p: f32,
    /// The seed of the mask.
    pub seed: u64,
    /// The index of the tensor's first element in the mask: 0, unless the tensor is a shard
    /// of a batch split over replicas (rows from `r` on: `r` times the row length), so that
    /// each shard draws the mask one process draws for those rows.
    pub offset: u64,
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
        let i = i as u64 + self.offset;
        let h = lowbias32(i as u32 ^ self.key((i >> 32) as u32));
        let keep = (h >= self.threshold()) as u8 as f32;
        keep / (1.0 - self.p)
    }

    /// The key of the elements whose index has `high` as its top 32 bits.
    pub(crate) fn key(&self, high: u32) -> u32 {
        (splitmix64(splitmix64(self.seed) ^ high as u64) >> 32) as u32
    }

    /// An element is kept when its hash is at least this (p 2^32, p < 1).
    pub(crate) fn threshold(&self) -> u32 {
        (self.p as f64 * 4294967296.0) as u32
    }
}

/// Wellons' `lowbias32`: a bijective 32-bit mix (every output bit depends on every input bit).
#[inline(always)]
pub(crate) fn lowbias32(mut x: u32) -> u32 {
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
