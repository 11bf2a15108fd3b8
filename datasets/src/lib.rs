//! # contractive-deq-datasets
//!
//! Image data sets for `contractive-deq`: MNIST / Fashion-MNIST IDX files (raw or gzipped),
//! the CIFAR-10 binary format, and image folders; transforms (normalization, bilinear resize,
//! flips, reflection-padded crops) and seeded, prefetched batching into candle tensors.
//!
//! Readers know nothing of tensors: they return an [`ImageSet`] of bytes. Only the
//! [`batcher`] builds tensors.

// `!(x > 0.0)` is deliberate: it also refuses NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod batcher;
pub mod cifar;
pub mod download;
pub mod error;
pub mod folder;
#[doc(hidden)]
pub mod fuzzing;
pub mod graph;
pub mod holdout;
pub mod idx;
#[doc(hidden)]
pub mod pickle;
pub mod planetoid;
pub mod transforms;

pub use batcher::{shard_rows, Batch, Batcher, BatcherConfig};
pub use error::{DataError, Result};

/// Images stored as bytes, channel-major (N x C x H x W), with labels and class names.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageSet {
    /// Pixels, `len() * channels * height * width` bytes, CHW order per image.
    pub pixels: Vec<u8>,
    /// One label per image, each `< classes.len()`.
    pub labels: Vec<u32>,
    /// Channels per image.
    pub channels: usize,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
    /// Class names, index = label.
    pub classes: Vec<String>,
}

impl ImageSet {
    /// Number of images.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// True when there are no images.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Bytes per image.
    pub fn image_bytes(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// The pixels of image `i`.
    pub fn image(&self, i: usize) -> &[u8] {
        let s = self.image_bytes();
        &self.pixels[i * s..(i + 1) * s]
    }

    /// Number of images per class.
    pub fn label_histogram(&self) -> Vec<usize> {
        let mut h = vec![0; self.classes.len()];
        for &l in &self.labels {
            if let Some(c) = h.get_mut(l as usize) {
                *c += 1;
            }
        }
        h
    }
}

/// A train / test pair.
#[derive(Debug, Clone)]
pub struct Split {
    /// Training images.
    pub train: ImageSet,
    /// Test images.
    pub test: ImageSet,
}

/// Which data set a folder holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// MNIST or Fashion-MNIST IDX files.
    Mnist,
    /// CIFAR-10: the binary batches, or an image folder (train/, test/).
    Cifar10,
}

/// Loads a data set from `dir`, finding its layout: IDX files for MNIST; for CIFAR-10 the
/// binary batches (`dir` or `dir/cifar-10-batches-bin`), or an image folder (`dir` or any
/// single sub-folder holding `train/` and `test/`).
pub fn load(kind: Kind, dir: &std::path::Path) -> Result<Split> {
    match kind {
        Kind::Mnist => idx::load_mnist(dir),
        Kind::Cifar10 => {
            for d in [dir.to_path_buf(), dir.join("cifar-10-batches-bin")] {
                if d.join("data_batch_1.bin").exists() {
                    return cifar::load_cifar10(&d);
                }
            }
            folder::load_split(&folder::find_split_root(dir)?)
        }
    }
}
