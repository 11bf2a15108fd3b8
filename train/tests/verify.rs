//! `cdeq eval --verify` on the committed checkpoints whose solver is certified forward
//! iteration: every test sample's (every graph's) reported error bound against an f64
//! reference. The true error must never exceed the bound (issue 29).

mod common;

use common::*;

fn verify(args: &[&str]) -> serde_json::Value {
    let mut all = vec!["eval", "--verify", "--json"];
    all.extend_from_slice(args);
    let o = cdeq(&all);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["verify"]["exceeded"], 0, "{args:?}: {v}");
    let ratio = v["verify"]["worst_ratio"].as_f64().unwrap();
    assert!(ratio > 0.0 && ratio <= 1.0, "{args:?}: {v}");
    assert!(
        v["verify"]["max_reference_bound"].as_f64().unwrap() < 1e-9,
        "{v}"
    );
    v
}

#[test]
fn the_chains_checkpoint_bound_holds() {
    // Generated data: needs nothing outside the repository.
    let ck = root().join("results/chains/length-200/best");
    let v = verify(&["--checkpoint", s(&ck)]);
    assert_eq!(v["verify"]["samples"], 1);
}

#[test]
fn the_cora_checkpoint_bound_holds() {
    let data = shared().join("planetoid");
    if !data.join("raw/ind.cora.graph").is_file() {
        use std::io::Write as _;
        let _ = writeln!(
            std::io::stderr(),
            "skipped: the_cora_checkpoint_bound_holds needs {}",
            data.display()
        );
        return;
    }
    let ck = root().join("results/cora/best");
    verify(&["--checkpoint", s(&ck), "--data-dir", s(&data)]);
}

#[test]
fn the_discrete_mnist_checkpoint_bound_holds_on_every_test_sample() {
    let Some(data) = full_mnist("the_discrete_mnist_checkpoint_bound_holds_on_every_test_sample")
    else {
        return;
    };
    let ck = root().join("results/mnist-discrete/best");
    let v = verify(&["--checkpoint", s(&ck), "--data-dir", s(&data)]);
    assert_eq!(v["verify"]["samples"], 10000);
}
