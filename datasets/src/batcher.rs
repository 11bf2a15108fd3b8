//! Seeded, shuffled batches as candle tensors, prepared on a background thread.
//!
//! The order of epoch `e` and the augmentation of every image are functions of
//! (seed, e, position) only, so a run resumed mid-epoch sees exactly the batches an
//! uninterrupted run would have seen.

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

use candle_core::{Device, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::{DataError, Result};
use crate::transforms;
use crate::ImageSet;

/// How batches are made.
#[derive(Debug, Clone, PartialEq)]
pub struct BatcherConfig {
    /// Images per batch.
    pub batch_size: usize,
    /// Shuffle the order every epoch.
    pub shuffle: bool,
    /// Drop the last batch when it is not full.
    pub drop_last: bool,
    /// The seed of the order and of the augmentation.
    pub seed: u64,
    /// Resize to (height, width) with bilinear interpolation, before augmentation.
    pub resize: Option<(usize, usize)>,
    /// Per-channel mean, on pixels scaled to [0, 1].
    pub mean: Vec<f32>,
    /// Per-channel standard deviation.
    pub std: Vec<f32>,
    /// Random horizontal flip and reflection-padded crop.
    pub augment: bool,
    /// Padding of the random crop.
    pub crop_pad: usize,
    /// Batches prepared ahead on the background thread.
    pub prefetch: usize,
}

impl Default for BatcherConfig {
    fn default() -> Self {
        BatcherConfig {
            batch_size: 128,
            shuffle: true,
            drop_last: false,
            seed: 0,
            resize: None,
            mean: vec![0.0],
            std: vec![1.0],
            augment: false,
            crop_pad: 4,
            prefetch: 2,
        }
    }
}

/// One batch: images [B, C, H, W] f32, labels [B] u32, and the images' indices in the set.
/// From a sharded batcher ([`Batcher::shard`]) it is this shard's rows of the whole batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Normalized images.
    pub images: Tensor,
    /// Labels.
    pub labels: Tensor,
    /// Index of each image in the set.
    pub indices: Vec<usize>,
    /// The first row's position in the whole batch (0 unless sharded).
    pub first_row: usize,
    /// Rows of the whole batch (this batch's own unless sharded).
    pub whole_rows: usize,
}

/// Makes batches of an [`ImageSet`].
#[derive(Debug, Clone)]
pub struct Batcher {
    set: Arc<ImageSet>,
    cfg: BatcherConfig,
    /// (this shard, shards): every batch is then the shard's contiguous rows of the batch.
    shard: (usize, usize),
}

struct RawBatch {
    pixels: Vec<f32>,
    labels: Vec<u32>,
    indices: Vec<usize>,
    first_row: usize,
    whole_rows: usize,
}

/// Rows `lo .. hi` of a batch of `rows` that shard `k` of `shards` takes: contiguous and
/// balanced (sizes differ by at most one), in shard order.
pub fn shard_rows(rows: usize, k: usize, shards: usize) -> (usize, usize) {
    (k * rows / shards, (k + 1) * rows / shards)
}

impl Batcher {
    /// Checks the settings against the set.
    pub fn new(set: Arc<ImageSet>, cfg: BatcherConfig) -> Result<Self> {
        let per_image = set
            .channels
            .checked_mul(set.height)
            .and_then(|v| v.checked_mul(set.width));
        match per_image {
            Some(p) if p > 0 && Some(set.pixels.len()) == p.checked_mul(set.len()) => {}
            _ => {
                return Err(DataError::Config {
                    field: "image set",
                    reason: format!(
                    "{} images of {}x{}x{} do not fit {} pixel bytes (empty sizes are not images)",
                    set.len(),
                    set.channels,
                    set.height,
                    set.width,
                    set.pixels.len()
                ),
                })
            }
        }
        if cfg.batch_size == 0 {
            return Err(DataError::Config {
                field: "batch_size",
                reason: "must be at least 1".into(),
            });
        }
        if cfg.mean.len() != set.channels || cfg.std.len() != set.channels {
            return Err(DataError::Config {
                field: "mean/std",
                reason: format!(
                    "{} and {} values given for images with {} channels",
                    cfg.mean.len(),
                    cfg.std.len(),
                    set.channels
                ),
            });
        }
        if cfg.std.iter().any(|s| !(*s > 0.0)) {
            return Err(DataError::Config {
                field: "std",
                reason: format!("{:?} must be positive", cfg.std),
            });
        }
        if let Some((h, w)) = cfg.resize {
            if h == 0 || w == 0 {
                return Err(DataError::Config {
                    field: "resize",
                    reason: format!("{h}x{w} is empty"),
                });
            }
        }
        Ok(Batcher {
            set,
            cfg,
            shard: (0, 1),
        })
    }

    /// The image set.
    pub fn set(&self) -> &ImageSet {
        &self.set
    }

    /// Output image size (height, width).
    pub fn output_size(&self) -> (usize, usize) {
        self.cfg.resize.unwrap_or((self.set.height, self.set.width))
    }

    /// Images per batch (every batch of an epoch but the last is full).
    pub fn batch_size(&self) -> usize {
        self.cfg.batch_size
    }

    /// Batches per epoch.
    pub fn num_batches(&self) -> usize {
        let (n, b) = (self.set.len(), self.cfg.batch_size);
        if self.cfg.drop_last {
            n / b
        } else {
            n.div_ceil(b)
        }
    }

    /// The order of the images in epoch `epoch`.
    pub fn order(&self, epoch: usize) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..self.set.len()).collect();
        if self.cfg.shuffle {
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.cfg.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            idx.shuffle(&mut rng);
        }
        idx
    }

    /// The batcher of shard `k` of `shards` (data-parallel training): every batch it makes
    /// is that shard's rows of the whole batch ([`shard_rows`]), each image prepared (and
    /// augmented) exactly as the whole batch's, so the shards together are the whole batch.
    /// An error unless `k < shards`, or where a batch would leave a shard without rows.
    pub fn shard(mut self, k: usize, shards: usize) -> Result<Self> {
        if k >= shards {
            return Err(DataError::Config {
                field: "shard",
                reason: format!("shard {k} of {shards} does not exist"),
            });
        }
        let smallest = match self.set.len() % self.cfg.batch_size {
            r if r > 0 && !self.cfg.drop_last => r,
            _ => self.cfg.batch_size.min(self.set.len()),
        };
        if smallest < shards {
            return Err(DataError::Config {
                field: "batch_size",
                reason: format!(
                    "a batch of {smallest} images (of {} images in batches of {}) cannot be shared by {shards} shards: every shard needs a row of every batch",
                    self.set.len(),
                    self.cfg.batch_size
                ),
            });
        }
        self.shard = (k, shards);
        Ok(self)
    }

    fn prepare(&self, epoch: usize, order: &[usize], batch: usize) -> RawBatch {
        let b = self.cfg.batch_size;
        let whole = batch * b..(batch * b + b).min(order.len());
        let (lo, hi) = shard_rows(whole.len(), self.shard.0, self.shard.1);
        // `start`: the position in the epoch of this shard's first image.
        let start = whole.start + lo;
        let indices = order[start..whole.start + hi].to_vec();
        let (c, h, w) = (self.set.channels, self.set.height, self.set.width);
        let (oh, ow) = self.output_size();
        let per = c * oh * ow;
        let mut pixels = vec![0.0f32; indices.len() * per];
        pixels
            .par_chunks_mut(per)
            .zip(indices.par_iter().enumerate())
            .for_each(|(out, (pos, &i))| {
                let mut img: Vec<f32> = self
                    .set
                    .image(i)
                    .iter()
                    .map(|&p| p as f32 / 255.0)
                    .collect();
                if (oh, ow) != (h, w) {
                    img = transforms::resize_bilinear(&img, c, h, w, oh, ow);
                }
                if self.cfg.augment {
                    let key = (self.cfg.seed.wrapping_add(1)).wrapping_mul(0xA076_1D64_78BD_642F)
                        ^ ((epoch as u64) << 40)
                        ^ (start + pos) as u64;
                    let mut rng = ChaCha8Rng::seed_from_u64(key);
                    transforms::augment(&mut img, c, oh, ow, self.cfg.crop_pad, &mut rng);
                }
                transforms::normalize(&mut img, &self.cfg.mean, &self.cfg.std);
                out.copy_from_slice(&img);
            });
        let labels = indices.iter().map(|&i| self.set.labels[i]).collect();
        RawBatch {
            pixels,
            labels,
            indices,
            first_row: lo,
            whole_rows: whole.len(),
        }
    }

    fn to_batch(&self, raw: RawBatch, device: &Device) -> Result<Batch> {
        let (oh, ow) = self.output_size();
        let n = raw.indices.len();
        Ok(Batch {
            images: Tensor::from_vec(raw.pixels, (n, self.set.channels, oh, ow), device)?,
            labels: Tensor::from_vec(raw.labels, n, device)?,
            indices: raw.indices,
            first_row: raw.first_row,
            whole_rows: raw.whole_rows,
        })
    }

    /// Batch `index` of epoch `epoch`, prepared on this thread.
    pub fn batch(&self, epoch: usize, index: usize, device: &Device) -> Result<Batch> {
        let order = self.order(epoch);
        if index >= self.num_batches() {
            return Err(DataError::Config {
                field: "batch index",
                reason: format!("{index} >= {} batches per epoch", self.num_batches()),
            });
        }
        self.to_batch(self.prepare(epoch, &order, index), device)
    }

    /// A batch of the given images (at most `batch_size` of them), without augmentation
    /// randomness beyond that of epoch 0.
    pub fn batch_of(&self, indices: &[usize], device: &Device) -> Result<Batch> {
        if let Some(&bad) = indices.iter().find(|&&i| i >= self.set.len()) {
            return Err(DataError::Config {
                field: "image index",
                reason: format!("{bad} >= {} images", self.set.len()),
            });
        }
        let whole = Batcher {
            shard: (0, 1),
            ..self.clone()
        };
        whole.to_batch(whole.prepare(0, indices, 0), device)
    }

    /// The batches of epoch `epoch` from batch `start` on, prepared ahead on a background thread.
    pub fn epoch(&self, epoch: usize, start: usize, device: &Device) -> EpochIter {
        let (tx, rx) = sync_channel(self.cfg.prefetch.max(1));
        let me = self.clone();
        let total = self.num_batches();
        let handle = std::thread::spawn(move || {
            let order = me.order(epoch);
            for i in start..total {
                if tx.send(me.prepare(epoch, &order, i)).is_err() {
                    break; // the consumer is gone
                }
            }
        });
        EpochIter {
            rx,
            batcher: self.clone(),
            device: device.clone(),
            handle: Some(handle),
            expected: total.saturating_sub(start),
            received: 0,
        }
    }
}

/// Iterator over prefetched batches.
pub struct EpochIter {
    rx: Receiver<RawBatch>,
    batcher: Batcher,
    device: Device,
    /// The producer, joined when the channel closes, so that its panic becomes an error.
    handle: Option<std::thread::JoinHandle<()>>,
    expected: usize,
    received: usize,
}

impl Iterator for EpochIter {
    type Item = Result<Batch>;
    fn next(&mut self) -> Option<Self::Item> {
        match self.rx.recv() {
            Ok(raw) => {
                self.received += 1;
                Some(self.batcher.to_batch(raw, &self.device))
            }
            Err(_) => {
                // The channel closed: the end of the epoch only if every batch came.
                // None when the error was reported already.
                let joined = self.handle.take().map(|h| h.join())?;
                if self.received == self.expected {
                    return None;
                }
                let reason = match joined {
                    Err(panic) => panic
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_else(|| "the thread panicked".into()),
                    _ => "the thread stopped early".into(),
                };
                Some(Err(DataError::Producer {
                    received: self.received,
                    expected: self.expected,
                    reason,
                }))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(pixels: usize) -> Arc<ImageSet> {
        Arc::new(ImageSet {
            pixels: vec![0; pixels],
            labels: vec![0; 8],
            channels: 1,
            height: 2,
            width: 2,
            classes: vec!["a".into()],
        })
    }

    fn cfg() -> BatcherConfig {
        BatcherConfig {
            batch_size: 2,
            mean: vec![0.0],
            std: vec![1.0],
            ..Default::default()
        }
    }

    #[test]
    fn shards_of_every_batch_are_the_whole_batch_with_its_augmentation() {
        // 11 images of 4x4 with distinct pixels in batches of 5: the last batch holds one.
        let (n, hw) = (11, 16);
        let pixels: Vec<u8> = (0..n * hw).map(|i| (i * 7 % 251) as u8).collect();
        let set = Arc::new(ImageSet {
            pixels,
            labels: (0..n as u32).collect(),
            channels: 1,
            height: 4,
            width: 4,
            classes: vec!["a".into()],
        });
        let cfg = BatcherConfig {
            batch_size: 5,
            augment: true,
            crop_pad: 1,
            seed: 3,
            ..cfg()
        };
        let whole = Batcher::new(set.clone(), cfg.clone()).unwrap();
        // The last batch holds one image: two shards cannot share it.
        let err = whole.clone().shard(0, 2).unwrap_err().to_string();
        assert!(err.contains("a batch of 1 images"), "{err}");
        let cfg = BatcherConfig {
            drop_last: true,
            ..cfg
        };
        let whole = Batcher::new(set, cfg).unwrap();
        let shards: Vec<Batcher> = (0..3).map(|k| whole.clone().shard(k, 3).unwrap()).collect();
        for epoch in 0..2 {
            for (i, b) in whole.epoch(epoch, 0, &Device::Cpu).enumerate() {
                let b = b.unwrap();
                let parts: Vec<Batch> = shards
                    .iter()
                    .map(|s| s.batch(epoch, i, &Device::Cpu).unwrap())
                    .collect();
                let rows: Vec<usize> = parts.iter().map(|p| p.indices.len()).collect();
                assert_eq!(rows, [1, 2, 2]);
                let firsts: Vec<usize> = parts.iter().map(|p| p.first_row).collect();
                assert_eq!(firsts, [0, 1, 3]);
                assert!(parts.iter().all(|p| p.whole_rows == 5) && b.whole_rows == 5);
                let images: Vec<Tensor> = parts.iter().map(|p| p.images.clone()).collect();
                let images = Tensor::cat(&images, 0).unwrap();
                let diff = (images - &b.images).unwrap().abs().unwrap();
                assert_eq!(diff.max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
                let indices: Vec<usize> = parts.iter().flat_map(|p| p.indices.clone()).collect();
                assert_eq!(indices, b.indices);
            }
        }
        assert!(whole.clone().shard(3, 3).is_err());
    }

    #[test]
    fn a_panic_in_the_producer_is_an_error_not_the_end_of_the_epoch() {
        // Built around `new`'s check: 8 images of 4 pixels with only 20 bytes.
        let b = Batcher {
            set: set(20),
            cfg: cfg(),
            shard: (0, 1),
        };
        let items: Vec<_> = b.epoch(0, 0, &Device::Cpu).collect();
        let errors: Vec<String> = items
            .iter()
            .filter_map(|r| r.as_ref().err().map(|e| e.to_string()))
            .collect();
        assert_eq!(errors.len(), 1, "{errors:?}");
        assert!(errors[0].contains("of 4 batches"), "{}", errors[0]);
        // A consistent set gives every batch and then ends.
        let b = Batcher::new(set(32), cfg()).unwrap();
        let items: Vec<_> = b.epoch(0, 1, &Device::Cpu).collect();
        assert_eq!(items.len(), 3);
        assert!(items.iter().all(|r| r.is_ok()));
        // And `new` refuses the inconsistent or empty set.
        assert!(Batcher::new(set(20), cfg()).is_err());
        let empty = Arc::new(ImageSet {
            height: 0,
            pixels: vec![],
            ..(*set(0)).clone()
        });
        assert!(Batcher::new(empty, cfg()).is_err());
    }
}
