//! Finding the data: a given folder (IDX files, CIFAR-10 batches, an image folder or a
//! .tar.gz of one), or the cache folder, downloading into it when the data is missing.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use contractive_deq_datasets::{download, Batcher, BatcherConfig, ImageSet, Kind, Split};

use crate::config::{Dataset, TrainConfig};

/// `$XDG_CACHE_HOME/contractive-deq/<dataset>`, else `~/.cache/contractive-deq/<dataset>`.
pub fn cache_dir(dataset: Dataset) -> PathBuf {
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(|| PathBuf::from(".cache"));
    base.join("contractive-deq").join(dataset.name())
}

fn kind(d: Dataset) -> Kind {
    match d {
        Dataset::Mnist => Kind::Mnist,
        Dataset::Cifar10 => Kind::Cifar10,
    }
}

/// A folder holding a .tar.gz of the data set is unpacked once into the cache.
fn unpacked(dir: &Path, dataset: Dataset) -> Result<PathBuf> {
    if dataset == Dataset::Mnist && idx_present(&contractive_deq_datasets::idx::find_mnist_dir(dir))
    {
        return Ok(dir.to_path_buf());
    }
    let archives: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot read data folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".tar.gz"))
        .collect();
    let [archive] = archives.as_slice() else {
        return Ok(dir.to_path_buf());
    };
    let stem = archive
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("data")
        .trim_end_matches(".tar.gz")
        .to_string();
    // Keyed by content: another archive of the same name (a new release, a truncated copy)
    // is unpacked afresh, never served the old folder.
    let digest = download::md5_file(archive)?;
    let dest = cache_dir(dataset).join(format!("{stem}-{}", &digest[..16]));
    if !dest.is_dir() {
        eprintln!("unpacking {} into {}", archive.display(), dest.display());
        download::unpack_tar_gz(archive, &dest)?;
    }
    Ok(dest)
}

/// Loads the train and test sets named by `cfg`, from `data_dir` or the cache.
pub fn load_split(cfg: &TrainConfig, data_dir: Option<&Path>) -> Result<Split> {
    let ds = cfg.data.dataset;
    let dir = match data_dir {
        Some(d) => {
            if !d.is_dir() {
                anyhow::bail!("data folder {} does not exist", d.display());
            }
            unpacked(d, ds)?
        }
        None => ensure_cached(ds)?,
    };
    let mut split = contractive_deq_datasets::load(kind(ds), &dir)
        .with_context(|| format!("cannot load {} from {}", ds.name(), dir.display()))?;
    truncate(&mut split.train, cfg.data.train_limit);
    truncate(&mut split.test, cfg.data.test_limit);
    if let Some(names) = &cfg.data.classes {
        split.train.classes = names.clone();
        split.test.classes = names.clone();
    }
    let k = split.train.classes.len();
    if k != cfg.model.classes {
        anyhow::bail!(
            "{} has {k} classes, the config's model.classes is {}",
            dir.display(),
            cfg.model.classes
        );
    }
    if split.train.channels != cfg.model.in_channels {
        anyhow::bail!(
            "{} images have {} channels, the config's model.in_channels is {}",
            dir.display(),
            split.train.channels,
            cfg.model.in_channels
        );
    }
    Ok(split)
}

fn truncate(set: &mut ImageSet, limit: Option<usize>) {
    if let Some(n) = limit {
        let n = n.min(set.len());
        set.labels.truncate(n);
        set.pixels.truncate(n * set.image_bytes());
    }
}

/// The training set with the configured validation images taken out, and those images (none
/// when `data.validation` is not set).
pub fn holdout(cfg: &TrainConfig, train: ImageSet) -> Result<(ImageSet, Option<ImageSet>)> {
    match cfg.data.validation {
        None => Ok((train, None)),
        Some(n) => {
            let (t, v) = contractive_deq_datasets::holdout::stratified_split(&train, n, cfg.seed)?;
            Ok((t, Some(v)))
        }
    }
}

/// The cache folder of `ds`, downloading the data set there first if it is missing.
pub fn ensure_cached(ds: Dataset) -> Result<PathBuf> {
    let dir = cache_dir(ds);
    match ds {
        Dataset::Mnist => {
            let base = std::env::var("CDEQ_MNIST_URL")
                .unwrap_or_else(|_| download::MNIST_BASE.to_string());
            let files = download::mnist_files(&base);
            if files.iter().all(|r| dir.join(&r.file).is_file()) {
                // Downloaded before: checked against the checksums (a corrupt file is
                // fetched again).
                for r in &files {
                    download::fetch(r, &dir, true)?;
                }
                return Ok(dir);
            }
            if idx_present(&dir) {
                return Ok(dir);
            }
            // CDEQ_MNIST_URL points at a mirror (and lets the tests use a loopback server).
            eprintln!(
                "MNIST not found in {}: downloading from {base}",
                dir.display()
            );
            for r in &files {
                download::fetch(r, &dir, true)?;
            }
            Ok(dir)
        }
        Dataset::Cifar10 => {
            let bin = dir.join("cifar-10-batches-bin");
            if bin.join("test_batch.bin").is_file() {
                return Ok(dir);
            }
            if let Ok(root) = contractive_deq_datasets::folder::find_split_root(&dir) {
                return Ok(root);
            }
            eprintln!("CIFAR-10 not found in {}: downloading", dir.display());
            let archive = download::fetch(&download::cifar10_binary(), &dir, true)?;
            download::unpack_tar_gz(&archive, &dir.join("unpacked"))?;
            std::fs::rename(dir.join("unpacked/cifar-10-batches-bin"), &bin)
                .with_context(|| format!("unexpected layout of {}", archive.display()))?;
            let _ = std::fs::remove_dir_all(dir.join("unpacked"));
            Ok(dir)
        }
    }
}

fn idx_present(dir: &Path) -> bool {
    [
        "train-images-idx3-ubyte",
        "train-labels-idx1-ubyte",
        "t10k-images-idx3-ubyte",
        "t10k-labels-idx1-ubyte",
    ]
    .iter()
    .all(|s| contractive_deq_datasets::idx::find_file(dir, s).is_ok())
}

/// The batcher of the training set (shuffled, augmented as configured) or of the test set.
pub fn batcher(cfg: &TrainConfig, set: Arc<ImageSet>, train: bool) -> Result<Batcher> {
    let size = cfg.model.image_size;
    let resize = (set.height != size || set.width != size).then_some((size, size));
    Ok(Batcher::new(
        set,
        BatcherConfig {
            batch_size: cfg.train.batch_size,
            shuffle: train,
            drop_last: false,
            seed: cfg.seed,
            resize,
            mean: cfg.data.mean.clone(),
            std: cfg.data.std.clone(),
            augment: train && cfg.data.augment,
            crop_pad: 4,
            prefetch: 3,
        },
    )?)
}
