//! Entry points of the fuzz targets (`fuzz/`), also run on random and mutated inputs by the
//! test suite: they may refuse any input with an error, never panic.

use std::sync::Arc;

use candle_core::Device;

use crate::{idx, Batcher, BatcherConfig, ImageSet};

/// Parse -> transforms -> batcher: `data` as an IDX image file with labels derived from its
/// bytes; what parses is batched (resized and augmented) for a whole epoch, and every batch
/// of the epoch must arrive (a producer failure is an error item, not a short epoch).
pub fn pipeline(data: &[u8]) {
    let Ok((dims, pixels)) = idx::parse_idx(data, std::path::Path::new("fuzz.idx")) else {
        return;
    };
    let (n, h, w) = match dims[..] {
        [n, h, w] => (n, h, w),
        [n, h] => (n, h, 1),
        _ => return,
    };
    // Keep the work bounded: the parser itself accepts any size the bytes hold.
    if h * w > 64 * 64 || n > 512 {
        return;
    }
    let set = ImageSet {
        labels: (0..n).map(|i| (pixels[i * h * w] % 3) as u32).collect(),
        pixels,
        channels: 1,
        height: h,
        width: w,
        classes: vec!["a".into(), "b".into(), "c".into()],
    };
    let resize = data
        .len()
        .is_multiple_of(2)
        .then_some((1 + data.len() % 9, 1 + data.len() % 7));
    let Ok(b) = Batcher::new(
        Arc::new(set),
        BatcherConfig {
            batch_size: 1 + data.len() % 5,
            shuffle: true,
            seed: data.len() as u64,
            resize,
            mean: vec![0.5],
            std: vec![0.25],
            augment: data.len().is_multiple_of(3),
            crop_pad: data.len() % 4,
            ..Default::default()
        },
    ) else {
        return;
    };
    let mut count = 0;
    for batch in b.epoch(0, 0, &Device::Cpu) {
        if batch.is_err() {
            return;
        }
        count += 1;
    }
    assert_eq!(
        count,
        b.num_batches(),
        "an epoch ended early without an error"
    );
}

/// The Planetoid pickle reader on `data`: the pickle machine, then every reading of its
/// result the loader makes (numpy array, scipy CSR matrix, adjacency dict).
pub fn planetoid_pickle(data: &[u8]) {
    crate::planetoid::fuzz_parts(data);
}
