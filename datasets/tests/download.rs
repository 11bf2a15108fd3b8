//! Downloads against an HTTP server on 127.0.0.1 that the test starts itself, serving the
//! real MNIST files of `../shared/data`.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::path::PathBuf;

use contractive_deq_datasets::download::{fetch, md5_file, mnist_files, Remote};

fn shared() -> PathBuf {
    std::env::var_os("CDEQ_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"))
}

/// Serves files of `root` on a loopback port; `/cut/NAME` sends half the file then hangs up.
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
                let (cut, name) = match path.strip_prefix("/cut/") {
                    Some(n) => (true, n.to_string()),
                    None => (false, path.trim_start_matches('/').to_string()),
                };
                match std::fs::read(root.join(&name)) {
                    Ok(body) => {
                        let _ = write!(
                            s,
                            "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                            body.len()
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
