//! Downloads into a cache folder: checksums verified, a progress bar, never a half-written
//! file under its final name (a `.part` file is renamed once complete and verified), and a
//! clean restart after an interruption (a stale `.part` is discarded).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use md5::{Digest, Md5};

use crate::error::{DataError, Result};

/// A file to fetch: its address, its name in the cache, and its md5.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Remote {
    /// Full URL.
    pub url: String,
    /// File name in the destination folder.
    pub file: String,
    /// Hex md5 of the file.
    pub md5: String,
}

/// The canonical MNIST files (PyTorch's mirror of Yann LeCun's set), relative to `base`.
pub fn mnist_files(base: &str) -> Vec<Remote> {
    [
        (
            "train-images-idx3-ubyte.gz",
            "c7dfcf1bfd3481a40f7b3aedbdbd083c",
        ),
        (
            "train-labels-idx1-ubyte.gz",
            "d289298a347a2cc65765a3c81043ba88",
        ),
        (
            "t10k-images-idx3-ubyte.gz",
            "ecff87aa27c74fbc2c1f97e89c19221d",
        ),
        (
            "t10k-labels-idx1-ubyte.gz",
            "a38049bc042dc6e683842a84160daae1",
        ),
    ]
    .iter()
    .map(|(f, m)| Remote {
        url: format!("{}/{f}", base.trim_end_matches('/')),
        file: f.to_string(),
        md5: m.to_string(),
    })
    .collect()
}

/// The default MNIST mirror.
pub const MNIST_BASE: &str = "https://ossci-datasets.s3.amazonaws.com/mnist";

/// The official CIFAR-10 binary archive.
pub fn cifar10_binary() -> Remote {
    Remote {
        url: "https://www.cs.toronto.edu/~kriz/cifar-10-binary.tar.gz".into(),
        file: "cifar-10-binary.tar.gz".into(),
        md5: "c32a1d4ab5d03f1284b67883e8d87530".into(),
    }
}

/// The md5 of a file, as lowercase hex.
pub fn md5_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut h = Md5::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf).map_err(|e| DataError::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Fetches `remote` into `dir` unless a file with the right checksum is already there.
/// Returns the final path. `progress` shows a bar on stderr.
pub fn fetch(remote: &Remote, dir: &Path, progress: bool) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let dest = dir.join(&remote.file);
    if dest.is_file() && md5_file(&dest)? == remote.md5 {
        return Ok(dest);
    }
    let part = dir.join(format!("{}.part", remote.file));
    let _ = std::fs::remove_file(&part); // a stale partial download: start over
    let dl = |problem: String| DataError::Download {
        url: remote.url.clone(),
        problem,
    };
    let resp = ureq::get(&remote.url)
        .call()
        .map_err(|e| dl(e.to_string()))?;
    let len: Option<u64> = resp
        .headers()
        .get("content-length")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok());
    let bar = if progress {
        let b = indicatif::ProgressBar::new(len.unwrap_or(0));
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{msg} [{bar:30}] {bytes}/{total_bytes} {bytes_per_sec}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b.set_message(remote.file.clone());
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut reader = resp.into_body().into_reader();
    let mut out = std::fs::File::create(&part).map_err(|e| DataError::io(&part, e))?;
    let mut hasher = Md5::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut total = 0u64;
    loop {
        let n = reader.read(&mut buf).map_err(|e| dl(e.to_string()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        out.write_all(&buf[..n])
            .map_err(|e| DataError::io(&part, e))?;
        total += n as u64;
        bar.set_position(total);
    }
    out.sync_all().map_err(|e| DataError::io(&part, e))?;
    drop(out);
    bar.finish_and_clear();
    if let Some(len) = len {
        if total != len {
            let _ = std::fs::remove_file(&part);
            return Err(dl(format!("got {total} of {len} bytes")));
        }
    }
    let got: String = hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    if got != remote.md5 {
        let _ = std::fs::remove_file(&part);
        return Err(dl(format!(
            "md5 {got} does not match the expected {}",
            remote.md5
        )));
    }
    std::fs::rename(&part, &dest).map_err(|e| DataError::io(&dest, e))?;
    Ok(dest)
}

/// Unpacks a .tar.gz into `dest` (through a temporary folder renamed at the end, so that an
/// interrupted unpack never looks complete).
pub fn unpack_tar_gz(archive: &Path, dest: &Path) -> Result<()> {
    let parent = dest.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    let tmp = parent.join(format!(
        ".{}.unpacking",
        dest.file_name().and_then(|n| n.to_str()).unwrap_or("data")
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    let f = std::fs::File::open(archive).map_err(|e| DataError::io(archive, e))?;
    tar::Archive::new(flate2::read::GzDecoder::new(f))
        .unpack(&tmp)
        .map_err(|e| DataError::format(archive, format!("cannot unpack: {e}")))?;
    let _ = std::fs::remove_dir_all(dest);
    std::fs::rename(&tmp, dest).map_err(|e| DataError::io(dest, e))?;
    Ok(())
}
