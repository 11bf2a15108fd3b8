//! Non-finite or impossible weights are refused at load, naming the variable (issue 32,
//! class 1): a NaN or infinity in any variable of an image or graph checkpoint, a
//! batch-norm running variance below 0.

mod common;

use candle_core::{Device, Tensor};
use common::*;
use std::collections::HashMap;
use std::path::Path;

/// A copy of checkpoint `from` in `to` whose variable `name` has its first value set to `v`.
fn corrupted(from: &Path, to: &Path, name: &str, v: f32) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
    let path = to.join("weights.safetensors");
    let mut t: HashMap<String, Tensor> =
        candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let old = &t[name];
    let mut vals: Vec<f32> = old.flatten_all().unwrap().to_vec1().unwrap();
    vals[0] = v;
    let new = Tensor::from_vec(vals, old.shape(), &Device::Cpu).unwrap();
    t.insert(name.to_string(), new);
    candle_core::safetensors::save(&t, &path).unwrap();
}

fn refused(ck: &Path, extra: &[&str], needle: &str) {
    let mut args = vec!["eval", "--checkpoint", s(ck)];
    args.extend_from_slice(extra);
    let o = cdeq(&args);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains(needle), "{needle}: {e}");
    assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
}

#[test]
fn corrupt_weights_are_refused_naming_the_variable() {
    let tmp = tempfile::tempdir().unwrap();
    let image = root().join("results/mnist/best");
    let data = mnist();
    let d = ["--data-dir", s(&data)];
    for (name, v, what) in [
        ("head.weight", f32::NAN, "NaN"),
        ("head.bias", f32::INFINITY, "inf"),
        ("trunk.bn2.running_var", -1.0, "below 0"),
    ] {
        let ck = tmp.path().join(name);
        corrupted(&image, &ck, name, v);
        refused(&ck, &d, name);
        refused(&ck, &d, what);
    }
    // A graph checkpoint (generated data: needs nothing outside the repository).
    let graph = root().join("results/chains/length-200/best");
    let t =
        candle_core::safetensors::load(graph.join("weights.safetensors"), &Device::Cpu).unwrap();
    let readout = t.keys().find(|k| k.starts_with("readout")).unwrap().clone();
    let ck = tmp.path().join("graph");
    corrupted(&graph, &ck, &readout, f32::NAN);
    refused(&ck, &[], &readout);
}

#[test]
fn a_config_edited_after_training_is_refused_naming_the_key() {
    let tmp = tempfile::tempdir().unwrap();
    let ck = tmp.path().join("ck");
    std::fs::create_dir_all(&ck).unwrap();
    let from = root().join("results/mnist/best");
    for e in std::fs::read_dir(&from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), ck.join(e.file_name())).unwrap();
    }
    // The contraction rate keeps every shape and changes every result.
    let cfg = std::fs::read_to_string(ck.join("config.toml")).unwrap();
    assert!(cfg.contains("c = 0.01"), "{cfg}");
    std::fs::write(ck.join("config.toml"), cfg.replace("c = 0.01", "c = 0.2")).unwrap();
    let data = mnist();
    let o = cdeq(&["eval", "--checkpoint", s(&ck), "--data-dir", s(&data)]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("model.deq.param.c") && e.contains("trained with"),
        "{e}"
    );
    // Formatting alone (comments, blank lines) is not a change.
    std::fs::write(ck.join("config.toml"), format!("# a note\n\n{cfg}")).unwrap();
    let o = cdeq(&["eval", "--checkpoint", s(&ck), "--data-dir", s(&data)]);
    assert!(o.status.success(), "{}", stderr(&o));
}
