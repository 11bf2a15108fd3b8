//! Downloads against an HTTP server on 127.0.0.1 that the test starts itself, serving the
//! real MNIST files of `../shared/data`.

mod common;

use common::*;

use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::path::PathBuf;

use std::time::{Duration, Instant};

use contractive_deq_datasets::download::{
    fetch, fetch_with, md5_file, mnist_files, FetchOptions, Remote,
};

/// Serves files of `root` on a loopback port; `/cut/NAME` sends half the file then hangs up,
/// `/stall/NAME` reads the request and never answers, `/gzip/NAME` sends the file with a
/// `Content-Encoding: gzip` header (as some mirrors do for .gz files).
fn serve(root: PathBuf) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut s) = stream else { continue };
            let root = root.clone();
            std::thread::spawn(move || {
                let mut line = String::new();
                let mut r = BufReader::new(s.try_clone().unwrap());
                r.read_line(&mut line).unwrap();
                loop {
                    let mut h = String::new();
                    if r.read_line(&mut h).unwrap() == 0 || h == "\r\n" {
                        break;
                    }
                }
                let path = line.split_whitespace().nth(1).unwrap_or("/").to_string();
                if path.starts_with("/stall/") {
                    std::thread::sleep(std::time::Duration::from_secs(600));
                    return;
                }
                let gzip = path.starts_with("/gzip/");
                let path = path.replacen("/gzip/", "/", 1);
                let (cut, name) = match path.strip_prefix("/cut/") {
                    Some(n) => (true, n.to_string()),
                    None => (false, path.trim_start_matches('/').to_string()),
                };
                match std::fs::read(root.join(&name)) {
                    Ok(body) => {
                        let _ =
                            write!(
                            s,
                            "HTTP/1.1 200 OK\r\nContent-Length: {}\r\n{}Connection: close\r\n\r\n",
                            body.len(),
                            if gzip { "Content-Encoding: gzip\r\n" } else { "" }
                        );
                        let send = if cut {
                            &body[..body.len() / 2]
                        } else {
                            &body[..]
                        };
                        let _ = s.write_all(send);
                    }
                    Err(_) => {
                        let _ = write!(s, "HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
                    }
                }
            });
        }
    });
    format!("http://{addr}")
}

#[test]
fn downloads_verify_checksums_and_never_leave_partial_files() {
    if !have_full_data("downloads_verify_checksums_and_never_leave_partial_files") {
        return;
    }
    let base = serve(shared().join("mnist"));
    let cache = tempfile::tempdir().unwrap();
    // An interrupted transfer: an error, and nothing under the final name.
    let lbl = mnist_files(&base)
        .into_iter()
        .find(|r| r.file.starts_with("t10k-labels"))
        .unwrap();
    let cut = Remote {
        url: format!("{base}/cut/{}", lbl.file),
        ..lbl.clone()
    };
    let e = fetch(&cut, cache.path(), false).unwrap_err().to_string();
    assert!(
        e.contains("bytes") || e.contains("md5") || e.contains("download"),
        "{e}"
    );
    assert!(!cache.path().join(&lbl.file).exists());
    // A wrong checksum is refused.
    let wrong = Remote {
        md5: "0".repeat(32),
        ..lbl.clone()
    };
    let e = fetch(&wrong, cache.path(), false).unwrap_err().to_string();
    assert!(e.contains("md5"), "{e}");
    assert!(!cache.path().join(&lbl.file).exists());
    // A stale .part from an earlier crash, then a clean restart of all four files.
    std::fs::write(cache.path().join(format!("{}.part", lbl.file)), b"junk").unwrap();
    for r in mnist_files(&base) {
        let p = fetch(&r, cache.path(), false).unwrap();
        assert_eq!(md5_file(&p).unwrap(), r.md5);
    }
    assert!(!cache.path().join(format!("{}.part", lbl.file)).exists());
    let split = contractive_deq_datasets::idx::load_mnist(cache.path()).unwrap();
    assert_eq!(split.test.len(), 10000);
    // A 404 is an error naming the address.
    let missing = Remote {
        url: format!("{base}/nothing.gz"),
        file: "nothing.gz".into(),
        md5: "0".repeat(32),
    };
    let e = fetch(&missing, cache.path(), false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("nothing.gz"), "{e}");
}

fn quick() -> FetchOptions {
    FetchOptions {
        progress: false,
        connect_timeout: Duration::from_secs(2),
        response_timeout: Duration::from_millis(500),
        body_timeout: Duration::from_secs(5),
        attempts: 2,
    }
}

#[test]
fn a_stalled_server_times_out_and_gzip_encoded_answers_keep_their_checksum() {
    if !have_full_data("a_stalled_server_times_out_and_gzip_encoded_answers_keep_their_checksum") {
        return;
    }
    let base = serve(shared().join("mnist"));
    let cache = tempfile::tempdir().unwrap();
    let lbl = mnist_files(&base)
        .into_iter()
        .find(|r| r.file.starts_with("t10k-labels"))
        .unwrap();
    let stall = Remote {
        url: format!("{base}/stall/{}", lbl.file),
        ..lbl.clone()
    };
    let t = Instant::now();
    let e = fetch_with(&stall, cache.path(), &quick())
        .unwrap_err()
        .to_string();
    assert!(t.elapsed() < Duration::from_secs(20), "{:?}", t.elapsed());
    assert!(
        e.contains("stall") && e.to_lowercase().contains("time"),
        "{e}"
    );
    let leftovers: Vec<_> = std::fs::read_dir(cache.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".part"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    // Content-Encoding: gzip on a .gz: the bytes as sent, the checksum holds.
    let gz = Remote {
        url: format!("{base}/gzip/{}", lbl.file),
        ..lbl.clone()
    };
    let p = fetch_with(&gz, cache.path(), &quick()).unwrap();
    assert_eq!(md5_file(&p).unwrap(), lbl.md5);
}

#[test]
fn concurrent_downloads_share_the_cache_and_a_corrupt_cached_file_is_fetched_again() {
    if !have_full_data(
        "concurrent_downloads_share_the_cache_and_a_corrupt_cached_file_is_fetched_again",
    ) {
        return;
    }
    let base = serve(shared().join("mnist"));
    let cache = tempfile::tempdir().unwrap();
    let img = mnist_files(&base)
        .into_iter()
        .find(|r| r.file.starts_with("t10k-images"))
        .unwrap();
    let threads: Vec<_> = (0..3)
        .map(|_| {
            let (r, d) = (img.clone(), cache.path().to_path_buf());
            std::thread::spawn(move || fetch_with(&r, &d, &quick()))
        })
        .collect();
    for t in threads {
        let p = t.join().unwrap().unwrap();
        assert_eq!(md5_file(&p).unwrap(), img.md5);
    }
    // A corrupt file under the final name is replaced, not trusted.
    let dest = cache.path().join(&img.file);
    std::fs::write(&dest, b"corrupt").unwrap();
    let p = fetch_with(&img, cache.path(), &quick()).unwrap();
    assert_eq!(md5_file(&p).unwrap(), img.md5);
}

#[test]
fn gzip_decompression_of_idx_is_bounded_by_its_header() {
    let dir = tempfile::tempdir().unwrap();
    // A header for 10 bytes of data, then 64 MiB of zeros: a ~64 KB file.
    let mut raw = vec![0u8, 0, 8, 1, 0, 0, 0, 10];
    raw.extend(std::iter::repeat_n(0u8, 64 << 20));
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    enc.write_all(&raw).unwrap();
    let gz = enc.finish().unwrap();
    assert!(gz.len() < 1 << 20);
    let path = dir.path().join("bomb.gz");
    std::fs::write(&path, &gz).unwrap();
    let bytes = contractive_deq_datasets::idx::read_maybe_gz(&path).unwrap();
    assert_eq!(bytes.len(), 8 + 10 + 1, "read past the header's size");
    let e = contractive_deq_datasets::idx::parse_idx(&bytes, &path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("trailing") && e.contains("bomb.gz"), "{e}");
}
