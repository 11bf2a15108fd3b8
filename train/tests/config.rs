//! Configs: every shipped config parses, validates and survives a round trip through the TOML
//! that checkpoints store (including an unbounded r_max).

use std::path::PathBuf;

use contractive_deq_train::config::TrainConfig;
use contractive_deq_train::graph::config::{is_graph_config, GraphTrainConfig};

/// The image configs (the graph configs are checked by `graph_configs_round_trip`).
fn configs() -> Vec<PathBuf> {
    all_configs()
        .into_iter()
        .filter(|p| !is_graph_config(p).unwrap())
        .collect()
}

fn all_configs() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn shipped_configs_round_trip() {
    let all = configs();
    assert!(all.len() >= 6, "{all:?}");
    for p in all {
        let cfg = TrainConfig::load(&p).unwrap();
        let again = TrainConfig::from_toml(&cfg.to_toml().unwrap(), "round trip").unwrap();
        assert_eq!(cfg, again, "{}", p.display());
        let mut unbounded = cfg.clone();
        unbounded.model.deq.param.r_max = f64::INFINITY;
        let back = TrainConfig::from_toml(&unbounded.to_toml().unwrap(), "round trip").unwrap();
        assert_eq!(back.model.deq.param.r_max, f64::INFINITY);
    }
}

#[test]
fn graph_configs_round_trip() {
    let graphs: Vec<PathBuf> = all_configs()
        .into_iter()
        .filter(|p| is_graph_config(p).unwrap())
        .collect();
    assert!(graphs.len() >= 5, "{graphs:?}");
    for p in graphs {
        let cfg = GraphTrainConfig::load(&p).unwrap();
        let again = GraphTrainConfig::from_toml(&cfg.to_toml().unwrap(), "round trip").unwrap();
        assert_eq!(cfg, again, "{}", p.display());
        // An image loader names the problem instead of misreading a graph config.
        let e = TrainConfig::load(&p).unwrap_err().to_string();
        assert!(e.contains(&p.display().to_string()), "{e}");
    }
}

#[test]
fn quick_configs_are_small() {
    for p in configs()
        .into_iter()
        .filter(|p| p.to_string_lossy().contains("quick"))
    {
        let cfg = TrainConfig::load(&p).unwrap();
        assert!(
            cfg.data.train_limit.unwrap() <= 4096 && cfg.train.epochs <= 1,
            "{}",
            p.display()
        );
    }
}

#[test]
fn configs_of_earlier_versions_load_and_unknown_keys_still_do_not() {
    // Checkpoints written before the backend switch hold `fast_kernels = true` twice.
    let p = configs()
        .into_iter()
        .find(|p| p.ends_with("mnist.toml"))
        .unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    let old = text
        .replace("[model.deq]\n", "fast_kernels = true\n\n[model.deq]\n")
        .replace(
            "init_scale = 0.01\n",
            "init_scale = 0.01\nfast_kernels = true\n",
        );
    assert_eq!(old.matches("fast_kernels").count(), 2);
    let cfg = TrainConfig::from_toml(&old, "old").unwrap();
    assert_eq!(cfg, TrainConfig::load(&p).unwrap());
    let bad = text.replace(
        "init_scale = 0.01\n",
        "init_scale = 0.01\nfast_kernel = true\n",
    );
    let e = TrainConfig::from_toml(&bad, "bad.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.toml") && e.contains("fast_kernel"), "{e}");
}

#[test]
fn overrides_are_validated_together_in_either_order() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs");
    let cfg = TrainConfig::load(&dir.join("mnist-discrete.toml")).unwrap();
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    // A smaller training set with a validation share that fits it, in either order.
    for sets in [
        s(&["data.train_limit=1000", "data.validation=100"]),
        s(&["data.validation=100", "data.train_limit=1000"]),
    ] {
        let c = cfg.with_overrides(&sets).unwrap();
        assert_eq!(
            (c.data.train_limit, c.data.validation),
            (Some(1000), Some(100))
        );
    }
    // What does not fit is refused, naming the overrides.
    let e = cfg
        .with_overrides(&s(&["data.train_limit=1000"]))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("data.validation") && e.contains("--set data.train_limit=1000"),
        "{e}"
    );
}
