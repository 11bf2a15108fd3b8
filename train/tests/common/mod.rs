//! Helpers of the `cdeq` end-to-end tests.
#![allow(dead_code)]

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub fn shared() -> PathBuf {
    std::env::var_os("CDEQ_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/data"))
}

/// The MNIST folder: the full data set where it is (CI), else the fixture of its first 2,048
/// training and 1,024 test images, which is all the tests' quick configs read (so both give
/// the same runs).
pub fn mnist() -> PathBuf {
    let full = shared().join("mnist");
    if full.join("train-images-idx3-ubyte.gz").is_file() {
        full
    } else {
        root().join("tests/fixtures/mnist")
    }
}

/// The full MNIST folder, or None with a line saying that `test` was skipped.
pub fn full_mnist(test: &str) -> Option<PathBuf> {
    let full = shared().join("mnist");
    if full.join("train-images-idx3-ubyte.gz").is_file() {
        Some(full)
    } else {
        // Straight to stderr: the harness captures eprintln! of passing tests.
        let _ = writeln!(
            std::io::stderr(),
            "skipped: {test} needs the full MNIST files in {} (set CDEQ_SHARED_DATA)",
            full.display()
        );
        None
    }
}

pub fn cdeq(args: &[&str]) -> Output {
    cdeq_with_env(args, &[])
}

/// [`cdeq`] with extra environment variables.
pub fn cdeq_with_env(args: &[&str], vars: &[(&str, &str)]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cdeq"))
        .args(args)
        .env("XDG_CACHE_HOME", root().join("target/test-cache"))
        .envs(vars.iter().copied())
        .output()
        .unwrap()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// A tiny MNIST config: 1,024 training and 512 test images, 2 epochs of 8 batches.
pub fn tiny_config(dir: &Path, extra: &str) -> PathBuf {
    let base = std::fs::read_to_string(root().join("train/configs/mnist-quick.toml")).unwrap();
    let text = base
        .replace("train_limit = 2048", "train_limit = 1024")
        .replace("test_limit = 1024", "test_limit = 512")
        .replace("epochs = 1", "epochs = 2")
        .replace("[train]\n", &format!("[train]\n{extra}"));
    let p = dir.join("tiny.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// `cdeq train` of `cfg` on the real MNIST files into `out`, without plots.
pub fn train_tiny(cfg: &Path, out: &Path) -> Output {
    cdeq(&[
        "train",
        "--config",
        s(cfg),
        "--data-dir",
        s(&mnist()),
        "--out",
        s(out),
        "--no-plots",
    ])
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

pub fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            // Wall-clock fields differ between runs; everything else must match exactly.
            for k in ["epoch_seconds", "elapsed_seconds", "train_images_per_s"] {
                v.as_object_mut().unwrap().remove(k);
            }
            v
        })
        .collect()
}

/// A run state for checkpoints written by the tests.
pub fn run_state(epoch: usize, step: u64) -> contractive_deq_train::checkpoint::RunState {
    contractive_deq_train::checkpoint::RunState {
        epoch,
        batch: 0,
        step,
        best_accuracy: 0.0,
        best_epoch: 0,
        best_ema: None,
        elapsed_seconds: 0.0,
        history: Vec::new(),
        partial: None,
        parameters: 1,
        classes: Vec::new(),
    }
}
