//! Downloads into a cache folder: checksums verified (a cached file is checked too and
//! fetched again when it does not match), a progress bar, connect and read timeouts with a
//! few retries, never a half-written file under its final name (each download writes its own
//! temporary file, renamed once complete and verified, and removed on any error), and one
//! download at a time per cache folder (an OS lock on `.download.lock`, so that two
//! processes filling an empty cache do not race). Bodies are taken as sent: no
//! `Content-Encoding` decoding, so the checksum is the file's.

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

/// Timeouts and retries of [`fetch_with`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FetchOptions {
    /// Show a progress bar on stderr.
    pub progress: bool,
    /// Limit on connecting (and on the DNS lookup).
    pub connect_timeout: std::time::Duration,
    /// Limit on the wait for the response headers after the request.
    pub response_timeout: std::time::Duration,
    /// Limit on the whole body (a stalled transfer ends here at the latest).
    pub body_timeout: std::time::Duration,
    /// Attempts in all (a failed attempt is retried after 1 s, 2 s, ...).
    pub attempts: usize,
}

impl Default for FetchOptions {
    fn default() -> Self {
        FetchOptions {
            progress: true,
            connect_timeout: std::time::Duration::from_secs(30),
            response_timeout: std::time::Duration::from_secs(60),
            body_timeout: std::time::Duration::from_secs(30 * 60),
            attempts: 3,
        }
    }
}

/// Fetches `remote` into `dir` unless a file with the right checksum is already there.
/// Returns the final path. `progress` shows a bar on stderr. Default timeouts and retries
/// ([`FetchOptions`]).
pub fn fetch(remote: &Remote, dir: &Path, progress: bool) -> Result<PathBuf> {
    fetch_with(
        remote,
        dir,
        &FetchOptions {
            progress,
            ..Default::default()
        },
    )
}

/// [`fetch`] with explicit timeouts and retries.
pub fn fetch_with(remote: &Remote, dir: &Path, opts: &FetchOptions) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let dest = dir.join(&remote.file);
    // One download at a time into this folder; the loser of a race finds the file done.
    let lock_path = dir.join(".download.lock");
    let lock = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .map_err(|e| DataError::io(&lock_path, e))?;
    lock.lock().map_err(|e| DataError::io(&lock_path, e))?;
    if dest.is_file() && md5_file(&dest)? == remote.md5 {
        return Ok(dest);
    }
    // Leftovers of the old fixed-name scheme.
    let _ = std::fs::remove_file(dir.join(format!("{}.part", remote.file)));
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_connect(Some(opts.connect_timeout))
        .timeout_resolve(Some(opts.connect_timeout))
        .timeout_recv_response(Some(opts.response_timeout))
        .timeout_recv_body(Some(opts.body_timeout))
        .build()
        .into();
    let mut last = None;
    for attempt in 0..opts.attempts.max(1) {
        if attempt > 0 {
            std::thread::sleep(std::time::Duration::from_secs(1 << (attempt - 1).min(4)));
        }
        match fetch_once(&agent, remote, dir, &dest, opts.progress) {
            Ok(p) => return Ok(p),
            // A checksum mismatch is the file, not the network: no retry.
            Err(e @ DataError::Download { .. }) if e.to_string().contains("md5") => return Err(e),
            Err(e) => last = Some(e),
        }
    }
    Err(last.expect("at least one attempt"))
}

fn fetch_once(
    agent: &ureq::Agent,
    remote: &Remote,
    dir: &Path,
    dest: &Path,
    progress: bool,
) -> Result<PathBuf> {
    let dl = |problem: String| DataError::Download {
        url: remote.url.clone(),
        problem,
    };
    let resp = agent
        .get(&remote.url)
        .header("Accept-Encoding", "identity")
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
    // Removed when dropped, i.e. on every error path.
    let mut part = tempfile::Builder::new()
        .prefix(&format!(".{}.", remote.file))
        .suffix(".part")
        .tempfile_in(dir)
        .map_err(|e| DataError::io(dir, e))?;
    let mut hasher = Md5::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut total = 0u64;
    loop {
        let n = reader.read(&mut buf).map_err(|e| dl(e.to_string()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        part.write_all(&buf[..n])
            .map_err(|e| DataError::io(part.path(), e))?;
        total += n as u64;
        bar.set_position(total);
    }
    part.as_file()
        .sync_all()
        .map_err(|e| DataError::io(part.path(), e))?;
    bar.finish_and_clear();
    if let Some(len) = len {
        if total != len {
            return Err(dl(format!("got {total} of {len} bytes")));
        }
    }
    let got: String = hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    if got != remote.md5 {
        return Err(dl(format!(
            "md5 {got} does not match the expected {}",
            remote.md5
        )));
    }
    part.persist(dest)
        .map_err(|e| DataError::io(dest, e.error))?;
    Ok(dest.to_path_buf())
}

/// The most bytes a `.tar.gz` may unpack to in all (the CIFAR-10 archives unpack to
/// 180 MB).
pub const MAX_UNPACKED_BYTES: u64 = 16 << 30;

/// The most a `.tar.gz` may expand, as a multiple of its size (image archives expand about
/// 1.1x; gzip's own limit is about 1032x).
pub const MAX_UNPACK_RATIO: u64 = 64;

/// The most members a `.tar.gz` may hold (CIFAR-10's image folder has 60,000).
pub const MAX_MEMBERS: u64 = 1 << 22;

/// Unpacks a .tar.gz into `dest` (through a temporary folder renamed at the end, so that an
/// interrupted unpack never looks complete). The members' declared sizes are checked before
/// each is written: in all at most [`MAX_UNPACKED_BYTES`] and [`MAX_UNPACK_RATIO`] times the
/// archive's size, at most [`MAX_MEMBERS`] members; a tar member holds exactly the bytes
/// its header declares, so the check bounds what is written.
pub fn unpack_tar_gz(archive: &Path, dest: &Path) -> Result<()> {
    let parent = dest.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    let tmp = parent.join(format!(
        ".{}.unpacking",
        dest.file_name().and_then(|n| n.to_str()).unwrap_or("data")
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    let result = unpack_bounded(archive, &tmp);
    if let Err(e) = result {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let _ = std::fs::remove_dir_all(dest);
    std::fs::rename(&tmp, dest).map_err(|e| DataError::io(dest, e))?;
    Ok(())
}

fn unpack_bounded(archive: &Path, into: &Path) -> Result<()> {
    let f = std::fs::File::open(archive).map_err(|e| DataError::io(archive, e))?;
    let size = f.metadata().map_err(|e| DataError::io(archive, e))?.len();
    let cap = MAX_UNPACKED_BYTES.min(MAX_UNPACK_RATIO.saturating_mul(size));
    let bad = |m: String| DataError::format(archive, m);
    let mut tar = tar::Archive::new(flate2::read::GzDecoder::new(f));
    let entries = tar
        .entries()
        .map_err(|e| bad(format!("cannot unpack: {e}")))?;
    let (mut total, mut members) = (0u64, 0u64);
    for entry in entries {
        let mut entry = entry.map_err(|e| bad(format!("cannot unpack: {e}")))?;
        members += 1;
        total = total.saturating_add(entry.header().size().unwrap_or(u64::MAX));
        if members > MAX_MEMBERS {
            return Err(bad(format!("more than {MAX_MEMBERS} members: refused")));
        }
        if total > cap {
            return Err(bad(format!(
                "its members declare more than {cap} bytes (at most {MAX_UNPACK_RATIO} times the archive's {size} bytes and {MAX_UNPACKED_BYTES} in all): refused"
            )));
        }
        entry
            .unpack_in(into)
            .map_err(|e| bad(format!("cannot unpack: {e}")))?;
    }
    Ok(())
}
