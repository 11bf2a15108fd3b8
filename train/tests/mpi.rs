//! `cdeq` over two MPI ranks on loopback (feature `mpi`; needs Open MPI's `mpirun`):
//! `eval` and `certify` split the test samples over the ranks and report what one process
//! reports; ranks that disagree stop with a clear error; training over ranks is refused.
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
    let dir = tempfile::tempdir().unwrap();
    let o = mpirun(
        2,
        &[
            "train",
            "--config",
            s(&root().join("train/configs/mnist-quick-discrete.toml")),
            "--data-dir",
            s(&data),
            "--out",
            s(&dir.path().join("run")),
        ],
    );
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("several MPI ranks"),
        "{e}"
    );
}
