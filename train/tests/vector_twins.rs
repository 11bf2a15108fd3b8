//! The CPU kernels' vector twins (`multiversion!`: AVX2 + FMA and AVX-512) give the same
//! numbers to the bit: short training runs capped at each level by `CDEQ_SIMD` leave
//! byte-identical weights and optimizer state.

mod common;

use common::*;
use contractive_deq::backend::Simd;
use std::path::Path;
use std::process::Output;

/// `cdeq train` of `cfg` for `steps` steps into `out`, with `CDEQ_SIMD` = `simd`.
fn train_at(simd: &str, cfg: &Path, out: &Path, steps: &str) -> Output {
    let data = mnist();
    let args = [
        "train",
        "--config",
        s(cfg),
        "--data-dir",
        s(&data),
        "--out",
        s(out),
        "--no-plots",
        "--max-steps",
        steps,
    ];
    cdeq_with_env(&args, &[("CDEQ_SIMD", simd)])
}

#[test]
fn the_avx2_and_avx512_twins_train_byte_identically() {
    if Simd::detected() < Simd::Avx512 {
        eprintln!(
            "the_avx2_and_avx512_twins_train_byte_identically: skipped, this CPU has no AVX-512 (the kernels use {})",
            Simd::detected().name()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // Both parameterizations (the continuous one with Anderson, the discrete one with the
    // certified iteration and adjoint), each with the trunk and the optimizer.
    for config in ["mnist-quick.toml", "mnist-quick-discrete.toml"] {
        let cfg = root().join("train/configs").join(config);
        let runs: Vec<_> = ["avx2", "avx512"]
            .iter()
            .map(|simd| {
                let out = dir.path().join(format!("{config}-{simd}"));
                let o = train_at(simd, &cfg, &out, "6");
                assert!(o.status.success(), "CDEQ_SIMD={simd}: {}", stderr(&o));
                out
            })
            .collect();
        for f in ["weights.safetensors", "optimizer.safetensors"] {
            let read = |run: &Path| std::fs::read(run.join("last").join(f)).unwrap();
            assert!(
                read(&runs[0]) == read(&runs[1]),
                "{config}: last/{f} differs between the AVX2 and the AVX-512 twins"
            );
        }
    }
}

/// An unknown `CDEQ_SIMD` is reported and ignored, not an error.
#[test]
fn an_unknown_simd_level_is_reported_and_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), "");
    let o = train_at("sse9", &cfg, &dir.path().join("run"), "1");
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    assert!(
        e.contains("CDEQ_SIMD=\"sse9\"") && e.contains("ignored"),
        "{e}"
    );
}
