//! The official CIFAR-10 binary format: records of 1 label byte + 3072 pixel bytes
//! (1024 red, 1024 green, 1024 blue, row-major 32 x 32).

use std::path::Path;

use crate::error::{DataError, Result};
use crate::{ImageSet, Split};

/// Bytes per record.
pub const RECORD: usize = 1 + 3 * 32 * 32;

/// The CIFAR-10 class names, in label order.
pub const CLASSES: [&str; 10] = [
    "airplane",
    "automobile",
    "bird",
    "cat",
    "deer",
    "dog",
    "frog",
    "horse",
    "ship",
    "truck",
];

/// Parses the records of one batch file; `name` is used in messages.
pub fn parse_records(bytes: &[u8], name: &Path, set: &mut ImageSet) -> Result<()> {
    if !bytes.len().is_multiple_of(RECORD) {
        return Err(DataError::format(
            name,
            format!(
                "size {} is not a multiple of the record size {RECORD}",
                bytes.len()
            ),
        ));
    }
    for (i, rec) in bytes.chunks_exact(RECORD).enumerate() {
        if rec[0] > 9 {
            return Err(DataError::format(
                name,
                format!("record {i} has label {} outside 0-9", rec[0]),
            ));
        }
        set.labels.push(rec[0] as u32);
        set.pixels.extend_from_slice(&rec[1..]);
    }
    Ok(())
}

fn empty() -> ImageSet {
    ImageSet {
        pixels: Vec::new(),
        labels: Vec::new(),
        channels: 3,
        height: 32,
        width: 32,
        classes: CLASSES.iter().map(|s| s.to_string()).collect(),
    }
}

/// Reads batch files into one set.
pub fn read_batches(files: &[std::path::PathBuf]) -> Result<ImageSet> {
    let mut set = empty();
    for f in files {
        let bytes = std::fs::read(f).map_err(|e| DataError::io(f, e))?;
        parse_records(&bytes, f, &mut set)?;
    }
    Ok(set)
}

/// The class names of `dir/batches.meta.txt` (one a line, label order, as the official
/// archive ships them), or [`CLASSES`] when the file is absent.
pub fn class_names(dir: &Path) -> Result<Vec<String>> {
    let meta = dir.join("batches.meta.txt");
    if !meta.is_file() {
        return Ok(CLASSES.iter().map(|s| s.to_string()).collect());
    }
    let text = std::fs::read_to_string(&meta).map_err(|e| DataError::io(&meta, e))?;
    let names: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(String::from)
        .collect();
    if names.len() != CLASSES.len() {
        return Err(DataError::format(
            &meta,
            format!(
                "{} class names, CIFAR-10 has {}",
                names.len(),
                CLASSES.len()
            ),
        ));
    }
    Ok(names)
}

/// `dir/data_batch_{1..5}.bin` and `dir/test_batch.bin`, class names from
/// `dir/batches.meta.txt` when present.
pub fn load_cifar10(dir: &Path) -> Result<Split> {
    let train: Vec<_> = (1..=5)
        .map(|i| dir.join(format!("data_batch_{i}.bin")))
        .collect();
    let classes = class_names(dir)?;
    let mut split = Split {
        train: read_batches(&train)?,
        test: read_batches(&[dir.join("test_batch.bin")])?,
    };
    split.train.classes = classes.clone();
    split.test.classes = classes;
    Ok(split)
}
