//! The small real fixtures committed in `tests/fixtures/` (the first 2,048 / 1,024 MNIST
//! images, 5 CIFAR-10 JPEGs a class), read by the same loaders as the full sets.

use std::path::PathBuf;

use contractive_deq_datasets::{load, Kind};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

#[test]
fn mnist_fixture_loads_with_its_labels() {
    let split = load(Kind::Mnist, &fixtures().join("mnist")).unwrap();
    assert_eq!((split.train.len(), split.test.len()), (2048, 1024));
    assert_eq!(
        (split.train.height, split.train.width, split.train.channels),
        (28, 28, 1)
    );
    // MNIST's first training labels and first test labels.
    assert_eq!(&split.train.labels[..8], &[5, 0, 4, 1, 9, 2, 1, 3]);
    assert_eq!(&split.test.labels[..8], &[7, 2, 1, 0, 4, 1, 4, 9]);
    let h = split.train.label_histogram();
    assert_eq!(h.len(), 10);
    assert!(h.iter().all(|&c| c > 150), "{h:?}");
}

#[test]
fn mnist_files_are_found_one_folder_down_as_torchvision_lays_them_out() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("MNIST/raw");
    std::fs::create_dir_all(&raw).unwrap();
    for e in std::fs::read_dir(fixtures().join("mnist")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, raw.join(p.file_name().unwrap())).unwrap();
    }
    let split = load(Kind::Mnist, dir.path()).unwrap();
    assert_eq!((split.train.len(), split.test.len()), (2048, 1024));
    // Nothing there: the error names the folder asked for.
    let empty = tempfile::tempdir().unwrap();
    let e = load(Kind::Mnist, empty.path()).unwrap_err().to_string();
    assert!(e.contains(&empty.path().display().to_string()), "{e}");
}

#[test]
fn cifar10_fixture_loads_as_an_image_folder() {
    let split = load(Kind::Cifar10, &fixtures().join("cifar10")).unwrap();
    assert_eq!((split.train.len(), split.test.len()), (30, 20));
    assert_eq!(
        (split.train.height, split.train.width, split.train.channels),
        (32, 32, 3)
    );
    assert_eq!(split.train.classes[0], "airplane");
    assert_eq!(split.train.classes[9], "truck");
    assert_eq!(split.train.label_histogram(), vec![3; 10]);
    assert_eq!(split.test.label_histogram(), vec![2; 10]);
    // Decoded JPEGs, not blank buffers.
    let mean =
        split.train.pixels.iter().map(|&p| p as f64).sum::<f64>() / split.train.pixels.len() as f64;
    assert!((60.0..200.0).contains(&mean), "{mean}");
}
