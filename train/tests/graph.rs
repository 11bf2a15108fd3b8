//! `cdeq` on graph configs end to end: train, resume, eval, certify (and its failure), bench,
//! JSON output, errors that name the file or field. Chains need no data; Cora is read from
//! the shared data where it is and skipped with a line otherwise.

mod common;

use std::io::Write as _;

use common::{cdeq, metrics, root, s, stderr};

fn quick() -> std::path::PathBuf {
    root().join("train/configs/chains-quick.toml")
}

/// `cdeq train --config chains-quick.toml --out OUT ARGS...`.
fn train_quick(out: &std::path::Path, args: &[&str]) -> std::process::Output {
    let config = quick();
    let mut all = vec!["train", "--config", s(&config), "--out", s(out)];
    all.extend_from_slice(args);
    cdeq(&all)
}

#[test]
fn a_graph_run_trains_resumes_evaluates_and_certifies() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = train_quick(&out, &["--epochs", "12"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("epoch 12/12") && err.contains("best validation epoch"),
        "{err}"
    );
    let lines = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 12);
    let rec: serde_json::Value = serde_json::from_str(lines.lines().last().unwrap()).unwrap();
    assert_eq!(rec["train_converged"], 1.0);
    assert!(rec["validation_accuracy"].is_number() && rec["test_accuracy"].is_number());

    // Resume to 20 epochs: the history continues.
    let o = cdeq(&["train", "--resume", "--out", s(&out), "--epochs", "20"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 20);
    assert!(stderr(&o).contains("epoch 13/20"), "{}", stderr(&o));

    let o = cdeq(&["eval", "--checkpoint", s(&out), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["test"]["nodes"], 200);
    assert_eq!(v["solve"]["status"][0], "converged");
    let bound = v["solve"]["error_bound"][0].as_f64().unwrap();
    assert!(bound <= 1e-4, "certified error {bound}");

    // Anytime inference: the certified bound at each budget, down to the tolerance.
    let png = dir.path().join("budget.png");
    let o = cdeq(&[
        "solvers",
        "--checkpoint",
        s(&out),
        "--budget-curve",
        s(&png),
        "--max-iter",
        "500",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(png.is_file());
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["budgets"].as_array().unwrap();
    let last = rows.last().unwrap();
    assert!(
        last["converged"] == 1.0 && last["max_error_bound"].as_f64().unwrap() <= 1e-4,
        "{rows:?}"
    );
    assert!(
        rows[0]["max_error_bound"].as_f64().unwrap() > 1e-4,
        "{rows:?}"
    );

    let o = cdeq(&["certify", "--checkpoint", s(&out)]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{text}{}", stderr(&o));
    assert!(
        text.contains("fr_disc_mone") && text.contains("result             certified"),
        "{text}"
    );

    // A certificate that cannot hold fails the command: a continuous-time model (which
    // needs A's spectrum in [0, 1]) checked on the GCN normalization of its graph.
    // (Its certified step is small: the iteration budget is raised to its a-priori bound.)
    let cts = dir.path().join("cts");
    let o = train_quick(
        &cts,
        &[
            "--epochs",
            "3",
            "--set",
            "model.deq.param.time=\"continuous\"",
            "--set",
            "model.deq.param.c=0.1",
            "--set",
            "data.normalization=\"shifted\"",
            "--set",
            "model.deq.solver.max_iter=40000",
            "--set",
            "model.deq.adjoint.max_iter=40000",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let o = cdeq(&["certify", "--checkpoint", s(&cts)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    assert!(String::from_utf8_lossy(&o.stdout).contains("P <= 4 (1 - c) Q"));
    let cfg_path = cts.join("best/config.toml");
    let text = std::fs::read_to_string(&cfg_path).unwrap();
    assert!(text.contains("normalization = \"shifted\""));
    std::fs::write(
        &cfg_path,
        text.replace("normalization = \"shifted\"", "normalization = \"gcn\""),
    )
    .unwrap();
    // The weights are bound to the config they were trained with: an edit is refused,
    // naming the key.
    let o = cdeq(&["certify", "--checkpoint", s(&cts)]);
    assert!(
        !o.status.success() && stderr(&o).contains("trained with (data.normalization)"),
        "{}",
        stderr(&o)
    );
    // Edited in both places (as if trained so), certify itself must refuse the spectrum.
    let state_path = cts.join("best/state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    let trained = state["trained_config"]
        .as_str()
        .unwrap()
        .replace("normalization = \"shifted\"", "normalization = \"gcn\"");
    state["trained_config"] = trained.into();
    std::fs::write(&state_path, state.to_string()).unwrap();
    let o = cdeq(&["certify", "--checkpoint", s(&cts)]);
    assert!(
        !o.status.success(),
        "a spectrum outside [0, 1] passed certify"
    );
    assert!(
        String::from_utf8_lossy(&o.stdout)
            .contains("the certificate needs A = A^T with its spectrum in [0, 1]"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert!(stderr(&o).contains("does not hold"), "{}", stderr(&o));

    // Directed chains (IGNN's): the discrete-time certificate needs only ||A||_2 <= 1, and
    // certify says which it checked; continuous time refuses a directed graph.
    let directed = dir.path().join("directed");
    let o = train_quick(&directed, &["--epochs", "3", "--set", "data.directed=true"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = cdeq(&["certify", "--checkpoint", s(&directed)]);
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{text}{}", stderr(&o));
    assert!(
        text.contains("directed, ||A||_2 proven <= 1.0000")
            && text.contains("needed: ||A||_2 <= 1"),
        "{text}"
    );
    let o = train_quick(
        &dir.path().join("directed-cts"),
        &[
            "--set",
            "data.directed=true",
            "--set",
            "model.deq.param.time=\"continuous\"",
            "--set",
            "model.deq.param.c=0.1",
        ],
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not symmetric"), "{}", stderr(&o));

    let o = cdeq(&["bench", "--config", s(&quick()), "--runs", "1", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["nodes"], 400);
    assert!(v["solve_seconds"].as_f64().unwrap() > 0.0);
}

#[test]
fn a_graph_run_is_reproduced_by_its_seed() {
    let dir = tempfile::tempdir().unwrap();
    let losses = |name: &str, seed: &str| -> Vec<f64> {
        let out = dir.path().join(name);
        let o = train_quick(&out, &["--epochs", "4", "--seed", seed]);
        assert!(o.status.success(), "{}", stderr(&o));
        std::fs::read_to_string(out.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                v["train_loss"].as_f64().unwrap()
            })
            .collect()
    };
    let a = losses("a", "3");
    assert_eq!(a.len(), 4);
    assert_eq!(a, losses("b", "3"), "the same seed gave another run");
    assert_ne!(a, losses("c", "4"), "another seed gave the same run");
}

#[test]
fn a_graph_run_in_the_one_loop_resumes_exactly_and_its_folder_is_guarded() {
    // A run stopped by --max-steps and resumed, twice, ends with the weights and records of
    // one unbroken run: with warm starts (the default; `last/` keeps them) and without.
    let dir = tempfile::tempdir().unwrap();
    for warm in ["true", "false"] {
        let set = format!("train.warm_start={warm}");
        let cold = ["--set", set.as_str(), "--epochs", "6"];
        let root = dir.path().join(format!("warm-{warm}"));
        let (full, parts) = (root.join("full"), root.join("parts"));
        let o = train_quick(&full, &cold);
        assert!(o.status.success(), "{}", stderr(&o));
        let mut args = cold.to_vec();
        args.extend(["--max-steps", "2"]);
        let o = train_quick(&parts, &args);
        assert!(o.status.success(), "{}", stderr(&o));
        let st: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(parts.join("last/state.json")).unwrap())
                .unwrap();
        assert_eq!(
            (st["step"].as_u64(), st["epoch"].as_u64()),
            (Some(2), Some(1)),
            "{st}"
        );
        for extra in [&["--max-steps", "3"][..], &[]] {
            let mut a = vec!["train", "--resume", "--out", s(&parts)];
            a.extend_from_slice(extra);
            let o = cdeq(&a);
            assert!(o.status.success(), "{}", stderr(&o));
        }
        let weights =
            |d: &std::path::Path| std::fs::read(d.join("last/weights.safetensors")).unwrap();
        assert!(
            weights(&full) == weights(&parts),
            "weights differ after two resumes"
        );
        assert_eq!(metrics(&full).len(), 6);
        assert_eq!(metrics(&full), metrics(&parts));
        assert_eq!(
            parts.join("last/equilibria.safetensors").is_file(),
            warm == "true"
        );
    }
    let dir = tempfile::tempdir().unwrap();

    // A fresh graph run is refused where any of a run's files is (the image runs' list),
    // and --force removes them.
    for leftover in ["best-ema", ".last.tmp", "curves.png", "metrics.jsonl"] {
        let out = dir
            .path()
            .join(format!("left-{}", leftover.trim_start_matches('.')));
        std::fs::create_dir_all(&out).unwrap();
        if leftover.contains('.') {
            std::fs::write(out.join(leftover), b"x").unwrap();
        } else {
            std::fs::create_dir_all(out.join(leftover)).unwrap();
        }
        let o = train_quick(&out, &["--epochs", "1"]);
        assert!(
            !o.status.success() && stderr(&o).contains(leftover) && stderr(&o).contains("--force"),
            "{leftover}: {}",
            stderr(&o)
        );
        let o = train_quick(&out, &["--epochs", "1", "--force"]);
        assert!(o.status.success(), "{leftover}: {}", stderr(&o));
        assert!(
            leftover == "metrics.jsonl" || !out.join(leftover).exists(),
            "{leftover}"
        );
    }
    // A resume with nothing to resume names the folder.
    let o = cdeq(&[
        "train",
        "--resume",
        "--config",
        s(&quick()),
        "--out",
        s(&dir.path().join("none")),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("none/last"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn graph_configs_are_checked_and_errors_named() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(quick()).unwrap();
    std::fs::write(&bad, text.replace("length = 10", "length = 10\nlenght = 3")).unwrap();
    let o = cdeq(&[
        "train",
        "--config",
        s(&bad),
        "--out",
        s(&dir.path().join("r")),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("bad.toml") && stderr(&o).contains("lenght"),
        "{}",
        stderr(&o)
    );

    let o = train_quick(&dir.path().join("r"), &["--set", "model.deq.param.rho=1.5"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("rho"), "{}", stderr(&o));

    // A continuous-time model on the GCN normalization: the spectrum it needs is named.
    let o = train_quick(
        &dir.path().join("r2"),
        &[
            "--set",
            "model.deq.param.time=\"continuous\"",
            "--set",
            "model.deq.param.c=0.1",
        ],
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("shifted"), "{}", stderr(&o));
    // With the shifted normalization it trains.
    let o = train_quick(
        &dir.path().join("r3"),
        &[
            "--epochs",
            "3",
            "--set",
            "model.deq.param.time=\"continuous\"",
            "--set",
            "model.deq.param.c=0.1",
            "--set",
            "data.normalization=\"shifted\"",
            // The continuous-time step makes gamma close to 1 (a-priori bound ~14,000
            // iterations): the adjoint is refused, not used, below its tolerance.
            "--set",
            "model.deq.solver.max_iter=20000",
            "--set",
            "model.deq.adjoint.max_iter=20000",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));

    let o = cdeq(&[
        "train",
        "--config",
        s(&root().join("train/configs/cora.toml")),
        "--out",
        s(&dir.path().join("r4")),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--data-dir"), "{}", stderr(&o));
    // Planetoid graphs are undirected.
    let o = cdeq(&[
        "train",
        "--config",
        s(&root().join("train/configs/cora.toml")),
        "--out",
        s(&dir.path().join("r5")),
        "--set",
        "data.directed=true",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("data.directed"), "{}", stderr(&o));
}

#[test]
fn cora_trains_from_the_raw_planetoid_files() {
    let dir = std::env::var_os("CDEQ_SHARED_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/data"))
        .join("planetoid");
    if !dir.join("raw/ind.cora.graph").is_file() {
        let _ = writeln!(
            std::io::stderr(),
            "skipped: cora_trains_from_the_raw_planetoid_files needs {}",
            dir.display()
        );
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cora");
    let o = cdeq(&[
        "train",
        "--config",
        s(&root().join("train/configs/cora-quick.toml")),
        "--data-dir",
        s(&dir),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = cdeq(&[
        "eval",
        "--checkpoint",
        s(&out),
        "--data-dir",
        s(&dir),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (
            v["train"]["nodes"].as_u64(),
            v["validation"]["nodes"].as_u64(),
            v["test"]["nodes"].as_u64()
        ),
        (Some(140), Some(500), Some(1000))
    );
    // The quick config's epochs reach well above chance (1/7).
    assert!(v["test"]["accuracy"].as_f64().unwrap() > 0.6, "{v}");
    let o = cdeq(&["certify", "--checkpoint", s(&out), "--data-dir", s(&dir)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
}

#[test]
fn citeseer_trains_from_the_raw_planetoid_files() {
    // CiteSeer as released: test.index has gaps (15 isolated nodes without rows).
    let dir = std::env::var_os("CDEQ_SHARED_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/data"))
        .join("planetoid");
    if !dir.join("raw/ind.citeseer.graph").is_file() {
        let _ = writeln!(
            std::io::stderr(),
            "skipped: citeseer_trains_from_the_raw_planetoid_files needs {}",
            dir.display()
        );
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("citeseer");
    let o = cdeq(&[
        "train",
        "--config",
        s(&root().join("train/configs/citeseer.toml")),
        "--data-dir",
        s(&dir),
        "--out",
        s(&out),
        "--epochs",
        "20",
        "--no-plots",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = cdeq(&[
        "eval",
        "--checkpoint",
        s(&out),
        "--data-dir",
        s(&dir),
        "--json",
        "--verify",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (
            v["train"]["nodes"].as_u64(),
            v["validation"]["nodes"].as_u64(),
            v["test"]["nodes"].as_u64()
        ),
        (Some(120), Some(500), Some(1000))
    );
    // 20 epochs reach well above chance (1/6).
    assert!(v["test"]["accuracy"].as_f64().unwrap() > 0.5, "{v}");
    assert_eq!(v["verify"]["exceeded"], 0, "{v}");
}

#[test]
fn graph_features_are_row_normalized_in_f64() {
    use contractive_deq_train::graph::{config::GraphTrainConfig, load_data};
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path();
    std::fs::write(p.join("edges.txt"), "0 1\n1 2\n").unwrap();
    std::fs::write(p.join("labels.txt"), "0\n1\n0\n").unwrap();
    std::fs::write(p.join("train.txt"), "0\n").unwrap();
    std::fs::write(p.join("validation.txt"), "1\n").unwrap();
    std::fs::write(p.join("test.txt"), "2\n").unwrap();
    // A row whose f32 sum overflows (3e38 + 3e38): normalized in f64 it is (0.5, 0.5).
    std::fs::write(p.join("features.txt"), "3e38 3e38\n1 3\n0 0\n").unwrap();
    let cfg = GraphTrainConfig::from_toml(
        "seed = 1\n[data]\ndataset = \"folder\"\nrow_normalize = true\n[model]\n[model.deq]\nm = 4\n[train]\nepochs = 1\n[optimizer]\nkind = \"adam\"\nlr = 0.01\n",
        "test",
    )
    .unwrap();
    let d = load_data(&cfg, Some(p), &candle_core::Device::Cpu).unwrap();
    let f: Vec<Vec<f32>> = d.features.to_vec2().unwrap();
    assert_eq!(f, vec![vec![0.5, 0.5], vec![0.25, 0.75], vec![0.0, 0.0]]);
}

#[test]
fn graph_sizes_are_checked_before_allocating() {
    let tmp = tempfile::tempdir().unwrap();
    let scale = root().join("train/configs/random-scale.toml");
    for (set, needle) in [
        ("data.nodes=100000000000", "data.nodes"),
        ("model.deq.m=1000000", "deq.m"),
    ] {
        let o = cdeq(&[
            "train",
            "--config",
            s(&scale),
            "--out",
            s(&tmp.path().join("o")),
            "--set",
            set,
        ]);
        let e = stderr(&o);
        assert!(
            !o.status.success() && e.contains(needle) && e.contains("GB"),
            "{set}: {e}"
        );
        assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
    }
    // A label of 2^32 - 1 in an edge-list folder: 2^32 classes for 3 nodes.
    let p = tmp.path().join("folder");
    std::fs::create_dir_all(&p).unwrap();
    std::fs::write(p.join("edges.txt"), "0 1\n1 2\n").unwrap();
    std::fs::write(p.join("labels.txt"), "0\n4294967295\n0\n").unwrap();
    for f in ["train.txt", "validation.txt", "test.txt"] {
        std::fs::write(p.join(f), "").unwrap();
    }
    let e = contractive_deq_datasets::graph::load_folder(&p, false)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("labels.txt") && e.contains("4294967296 classes"),
        "{e}"
    );
}

#[test]
fn pubmeds_config_trains_on_a_fixture_of_its_format() {
    // datasets/tests/fixtures/planetoid: PubMed's format (TF-IDF floats, int64 labels) with a
    // gap in test.index; train/configs/pubmed.toml run on it under the fixture's name.
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("pubtoy.toml");
    let text = std::fs::read_to_string(root().join("train/configs/pubmed.toml")).unwrap();
    std::fs::write(&cfg, text.replace("name = \"pubmed\"", "name = \"pubtoy\"")).unwrap();
    let data = root().join("datasets/tests/fixtures/planetoid");
    let out = tmp.path().join("run");
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--data-dir",
        s(&data),
        "--out",
        s(&out),
        "--epochs",
        "3",
        "--no-plots",
        "--set",
        "model.deq.m=8",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = cdeq(&[
        "eval",
        "--checkpoint",
        s(&out),
        "--data-dir",
        s(&data),
        "--json",
        "--verify",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (
            v["train"]["nodes"].as_u64(),
            v["validation"]["nodes"].as_u64(),
            v["test"]["nodes"].as_u64()
        ),
        (Some(3), Some(17), Some(9))
    );
    assert_eq!(v["verify"]["exceeded"], 0, "{v}");
}

#[test]
fn bench_measures_a_graph_checkpoint_from_its_weights() {
    // It was refused ("unknown variant chains"): bench read every checkpoint as an image one.
    let ck = root().join("results/chains/length-200/best");
    let o = cdeq(&["bench", "--checkpoint", s(&ck), "--runs", "1", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let b: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let o = cdeq(&["eval", "--checkpoint", s(&ck), "--json"]);
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // The trained weights, not the seeded initialization: the same solve as eval's.
    assert_eq!(b["solve_iterations"], e["solve"]["steps"][0], "{b}");
    assert_eq!(b["nodes"], 8000);
}

#[test]
fn a_graph_run_trains_with_the_jacobian_free_and_phantom_gradients_and_reports_their_bounds() {
    let dir = tempfile::tempdir().unwrap();
    for (gradient, steps) in [("jacobian_free", 1.0), ("phantom", 4.0)] {
        let out = dir.path().join(gradient);
        let set = format!("model.deq.gradient=\"{gradient}\"");
        let o = train_quick(
            &out,
            &[
                "--epochs",
                "3",
                "--set",
                &set,
                "--set",
                "model.deq.phantom.steps=4",
            ],
        );
        assert!(o.status.success(), "{gradient}: {}", stderr(&o));
        assert!(stderr(&o).contains("a priori"), "{}", stderr(&o));
        for r in metrics(&out) {
            assert_eq!(r["train_adjoint_steps"].as_f64(), Some(steps), "{r}");
            let apriori = r["train_adjoint_apriori_bound"].as_f64().unwrap();
            // chains-quick: rho = 0.9 and the certified step 1, so theta^k = 0.9^k.
            let theta_k = 0.9f64.powi(steps as i32);
            assert!(
                apriori >= theta_k && apriori < theta_k * (1.0 + 1e-12),
                "{r}"
            );
            let proven = r["train_adjoint_error_bound"].as_f64().unwrap();
            assert!(proven > 0.0 && proven.is_finite(), "{r}");
        }
    }
    // A gradient the graph layer cannot run is refused by name.
    let o = train_quick(
        &dir.path().join("direct"),
        &["--set", "model.deq.gradient=\"implicit_direct\""],
    );
    assert!(
        !o.status.success() && stderr(&o).contains("gradient"),
        "{}",
        stderr(&o)
    );
}
