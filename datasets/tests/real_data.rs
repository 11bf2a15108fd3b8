//! The real data sets of `../shared/data`: counts, label histograms, pixel statistics.

mod common;

use common::*;

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use candle_core::Device;
use contractive_deq_datasets::{download, folder, idx, Batcher, BatcherConfig, Kind};

/// The CIFAR-10 JPEG tar, unpacked once into target/.
fn cifar_root() -> &'static PathBuf {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let dest =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/test-data/cifar10-jpeg");
        if !dest.join("cifar10-jpeg/train").is_dir() {
            download::unpack_tar_gz(&shared().join("cifar10/cifar10-jpeg.tar.gz"), &dest).unwrap();
        }
        dest
    })
}

#[test]
fn mnist_counts_histogram_and_pixels() {
    if !have_full_data("mnist_counts_histogram_and_pixels") {
        return;
    }
    let t = std::time::Instant::now();
    let split = idx::load_mnist(&shared().join("mnist")).unwrap();
    eprintln!(
        "MNIST loaded from .gz in {:.3} s",
        t.elapsed().as_secs_f64()
    );
    assert_eq!((split.train.len(), split.test.len()), (60000, 10000));
    assert_eq!(
        (split.train.height, split.train.width, split.train.channels),
        (28, 28, 1)
    );
    // The well-known class counts of MNIST.
    assert_eq!(
        split.train.label_histogram(),
        vec![5923, 6742, 5958, 6131, 5842, 5421, 5918, 6265, 5851, 5949]
    );
    assert_eq!(
        split.test.label_histogram(),
        vec![980, 1135, 1032, 1010, 982, 892, 958, 1028, 974, 1009]
    );
    // Mean pixel of the training set is 0.1307 (the normalization constant everyone uses).
    let mean = split.train.pixels.iter().map(|&p| p as f64).sum::<f64>()
        / split.train.pixels.len() as f64
        / 255.0;
    assert!((mean - 0.1307).abs() < 5e-4, "{mean}");
    assert_eq!(split.train.labels[..5], [5, 0, 4, 1, 9]);
}

#[test]
fn cifar10_image_folder_counts_and_statistics() {
    if !have_full_data("cifar10_image_folder_counts_and_statistics") {
        return;
    }
    let t = std::time::Instant::now();
    let split = contractive_deq_datasets::load(Kind::Cifar10, cifar_root()).unwrap();
    eprintln!(
        "CIFAR-10 JPEGs decoded in {:.2} s",
        t.elapsed().as_secs_f64()
    );
    assert_eq!((split.train.len(), split.test.len()), (50000, 10000));
    assert_eq!(
        (split.train.channels, split.train.height, split.train.width),
        (3, 32, 32)
    );
    assert_eq!(split.train.label_histogram(), vec![5000; 10]);
    assert_eq!(split.test.label_histogram(), vec![1000; 10]);
    assert_eq!(split.train.classes[0], "airplane");
    assert_eq!(split.train.classes[9], "truck");
    // Channel means near CIFAR-10's (0.4914, 0.4822, 0.4465) despite the JPEG re-encoding.
    let plane = 32 * 32;
    for (c, want) in [0.4914, 0.4822, 0.4465].iter().enumerate() {
        let mut s = 0.0f64;
        for i in 0..split.train.len() {
            s += split.train.image(i)[c * plane..(c + 1) * plane]
                .iter()
                .map(|&p| p as f64)
                .sum::<f64>();
        }
        let m = s / (split.train.len() * plane) as f64 / 255.0;
        assert!((m - want).abs() < 0.01, "channel {c}: mean {m}");
    }
    // Batches of the real set: shape, normalization and determinism.
    let set = Arc::new(split.test);
    let cfg = BatcherConfig {
        mean: vec![0.4914, 0.4822, 0.4465],
        std: vec![0.2023, 0.1994, 0.2010],
        augment: true,
        seed: 5,
        ..Default::default()
    };
    let b = Batcher::new(set.clone(), cfg.clone()).unwrap();
    let first: Vec<_> = b
        .epoch(0, 0, &Device::Cpu)
        .take(2)
        .map(|r| r.unwrap())
        .collect();
    assert_eq!(first[0].images.dims(), &[128, 3, 32, 32]);
    let again = Batcher::new(set, cfg)
        .unwrap()
        .batch(0, 1, &Device::Cpu)
        .unwrap();
    let d = (&first[1].images - &again.images)
        .unwrap()
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(d, 0.0, "the same seed must give the same batches");
    let _ = folder::class_names(&cifar_root().join("cifar10-jpeg/train")).unwrap();
}
