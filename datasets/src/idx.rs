//! MNIST and Fashion-MNIST IDX files, gzipped or raw.

use std::io::Read;
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};
use crate::{ImageSet, Split};

/// The most bytes an IDX file may decompress to (the largest released IDX set, EMNIST
/// ByClass's training images, is 547 MB).
pub const MAX_IDX_BYTES: u64 = 1 << 30;

/// The most a gzipped IDX file may expand, as a multiple of its compressed size (MNIST's
/// files expand 1.8-5x; gzip's own limit is about 1032x).
pub const MAX_GZIP_RATIO: u64 = 256;

/// Reads a whole IDX file, gunzipping it when it starts with the gzip magic. The
/// decompression is bounded before it starts: by the size the IDX header declares, and that
/// declaration itself by [`MAX_IDX_BYTES`] and [`MAX_GZIP_RATIO`] times the file's size (a
/// small `.gz` whose header claims billions of images is refused, not expanded).
pub fn read_maybe_gz(path: &Path) -> Result<Vec<u8>> {
    let raw = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    if !raw.starts_with(&[0x1f, 0x8b]) {
        return Ok(raw);
    }
    let corrupt = |e: std::io::Error| DataError::format(path, format!("corrupt gzip stream: {e}"));
    let mut dec = flate2::read::MultiGzDecoder::new(&raw[..]);
    let mut out = vec![0u8; 4];
    dec.read_exact(&mut out).map_err(corrupt)?;
    let ndim = (out[3] as usize).min(4);
    let mut dims = vec![0u8; 4 * ndim];
    dec.read_exact(&mut dims).map_err(corrupt)?;
    out.extend_from_slice(&dims);
    let count = (0..ndim)
        .map(|i| be_u32(&dims, 4 * i) as u64)
        .try_fold(1u64, |a, d| a.checked_mul(d))
        .unwrap_or(u64::MAX);
    let cap = MAX_IDX_BYTES.min(MAX_GZIP_RATIO.saturating_mul(raw.len() as u64));
    if count > cap {
        return Err(DataError::format(
            path,
            format!(
                "its IDX header declares {count} bytes of data, more than a {} byte gzip file may expand to (at most {MAX_GZIP_RATIO} times its size and {MAX_IDX_BYTES} bytes): refused",
                raw.len()
            ),
        ));
    }
    // One byte more than the header allows, so that trailing data is still seen (and refused
    // by the parser).
    let limit = count.saturating_add(1);
    (&mut dec)
        .take(limit)
        .read_to_end(&mut out)
        .map_err(corrupt)?;
    Ok(out)
}

fn be_u32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Parses an IDX file of unsigned bytes: returns its dimensions and its data.
/// `name` is used in messages.
pub fn parse_idx(bytes: &[u8], name: &Path) -> Result<(Vec<usize>, Vec<u8>)> {
    if bytes.len() < 4 {
        return Err(DataError::format(
            name,
            format!("too short for an IDX header ({} bytes)", bytes.len()),
        ));
    }
    if bytes[0] != 0 || bytes[1] != 0 {
        return Err(DataError::format(
            name,
            format!(
                "wrong IDX magic {:02x}{:02x}{:02x}{:02x}",
                bytes[0], bytes[1], bytes[2], bytes[3]
            ),
        ));
    }
    if bytes[2] != 0x08 {
        return Err(DataError::format(
            name,
            format!(
                "IDX data type 0x{:02x} is not unsigned bytes (0x08)",
                bytes[2]
            ),
        ));
    }
    let ndim = bytes[3] as usize;
    if ndim == 0 || ndim > 4 {
        return Err(DataError::format(
            name,
            format!("IDX with {ndim} dimensions (expected 1 to 4)"),
        ));
    }
    let header = 4 + 4 * ndim;
    if bytes.len() < header {
        return Err(DataError::format(name, "truncated IDX header"));
    }
    let dims: Vec<usize> = (0..ndim)
        .map(|i| be_u32(bytes, 4 + 4 * i) as usize)
        .collect();
    if let Some(i) = dims.iter().position(|&d| d == 0) {
        return Err(DataError::format(
            name,
            format!("IDX dimension {i} of {dims:?} is zero: no data"),
        ));
    }
    let count = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    let count = count
        .ok_or_else(|| DataError::format(name, format!("IDX dimensions {dims:?} overflow")))?;
    let have = bytes.len() - header;
    if have < count {
        return Err(DataError::format(
            name,
            format!(
                "truncated: dimensions {dims:?} need {count} bytes of data, the file has {have}"
            ),
        ));
    }
    if have > count {
        return Err(DataError::format(
            name,
            format!(
                "{} trailing bytes after the data of dimensions {dims:?}",
                have - count
            ),
        ));
    }
    Ok((dims, bytes[header..].to_vec()))
}

/// Reads an images file (3 dimensions: count, rows, cols) and a labels file (1 dimension)
/// into an [`ImageSet`] with classes "0".."9".
pub fn read_pair(images: &Path, labels: &Path) -> Result<ImageSet> {
    let (idims, pixels) = parse_idx(&read_maybe_gz(images)?, images)?;
    if idims.len() != 3 {
        return Err(DataError::format(
            images,
            format!("an images file has 3 dimensions, this one has {idims:?}"),
        ));
    }
    let (ldims, lab) = parse_idx(&read_maybe_gz(labels)?, labels)?;
    if ldims.len() != 1 {
        return Err(DataError::format(
            labels,
            format!("a labels file has 1 dimension, this one has {ldims:?}"),
        ));
    }
    if ldims[0] != idims[0] {
        return Err(DataError::format(
            labels,
            format!(
                "{} labels for {} images in {}",
                ldims[0],
                idims[0],
                images.display()
            ),
        ));
    }
    if let Some((i, l)) = lab.iter().enumerate().find(|(_, &l)| l > 9) {
        return Err(DataError::format(
            labels,
            format!("label {l} of sample {i} is outside the classes 0-9"),
        ));
    }
    Ok(ImageSet {
        pixels,
        labels: lab.into_iter().map(u32::from).collect(),
        channels: 1,
        height: idims[1],
        width: idims[2],
        classes: (0..10).map(|c| c.to_string()).collect(),
    })
}

/// Finds `stem` or `stem.gz` in `dir`.
pub fn find_file(dir: &Path, stem: &str) -> Result<PathBuf> {
    for name in [format!("{stem}.gz"), stem.to_string()] {
        let p = dir.join(&name);
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(DataError::io(
        dir.join(stem),
        std::io::Error::new(
            std::io::ErrorKind::NotFound,
            format!("neither {stem} nor {stem}.gz exists"),
        ),
    ))
}

/// The folder holding the MNIST files: `dir` itself, or one level down (`dir/raw`, as
/// torchvision lays them out, or the first sub-folder in name order that has them, or its
/// `raw/`). `dir` when none has them (the error then names it).
pub fn find_mnist_dir(dir: &Path) -> std::path::PathBuf {
    let has = |d: &Path| find_file(d, "train-images-idx3-ubyte").is_ok();
    if has(dir) {
        return dir.to_path_buf();
    }
    let mut subs: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
        .map(|it| {
            it.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_dir())
                .collect()
        })
        .unwrap_or_default();
    subs.sort();
    for sub in subs {
        for d in [sub.clone(), sub.join("raw")] {
            if has(&d) {
                return d;
            }
        }
    }
    dir.to_path_buf()
}

/// The standard MNIST names in `dir` (or one level down, see [`find_mnist_dir`]):
/// train-images-idx3-ubyte[.gz], ..., t10k-labels-idx1-ubyte[.gz].
pub fn load_mnist(dir: &Path) -> Result<Split> {
    if !dir.is_dir() {
        return Err(DataError::io(
            dir,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such folder"),
        ));
    }
    let dir = &find_mnist_dir(dir);
    let f = |s: &str| find_file(dir, s);
    Ok(Split {
        train: read_pair(
            &f("train-images-idx3-ubyte")?,
            &f("train-labels-idx1-ubyte")?,
        )?,
        test: read_pair(&f("t10k-images-idx3-ubyte")?, &f("t10k-labels-idx1-ubyte")?)?,
    })
}
