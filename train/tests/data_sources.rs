//! Where `cdeq` finds its data: a download into the cache from a loopback server, an MNIST
//! archive in torchvision's folder layout, and an archive replaced under the same name.

mod common;

use common::*;
use std::path::PathBuf;
use std::process::Command;

/// Serves the files of `root` on a loopback port (a minimal HTTP/1.1 server for the test).
fn serve(root: PathBuf) -> String {
    use std::io::{BufRead, BufReader, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut s) = stream else { continue };
            let mut r = BufReader::new(s.try_clone().unwrap());
            let mut line = String::new();
            r.read_line(&mut line).unwrap();
            loop {
                let mut h = String::new();
                if r.read_line(&mut h).unwrap() == 0 || h == "\r\n" {
                    break;
                }
            }
            let name = line
                .split_whitespace()
                .nth(1)
                .unwrap_or("/")
                .trim_start_matches('/')
                .to_string();
            match std::fs::read(root.join(&name)) {
                Ok(body) => {
                    let _ = write!(
                        s,
                        "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                        body.len()
                    );
                    let _ = s.write_all(&body);
                }
                Err(_) => {
                    let _ = write!(
                        s,
                        "HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
                    );
                }
            }
        }
    });
    format!("http://{addr}")
}

#[test]
fn train_without_data_dir_downloads_into_the_cache() {
    // The download checks the published checksums of the full files.
    let Some(full) = full_mnist("train_without_data_dir_downloads_into_the_cache") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let base = serve(full);
    let mut cfg_text = std::fs::read_to_string(tiny_config(dir.path(), "")).unwrap();
    cfg_text = cfg_text.replace("epochs = 2", "epochs = 1");
    let cfg = dir.path().join("one.toml");
    std::fs::write(&cfg, cfg_text).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_cdeq"))
        .args([
            "train",
            "--config",
            s(&cfg),
            "--out",
            s(&dir.path().join("run")),
            "--no-plots",
        ])
        .env("XDG_CACHE_HOME", &cache)
        .env("CDEQ_MNIST_URL", &base)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("downloading"), "{}", stderr(&o));
    for f in ["train-images-idx3-ubyte.gz", "t10k-labels-idx1-ubyte.gz"] {
        assert!(
            cache.join("contractive-deq/mnist").join(f).is_file(),
            "{f} not cached"
        );
    }
    assert!(dir.path().join("run/best/weights.safetensors").is_file());
}

#[test]
fn mnist_in_a_tar_gz_with_torchvision_folders_trains() {
    // MNIST/raw/*.gz packed in a .tar.gz: unpacked once into the cache, found one level down.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let file = std::fs::File::create(data.join("fixture-mnist.tar.gz")).unwrap();
    let mut tar = tar::Builder::new(flate2::write::GzEncoder::new(
        file,
        flate2::Compression::fast(),
    ));
    tar.append_dir_all("MNIST/raw", root().join("tests/fixtures/mnist"))
        .unwrap();
    tar.into_inner().unwrap().finish().unwrap();
    let cfg = tiny_config(dir.path(), "");
    let out = dir.path().join("run");
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--data-dir",
        s(&data),
        "--out",
        s(&out),
        "--no-plots",
        "--max-steps",
        "1",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("last/state.json")).unwrap())
            .unwrap();
    assert_eq!(st["classes"][3], "3");
    assert_eq!(st["step"], 1);
}

#[test]
fn another_archive_of_the_same_name_is_unpacked_afresh() {
    // The unpack cache is keyed by content: a truncated copy under the old name fails to
    // unpack (exit 1, naming it) instead of training on the folder unpacked before.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let archive = data.join("content-key-mnist.tar.gz");
    let mut tar = tar::Builder::new(flate2::write::GzEncoder::new(
        std::fs::File::create(&archive).unwrap(),
        flate2::Compression::fast(),
    ));
    tar.append_dir_all("MNIST/raw", root().join("tests/fixtures/mnist"))
        .unwrap();
    tar.into_inner().unwrap().finish().unwrap();
    let cfg = tiny_config(dir.path(), "");
    let train = |out: &str| {
        cdeq(&[
            "train",
            "--config",
            s(&cfg),
            "--data-dir",
            s(&data),
            "--out",
            s(&dir.path().join(out)),
            "--no-plots",
            "--max-steps",
            "1",
        ])
    };
    let o = train("first");
    assert!(o.status.success(), "{}", stderr(&o));
    let bytes = std::fs::read(&archive).unwrap();
    std::fs::write(&archive, &bytes[..bytes.len() / 2]).unwrap();
    let o = train("second");
    assert!(
        !o.status.success(),
        "a truncated archive trained on the old unpacked folder"
    );
    assert!(
        stderr(&o).contains("content-key-mnist.tar.gz"),
        "{}",
        stderr(&o)
    );
}
