//! Configs: every shipped config parses, validates and survives a round trip through the TOML
//! that checkpoints store (including an unbounded r_max).

use std::path::PathBuf;

use contractive_deq_train::config::TrainConfig;

fn configs() -> Vec<PathBuf> {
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
