//! `cdeq` over two MPI ranks on loopback (feature `mpi`; needs Open MPI's `mpirun`):
//! `eval` and `certify` split the test samples over the ranks and report what one process
//! reports; `train` takes each batch's step over both ranks' shards, as one process takes it
//! (and resumes with another number of ranks); ranks that disagree stop with a clear error;
//! graph training over ranks is refused.
#![cfg(feature = "mpi")]

mod common;

use std::process::{Command, Output};

use common::{mnist, root, s, stderr};

/// `mpirun -np N cdeq ARGS...` (as root where the tests run as root), one thread a rank.
fn mpirun(np: usize, args: &[&str]) -> Output {
    let mut c = Command::new("mpirun");
    c.args([
        "-np",
        &np.to_string(),
        "--oversubscribe",
        "--bind-to",
        "none",
    ]);
    if is_root() {
        c.arg("--allow-run-as-root");
    }
    c.args(["-x", "RAYON_NUM_THREADS=1"])
        .arg(env!("CARGO_BIN_EXE_cdeq"))
        .args(args)
        .env("XDG_CACHE_HOME", root().join("target/test-cache"))
        .env("OMPI_MCA_btl", "self,vader")
        .output()
        .unwrap()
}

/// Whether the tests run as root (Open MPI refuses root without a flag).
fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .map(|s| {
            s.lines()
                .any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"))
        })
        .unwrap_or(false)
}

fn one(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cdeq"))
        .args(args)
        .env("XDG_CACHE_HOME", root().join("target/test-cache"))
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap()
}

/// The JSON report without its timings.
fn untimed(o: &Output) -> serde_json::Value {
    assert!(o.status.success(), "{}", stderr(o));
    let mut v: serde_json::Value = serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&o.stdout)));
    for k in ["images_per_s", "seconds_per_sample"] {
        if let Some(m) = v.as_object_mut() {
            m.remove(k);
        }
        if let Some(l) = v.get_mut("lipschitz").and_then(|l| l.as_object_mut()) {
            l.remove(k);
        }
    }
    v
}

#[test]
fn two_ranks_evaluate_and_certify_as_one_process() {
    let ck = root().join("results/mnist-discrete/best");
    let data = mnist();
    let eval = [
        "eval",
        "--checkpoint",
        s(&ck),
        "--data-dir",
        s(&data),
        "--json",
    ];
    let single = untimed(&one(&eval));
    let two = untimed(&mpirun(2, &eval));
    assert_eq!(single, two);
    assert!(single["samples"].as_u64().unwrap() > 0);
    // 140 samples: the limit falls inside the second batch (of 128), which rank 1 checks.
    let certify = [
        "certify",
        "--checkpoint",
        s(&ck),
        "--data-dir",
        s(&data),
        "--json",
        "--limit",
        "140",
        "--lipschitz",
    ];
    let single = untimed(&one(&certify));
    let two = untimed(&mpirun(2, &certify));
    assert_eq!(single, two);
    assert_eq!(two["samples"], 140);
    // The search, with its lines written (by rank 0 alone), as one process writes them.
    let dir = tempfile::tempdir().unwrap();
    let search = |out: &std::path::Path| {
        vec![
            "certify".to_string(),
            "--checkpoint".into(),
            s(&ck).into(),
            "--data-dir".into(),
            s(&data).into(),
            "--json".into(),
            "--search".into(),
            "--limit".into(),
            "140".into(),
            "--conditions".into(),
            "fr_disc_mone".into(),
            "--output".into(),
            s(out).into(),
        ]
    };
    let (o1, o2) = (dir.path().join("one.jsonl"), dir.path().join("two.jsonl"));
    let a1 = search(&o1);
    let a2 = search(&o2);
    let single = one(&a1.iter().map(String::as_str).collect::<Vec<_>>());
    let two = mpirun(2, &a2.iter().map(String::as_str).collect::<Vec<_>>());
    let timeless = |o: &Output| {
        let mut v = untimed(o);
        v.as_object_mut().unwrap().remove("seconds");
        for c in v["conditions"].as_array_mut().unwrap() {
            c.as_object_mut().unwrap().remove("seconds_per_sample");
        }
        v
    };
    assert_eq!(timeless(&single), timeless(&two));
    let lines = |p: &std::path::Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v.as_object_mut().unwrap().remove("seconds");
                v
            })
            .collect()
    };
    let (l1, l2) = (lines(&o1), lines(&o2));
    assert_eq!(l1.len(), 140);
    assert_eq!(l1, l2);
    // The solver study on 3 batches (the third a partial one), 3 of them with gradients.
    let solvers = [
        "solvers",
        "--checkpoint",
        s(&ck),
        "--data-dir",
        s(&data),
        "--json",
        "--limit",
        "300",
        "--grad-batches",
        "3",
        "--max-iter",
        "60",
    ];
    let study = |o: &Output| {
        let mut v = untimed(o);
        for part in ["forward", "backward"] {
            for row in v[part].as_array_mut().unwrap() {
                let row = row.as_object_mut().unwrap();
                row.remove("solve_seconds");
                row.remove("backward_seconds");
            }
        }
        v
    };
    let single = study(&one(&solvers));
    assert_eq!(single, study(&mpirun(2, &solvers)));
    assert!(single["backward"].as_array().unwrap().len() >= 5);
    // Its anytime-inference curve (rank 0 draws the plot).
    let png = dir.path().join("curve.png");
    let curve = [
        "solvers",
        "--checkpoint",
        s(&ck),
        "--data-dir",
        s(&data),
        "--json",
        "--limit",
        "200",
        "--max-iter",
        "8",
        "--budget-curve",
        s(&png),
    ];
    let single = untimed(&one(&curve));
    assert_eq!(single, untimed(&mpirun(2, &curve)));
    assert!(png.is_file());
}

#[test]
fn ranks_that_disagree_or_train_are_refused() {
    let ck = root().join("results/mnist-discrete/best");
    let data = mnist();
    // Two programs in one job (MPMD): the second rank's command line differs.
    let bin = env!("CARGO_BIN_EXE_cdeq");
    let mut c = Command::new("mpirun");
    c.args(["--oversubscribe", "--bind-to", "none"]);
    if is_root() {
        c.arg("--allow-run-as-root");
    }
    let o = c
        .args([
            "-np",
            "1",
            bin,
            "eval",
            "--checkpoint",
            s(&ck),
            "--data-dir",
            s(&data),
        ])
        .args([
            ":",
            "-np",
            "1",
            bin,
            "eval",
            "--checkpoint",
            s(&ck),
            "--data-dir",
            s(&data),
            "--json",
        ])
        .env("OMPI_MCA_btl", "self,vader")
        .output()
        .unwrap();
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("disagree on the command line"),
        "{e}"
    );
    // A graph's one batch is the whole graph: its training stays one process.
    let dir = tempfile::tempdir().unwrap();
    let o = mpirun(
        2,
        &[
            "train",
            "--config",
            s(&root().join("train/configs/cora-quick.toml")),
            "--out",
            s(&dir.path().join("run")),
        ],
    );
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("of a graph model run as one process"),
        "{e}"
    );
}

/// Every variable of the checkpoint at `dir`, in name order, as f64.
fn weights(dir: &std::path::Path) -> Vec<(String, Vec<f64>)> {
    let l = contractive_deq_train::checkpoint::load(dir, &candle_core::Device::Cpu).unwrap();
    let data = l.varmap.data().lock().unwrap();
    let mut v: Vec<(String, Vec<f64>)> = data
        .iter()
        .map(|(n, t)| {
            let x = t.as_tensor().flatten_all().unwrap();
            (
                n.clone(),
                x.to_dtype(candle_core::DType::F64)
                    .unwrap()
                    .to_vec1()
                    .unwrap(),
            )
        })
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The largest difference between two runs' final weights.
fn weight_gap(a: &std::path::Path, b: &std::path::Path) -> f64 {
    let (wa, wb) = (weights(&a.join("last")), weights(&b.join("last")));
    assert_eq!(wa.len(), wb.len());
    let mut gap = 0.0f64;
    for ((na, va), (nb, vb)) in wa.iter().zip(&wb) {
        assert_eq!(na, nb);
        for (x, y) in va.iter().zip(vb) {
            gap = gap.max((x - y).abs());
        }
    }
    gap
}

/// Two runs' epoch records agree: counts and accuracies exactly, losses to `rel`, mean
/// iteration counts to 1% (a sample may stop an iteration apart) and the proven error bounds
/// (the largest over the samples, computed from rounding-level residuals) to 5%.
fn same_records(a: &std::path::Path, b: &std::path::Path, rel: f64) {
    let (ra, rb) = (common::metrics(a), common::metrics(b));
    assert_eq!(ra.len(), rb.len());
    for (x, y) in ra.iter().zip(&rb) {
        for (k, va) in x.as_object().unwrap() {
            let vb = &y[k];
            let tol = if k.contains("loss") {
                rel
            } else if k.contains("steps") {
                1e-2
            } else if k.contains("bound") {
                5e-2
            } else {
                0.0
            };
            match (va.as_f64(), vb.as_f64()) {
                (Some(p), Some(q)) if tol > 0.0 => {
                    assert!((p - q).abs() <= tol * p.abs().max(1e-12), "{k}: {p} vs {q}")
                }
                _ => assert_eq!(va, vb, "{k}"),
            }
        }
    }
}

#[test]
fn two_ranks_train_as_one_process_and_resume_with_either() {
    let data = mnist();
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str| dir.path().join(name);
    // Dropout, warm starts, batch norm in every block, SGD with momentum (Adam's first steps
    // turn the rounding noise of zero gradients into whole steps: docs/distributed.md).
    let cfg = root().join("train/configs/mnist-quick-discrete.toml");
    let config: Vec<String> = [
        "--config",
        s(&cfg),
        "--data-dir",
        s(&data),
        "--no-plots",
        "--epochs",
        "2",
        "--set",
        "data.train_limit=1024",
        "--set",
        "data.test_limit=512",
        "--set",
        "train.warm_start=true",
        "--set",
        "optimizer={kind=\"sgd\",lr=0.05,momentum=0.9}",
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    let train = |out: &std::path::Path, extra: &[&str]| -> Vec<String> {
        let mut a = vec!["train".to_string(), "--out".into(), s(out).into()];
        a.extend(config.iter().cloned());
        a.extend(extra.iter().map(|e| e.to_string()));
        a
    };
    let resume = |out: &std::path::Path| -> Vec<String> {
        [
            "train",
            "--resume",
            "--no-plots",
            "--data-dir",
            s(&data),
            "--out",
            s(out),
        ]
        .iter()
        .map(|a| a.to_string())
        .collect()
    };
    let ok = |o: Output| assert!(o.status.success(), "{}", stderr(&o));
    let call = |np: usize, args: Vec<String>| {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        ok(if np == 1 { one(&a) } else { mpirun(np, &a) })
    };
    call(1, train(&run("one"), &[]));
    call(2, train(&run("two"), &[]));
    // Two ranks to the middle of the first epoch, then one process; and the other way round.
    call(2, train(&run("two-one"), &["--max-steps", "5"]));
    call(1, resume(&run("two-one")));
    call(1, train(&run("one-two"), &["--max-steps", "8"]));
    call(2, resume(&run("one-two")));
    for other in ["two", "two-one", "one-two"] {
        same_records(&run("one"), &run(other), 1e-6);
        let gap = weight_gap(&run("one"), &run(other));
        assert!(gap < 1e-6, "{other}: the weights differ by {gap:e}");
    }
    // Only rank 0 wrote: one metrics file with one line an epoch.
    assert_eq!(common::metrics(&run("two")).len(), 2);
}
