//! Every malformed input gives an error that names the file and the problem, never a panic.

use std::io::Write;
use std::path::Path;

use contractive_deq_datasets::{cifar, folder, idx, DataError, ImageSet};

fn idx_bytes(dims: &[u32], data: &[u8]) -> Vec<u8> {
    let mut v = vec![0, 0, 8, dims.len() as u8];
    for d in dims {
        v.extend_from_slice(&d.to_be_bytes());
    }
    v.extend_from_slice(data);
    v
}

fn write(path: &Path, bytes: &[u8]) {
    std::fs::File::create(path)
        .unwrap()
        .write_all(bytes)
        .unwrap();
}

fn message(e: DataError) -> String {
    e.to_string()
}

#[test]
fn idx_errors() {
    let p = Path::new("x.idx");
    assert!(message(idx::parse_idx(&[1, 2, 8, 3], p).unwrap_err()).contains("magic"));
    assert!(message(idx::parse_idx(&[0, 0], p).unwrap_err()).contains("too short"));
    assert!(
        message(idx::parse_idx(&[0, 0, 0x0d, 1, 0, 0, 0, 1, 0], p).unwrap_err())
            .contains("data type")
    );
    let e = message(idx::parse_idx(&idx_bytes(&[2, 2, 2], &[0; 7]), p).unwrap_err());
    assert!(e.contains("x.idx") && e.contains("truncated"), "{e}");
    assert!(
        message(idx::parse_idx(&idx_bytes(&[2], &[0; 3]), p).unwrap_err()).contains("trailing")
    );
    assert!(message(
        idx::parse_idx(
            &idx_bytes(&[u32::MAX, u32::MAX, u32::MAX, u32::MAX], &[]),
            p
        )
        .unwrap_err()
    )
    .contains("overflow"));

    // A zero dimension is no data set (it used to parse and panic later, in the batcher).
    let e = message(idx::parse_idx(&idx_bytes(&[256, 0, 28], &[]), p).unwrap_err());
    assert!(e.contains("x.idx") && e.contains("zero"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    let (im, lb) = (dir.path().join("i"), dir.path().join("l"));
    write(&im, &idx_bytes(&[3, 2, 2], &[0; 12]));
    write(&lb, &idx_bytes(&[2], &[1, 2]));
    let e = message(idx::read_pair(&im, &lb).unwrap_err());
    assert!(e.contains("2 labels for 3 images"), "{e}");
    write(&lb, &idx_bytes(&[3], &[1, 12, 2]));
    let e = message(idx::read_pair(&im, &lb).unwrap_err());
    assert!(e.contains("label 12"), "{e}");
    write(&lb, &idx_bytes(&[3, 1], &[1, 1, 2]));
    assert!(message(idx::read_pair(&im, &lb).unwrap_err()).contains("1 dimension"));
    // A corrupt gzip stream.
    let mut gz = vec![0x1f, 0x8b, 8, 0, 0, 0, 0, 0, 0, 3];
    gz.extend_from_slice(&[0xff; 20]);
    write(&im, &gz);
    let e = message(idx::read_pair(&im, &lb).unwrap_err());
    assert!(
        e.contains("gzip") && e.contains(&*im.to_string_lossy()),
        "{e}"
    );
    // Missing files and folders.
    let e = message(idx::load_mnist(&dir.path().join("nope")).unwrap_err());
    assert!(e.contains("nope"), "{e}");
    let e = message(idx::load_mnist(dir.path()).unwrap_err());
    assert!(e.contains("train-images-idx3-ubyte"), "{e}");
}

#[test]
fn cifar_binary_roundtrip_and_errors() {
    let dir = tempfile::tempdir().unwrap();
    // Small files of the official format, written here.
    let mut rec = Vec::new();
    for i in 0..3u8 {
        rec.push(i);
        rec.extend((0..3072).map(|k| (k % 251) as u8 ^ i));
    }
    for f in [
        "data_batch_1.bin",
        "data_batch_2.bin",
        "data_batch_3.bin",
        "data_batch_4.bin",
        "data_batch_5.bin",
        "test_batch.bin",
    ] {
        write(&dir.path().join(f), &rec);
    }
    let split = cifar::load_cifar10(dir.path()).unwrap();
    assert_eq!((split.train.len(), split.test.len()), (15, 3));
    assert_eq!(split.test.labels, vec![0, 1, 2]);
    assert_eq!(split.test.image(1)[5], 5 ^ 1);
    let split2 =
        contractive_deq_datasets::load(contractive_deq_datasets::Kind::Cifar10, dir.path())
            .unwrap();
    assert_eq!(split2.train.len(), 15);
    assert_eq!(split2.train.classes[9], "truck");
    // Class names from batches.meta.txt, as the official archive ships them.
    let names = "plane\ncar\nbird\ncat\ndeer\ndog\nfrog\nhorse\nship\nlorry\n\n";
    write(&dir.path().join("batches.meta.txt"), names.as_bytes());
    let split3 = cifar::load_cifar10(dir.path()).unwrap();
    assert_eq!(
        (
            split3.train.classes[0].as_str(),
            split3.test.classes[9].as_str()
        ),
        ("plane", "lorry")
    );
    write(&dir.path().join("batches.meta.txt"), b"a\nb\n");
    let e = message(cifar::load_cifar10(dir.path()).unwrap_err());
    assert!(
        e.contains("batches.meta.txt") && e.contains("2 class names"),
        "{e}"
    );
    std::fs::remove_file(dir.path().join("batches.meta.txt")).unwrap();

    let mut set = ImageSet {
        pixels: vec![],
        labels: vec![],
        channels: 3,
        height: 32,
        width: 32,
        classes: vec![],
    };
    let e = message(
        cifar::parse_records(&rec[..3073 * 2 - 1], Path::new("b.bin"), &mut set).unwrap_err(),
    );
    assert!(e.contains("b.bin") && e.contains("multiple of"), "{e}");
    let mut bad = rec.clone();
    bad[3073] = 10;
    let e = message(cifar::parse_records(&bad, Path::new("b.bin"), &mut set).unwrap_err());
    assert!(e.contains("label 10"), "{e}");
    std::fs::remove_file(dir.path().join("test_batch.bin")).unwrap();
    assert!(message(cifar::load_cifar10(dir.path()).unwrap_err()).contains("test_batch.bin"));
}

fn png(path: &Path, w: u32, h: u32) {
    image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]))
        .save(path)
        .unwrap();
}

#[test]
fn image_folder_errors() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    for split in ["train", "test"] {
        for class in ["b", "a"] {
            std::fs::create_dir_all(root.join(split).join(class)).unwrap();
            png(&root.join(split).join(class).join("0.png"), 4, 4);
        }
    }
    let s = folder::load_split(root).unwrap();
    assert_eq!(s.train.classes, vec!["a", "b"]);
    assert_eq!(s.train.labels, vec![0, 1]);
    assert_eq!(s.train.image(0)[1], 1); // CHW: red channel, x = 1
                                        // Wrong size.
    png(&root.join("train/a/1.png"), 5, 4);
    let e = message(folder::load_split(root).unwrap_err());
    assert!(e.contains("1.png") && e.contains("5x4"), "{e}");
    std::fs::remove_file(root.join("train/a/1.png")).unwrap();
    // Does not decode.
    write(&root.join("train/a/2.jpg"), b"not a jpeg");
    let e = message(folder::load_split(root).unwrap_err());
    assert!(e.contains("2.jpg") && e.contains("decode"), "{e}");
    std::fs::remove_file(root.join("train/a/2.jpg")).unwrap();
    // Empty class folder.
    std::fs::create_dir_all(root.join("train/c")).unwrap();
    let e = message(folder::load_split(root).unwrap_err());
    assert!(e.contains("empty class folder"), "{e}");
    std::fs::remove_dir(root.join("train/c")).unwrap();
    // A test class outside the training classes.
    std::fs::create_dir_all(root.join("test/z")).unwrap();
    png(&root.join("test/z/0.png"), 4, 4);
    let e = message(folder::load_split(root).unwrap_err());
    assert!(e.contains("\"z\""), "{e}");
    std::fs::remove_dir_all(root.join("test/z")).unwrap();
    // Decoding to a channel count other than 1 or 3 is an error, not an index panic; a
    // conversion says what it converted from.
    let e = message(folder::decode(&root.join("train/a/0.png"), 4).unwrap_err());
    assert!(e.contains("4"), "{e}");
    let (_, _, grey, from) = folder::decode_converting(&root.join("train/a/0.png"), 1).unwrap();
    assert_eq!((grey.len(), from), (16, Some(3)));
    assert_eq!(
        folder::decode_converting(&root.join("train/a/0.png"), 3)
            .unwrap()
            .3,
        None
    );
    // Missing folder.
    let e = message(folder::load_split(&root.join("missing")).unwrap_err());
    assert!(e.contains("missing"), "{e}");
}

#[test]
fn image_folder_order_is_the_byte_order_of_the_file_names() {
    // Created in scrambled order; names where numeric, case and punctuation order differ.
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let names = [
        "b.png", "10.png", "B.png", "a-b.png", "9.png", "a.png", "a0.png", "_.png",
    ];
    for split in ["train", "test"] {
        std::fs::create_dir_all(root.join(split).join("k")).unwrap();
        for (i, n) in names.iter().enumerate() {
            // Each image's blue value says which name it was written under.
            image::RgbImage::from_fn(2, 2, |_, _| image::Rgb([0, 0, i as u8]))
                .save(root.join(split).join("k").join(n))
                .unwrap();
        }
    }
    let s = folder::load_split(root).unwrap();
    let mut sorted: Vec<&str> = names.to_vec();
    sorted.sort_by(|a, b| a.as_bytes().cmp(b.as_bytes()));
    let got: Vec<&str> = (0..names.len())
        .map(|i| names[s.train.image(i)[2 * 4] as usize]) // CHW: the blue plane's first pixel
        .collect();
    assert_eq!(got, sorted);
}

/// The pipeline fuzz target's entry point on random and mutated IDX files: never a panic,
/// never an epoch that ends early without an error.
#[test]
fn parse_transforms_batcher_survive_random_and_mutated_inputs() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let valid = idx_bytes(&[6, 5, 4], &(0..120).map(|i| i as u8).collect::<Vec<_>>());
    contractive_deq_datasets::fuzzing::pipeline(&valid);
    for _ in 0..400 {
        let mut v = valid.clone();
        for _ in 0..rng.random_range(1..6) {
            let i = rng.random_range(0..v.len());
            v[i] = rng.random();
        }
        v.truncate(rng.random_range(0..=v.len()));
        contractive_deq_datasets::fuzzing::pipeline(&v);
        let junk: Vec<u8> = (0..rng.random_range(0..64)).map(|_| rng.random()).collect();
        contractive_deq_datasets::fuzzing::pipeline(&junk);
    }
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    enc.write_all(bytes).unwrap();
    enc.finish().unwrap()
}

#[test]
fn a_gzipped_idx_header_cannot_claim_more_than_the_file_may_expand_to() {
    let dir = tempfile::tempdir().unwrap();
    // A million 28 x 28 images declared (784 MB) in a file of about 100 bytes.
    let p = dir.path().join("bomb-idx3-ubyte.gz");
    write(&p, &gzip(&idx_bytes(&[1_000_000, 28, 28], &[0; 784])));
    let e = message(idx::read_maybe_gz(&p).unwrap_err());
    assert!(
        e.contains("declares 784000000 bytes") && e.contains("bomb-idx3"),
        "{e}"
    );
    // The largest u32 dimensions: the product overflows u64 and is refused the same way.
    let p = dir.path().join("huge-idx3-ubyte.gz");
    write(&p, &gzip(&idx_bytes(&[u32::MAX, u32::MAX, u32::MAX], &[])));
    let e = message(idx::read_maybe_gz(&p).unwrap_err());
    assert!(e.contains("refused"), "{e}");
    // A real file's ratio passes: 50 images of noise-free strokes.
    let pixels: Vec<u8> = (0..50 * 784).map(|i| ((i % 784) / 28 * 9) as u8).collect();
    let p = dir.path().join("ok-idx3-ubyte.gz");
    write(&p, &gzip(&idx_bytes(&[50, 28, 28], &pixels)));
    let (dims, data) = idx::parse_idx(&idx::read_maybe_gz(&p).unwrap(), &p).unwrap();
    assert_eq!((dims, data.len()), (vec![50, 28, 28], 50 * 784));
}

/// A .tar.gz holding `header` (its size field as given) then `data`.
fn tar_gz(path: &Path, declared: u64, data: &[u8]) {
    let mut h = tar::Header::new_gnu();
    h.set_path("member.bin").unwrap();
    h.set_size(declared);
    h.set_mode(0o644);
    h.set_cksum();
    let mut raw = h.as_bytes().to_vec();
    raw.extend_from_slice(data);
    raw.resize(raw.len().next_multiple_of(512) + 1024, 0);
    write(path, &gzip(&raw));
}

#[test]
fn a_tar_gz_cannot_unpack_to_more_than_its_size_allows() {
    use contractive_deq_datasets::download::unpack_tar_gz;
    let dir = tempfile::tempdir().unwrap();
    let dest = dir.path().join("out");
    // A member that declares 1 GiB in an archive of about 1 KB: refused before any byte.
    let a = dir.path().join("declared.tar.gz");
    tar_gz(&a, 1 << 30, &[1, 2, 3]);
    let e = message(unpack_tar_gz(&a, &dest).unwrap_err());
    assert!(
        e.contains("declare more than") && e.contains("declared.tar.gz"),
        "{e}"
    );
    assert!(!dest.exists(), "a refused archive left {}", dest.display());
    assert!(
        std::fs::read_dir(dir.path()).unwrap().all(|e| !e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .ends_with(".unpacking")),
        "a refused archive left its temporary folder"
    );
    // 8 MB of zeros, compressed about 1000x: past the ratio.
    let a = dir.path().join("zeros.tar.gz");
    tar_gz(&a, 8 << 20, &vec![0u8; 8 << 20]);
    let e = message(unpack_tar_gz(&a, &dest).unwrap_err());
    assert!(e.contains("times the archive"), "{e}");
    // An ordinary archive unpacks.
    let a = dir.path().join("ok.tar.gz");
    let noise: Vec<u8> = (0..4096u32)
        .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
        .collect();
    tar_gz(&a, noise.len() as u64, &noise);
    unpack_tar_gz(&a, &dest).unwrap();
    assert_eq!(std::fs::read(dest.join("member.bin")).unwrap(), noise);
}

fn grey_png(path: &Path, w: u32, h: u32, v: u8) {
    image::GrayImage::from_pixel(w, h, image::Luma([v]))
        .save(path)
        .unwrap();
}

#[test]
fn the_channel_count_is_decided_by_every_image_not_the_first() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    for split in ["train", "test"] {
        std::fs::create_dir_all(root.join(split).join("a")).unwrap();
    }
    // The first image (by name) is grey, the second has colour, the test image is grey.
    grey_png(&root.join("train/a/0.png"), 2, 2, 200);
    png(&root.join("train/a/1.png"), 2, 2);
    grey_png(&root.join("test/a/0.png"), 2, 2, 9);
    let s = folder::load_split(root).unwrap();
    assert_eq!((s.train.channels, s.test.channels), (3, 3));
    // The grey image repeats its value in all three planes.
    assert_eq!(&s.train.pixels[..12], &[200; 12]);
    assert_eq!(&s.test.pixels[..12], &[9; 12]);
    // Colour only in the test split: still 3 channels for both.
    std::fs::remove_file(root.join("train/a/1.png")).unwrap();
    png(&root.join("test/a/1.png"), 2, 2);
    let s = folder::load_split(root).unwrap();
    assert_eq!((s.train.channels, s.test.channels), (3, 3));
    // No colour anywhere: 1 channel.
    std::fs::remove_file(root.join("test/a/1.png")).unwrap();
    let s = folder::load_split(root).unwrap();
    assert_eq!((s.train.channels, s.train.pixels.len()), (1, 4));
    assert_eq!(s.test.pixels, vec![9; 4]);
}

#[cfg(unix)]
#[test]
fn a_class_folder_whose_name_is_not_utf8_is_refused() {
    use std::os::unix::ffi::OsStrExt;
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    let bad = std::ffi::OsStr::from_bytes(b"cl\xffss");
    for split in ["train", "test"] {
        for class in [std::ffi::OsStr::new("a"), bad] {
            let d = root.join(split).join(class);
            std::fs::create_dir_all(&d).unwrap();
            png(&d.join("0.png"), 2, 2);
        }
    }
    let e = message(folder::load_split(root).unwrap_err());
    assert!(e.contains("not valid UTF-8") && e.contains("cl"), "{e}");
}
