//! The `cdeq` binary end to end on real MNIST: configs refused with the key's name, bad
//! checkpoints refused without overwriting anything, eval / certify / predict / info output,
//! and exact resume after SIGKILL in the middle of an epoch.

mod common;

use common::*;
use std::process::Command;
use std::time::{Duration, Instant};

#[test]
fn config_errors_name_the_key_and_exit_nonzero() {
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(root().join("train/configs/mnist-quick.toml")).unwrap();
    for (edit, needle) in [
        (base.replace("[train]\n", "[train]\nepoch = 3\n"), "epoch"),
        (base.replace("c = 0.01", "c = 2.0"), "`c`"),
        (base.replace("r_max = 8.0", "r_max = -1.0"), "r_max"),
        (
            base.replace("method = \"anderson\"", "method = \"newton\""),
            "newton",
        ),
        (base.replace("lr = 1e-3", "lr = -1.0"), "optimizer.lr"),
        (
            base.replace("mean = [0.1307]", "mean = [0.1, 0.2]"),
            "data.mean",
        ),
        (base.replace("gamma = 0.5", "gamma = inf"), "schedule.gamma"),
        (
            base.replace("train_limit = 2048", "train_limit = 0"),
            "data.train_limit",
        ),
        (
            base.replace("image_size = 32", "image_size = 4294967296"),
            "image_size",
        ),
        (base.replace("n = 32\n", "n = 200000\n"), "deq.n"),
        (
            base.replace("validation = 256", "validation = 0"),
            "data.validation",
        ),
        (
            base.replace("validation = 256", "validation = 2048"),
            "data.validation",
        ),
        (base.replace("ema = 0.99", "ema = 1.0"), "train.ema"),
        (
            base.replace(
                "kind = \"step\"\nstep_size = 10\ngamma = 0.5",
                "kind = \"one_cycle\"\nmax_lr = inf\npeak_fraction = 0.5\nfinal_lr = 1e-4",
            ),
            "schedule.max_lr",
        ),
    ] {
        assert_ne!(edit, base, "the edit for {needle} must change the config");
        let p = dir.path().join("bad.toml");
        std::fs::write(&p, edit).unwrap();
        let o = cdeq(&["info", "--config", s(&p)]);
        assert!(!o.status.success());
        let e = stderr(&o);
        assert!(e.contains(needle), "expected {needle:?} in: {e}");
        assert!(e.starts_with("error: "), "{e}");
    }
    let o = cdeq(&["info", "--config", "no/such/file.toml"]);
    assert!(!o.status.success() && stderr(&o).contains("no/such/file.toml"));
}

#[test]
fn info_prints_the_reference_parameter_counts() {
    for (cfg, n) in [
        ("mnist.toml", "89474"),
        ("cifar10.toml", "134250"),
        ("cifar10-aug.toml", "134250"),
    ] {
        let o = cdeq(&[
            "info",
            "--config",
            s(&root().join("train/configs").join(cfg)),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(
            String::from_utf8_lossy(&o.stdout).contains(&format!("parameters: {n}")),
            "{cfg}"
        );
    }
}

fn anderson_has_no_bound(rows: &[serde_json::Value]) -> bool {
    rows.iter()
        .filter(|r| r["solver"].as_str().unwrap().starts_with("anderson"))
        .all(|r| r["max_error_bound"].is_null())
}

#[test]
fn killed_run_resumes_to_the_same_metrics_and_weights() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), "checkpoint_every = 2\n");
    let text = std::fs::read_to_string(&cfg).unwrap();
    assert!(text.contains("validation = 256") && text.contains("ema = 0.99"));
    let (full, killed) = (dir.path().join("full"), dir.path().join("killed"));
    let o = train_tiny(&cfg, &full);
    assert!(o.status.success(), "{}", stderr(&o));

    // Start the same run and SIGKILL it once a mid-epoch checkpoint of epoch 2 exists.
    let mut child = Command::new(env!("CARGO_BIN_EXE_cdeq"))
        .args([
            "train",
            "--config",
            s(&cfg),
            "--data-dir",
            s(&mnist()),
            "--out",
            s(&killed),
            "--no-plots",
        ])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    loop {
        if let Ok(text) = std::fs::read_to_string(killed.join("last/state.json")) {
            let st: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
            if st["epoch"] == 1 && st["batch"].as_u64().unwrap_or(0) >= 2 {
                break;
            }
        }
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "no mid-epoch checkpoint appeared"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(killed.join("last/state.json")).unwrap())
            .unwrap();
    assert_eq!(st["epoch"], 1, "killed in the middle of epoch 2");
    let o = cdeq(&[
        "train",
        "--resume",
        "--out",
        s(&killed),
        "--data-dir",
        s(&mnist()),
        "--no-plots",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(metrics(&full), metrics(&killed));
    assert_eq!(metrics(&full).len(), 2);
    let wa = std::fs::read(full.join("last/weights.safetensors")).unwrap();
    let wb = std::fs::read(killed.join("last/weights.safetensors")).unwrap();
    assert!(wa == wb, "weights differ after resume");
    let ea = std::fs::read(full.join("last/ema.safetensors")).unwrap();
    assert!(
        ea != wa && ea == std::fs::read(killed.join("last/ema.safetensors")).unwrap(),
        "weight average differs after resume"
    );

    // A second train into the same folder without --resume is refused, nothing overwritten.
    let o = train_tiny(&cfg, &full);
    assert!(
        !o.status.success() && stderr(&o).contains("--resume"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read(full.join("last/weights.safetensors")).unwrap(),
        wa
    );

    // eval / certify / predict on the checkpoint.
    let o = cdeq(&[
        "eval",
        "--checkpoint",
        s(&full),
        "--data-dir",
        s(&mnist()),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["samples"], 512);
    // best/ is the epoch of the best validation accuracy (ties: the lower validation loss,
    // then the first), evaluated on the test set.
    let chosen = |key: &str, loss_key: Option<&str>, test_key: &str| {
        let m = metrics(&full);
        let mut pick = &m[0];
        for r in &m {
            let (a, b) = (r[key].as_f64().unwrap(), pick[key].as_f64().unwrap());
            let lower = |r: &serde_json::Value| loss_key.map(|k| r[k].as_f64().unwrap());
            if a > b || (a == b && lower(r) < lower(pick)) {
                pick = r;
            }
        }
        pick[test_key].as_f64().unwrap()
    };
    let best = chosen(
        "validation_accuracy",
        Some("validation_loss"),
        "test_accuracy",
    );
    assert_eq!(v["accuracy"].as_f64().unwrap(), best, "{v}");
    // best-ema/ holds the average's weights, chosen on its validation accuracy (the first
    // of a tie: the average's loss is not recorded).
    let ema_best = chosen("ema_validation_accuracy", None, "ema_test_accuracy");
    let o = cdeq(&[
        "eval",
        "--checkpoint",
        s(&full.join("best-ema")),
        "--data-dir",
        s(&mnist()),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(e["accuracy"].as_f64().unwrap(), ema_best, "{e}");
    let trace: u64 = (0..10)
        .map(|i| v["confusion"][i][i].as_u64().unwrap())
        .sum();
    assert_eq!(trace as f64 / 512.0, best);
    assert!(v["converged"].as_f64().unwrap() > 0.99, "{v}");
    assert!(v["loss"].as_f64().unwrap().is_finite());
    let o = cdeq(&[
        "certify",
        "--checkpoint",
        s(&full),
        "--data-dir",
        s(&mnist()),
        "--json",
        "--limit",
        "64",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["samples"], 64);
    assert_eq!(v["failures"], 0);
    assert!(v["max_eigenvalue"].as_f64().unwrap() <= 1e-9, "{v}");

    // The solver study: every forward solver on the same equilibria, both backward modes.
    let o = cdeq(&[
        "solvers",
        "--checkpoint",
        s(&full),
        "--data-dir",
        s(&mnist()),
        "--json",
        "--limit",
        "256",
        "--grad-batches",
        "1",
        "--max-iter",
        "300",
        "--searched-certificate",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["forward"].as_array().unwrap();
    assert_eq!(rows.len(), 12);
    // The searched certificate: every sample within its certified tolerance and its a-priori
    // bound.
    let searched = rows
        .iter()
        .find(|r| r["solver"].as_str().unwrap().contains("searched"))
        .unwrap();
    assert_eq!(searched["converged"].as_f64(), Some(1.0), "{searched}");
    assert_eq!(searched["within_apriori"].as_f64(), Some(1.0), "{searched}");
    assert!(
        searched["max_error_bound"].as_f64().unwrap() <= 1e-4,
        "{searched}"
    );
    // The certified row carries its bounds; the others prove nothing and say so.
    let certified = rows
        .iter()
        .find(|r| r["solver"].as_str().unwrap().starts_with("certified"))
        .unwrap();
    assert!(certified["within_apriori"].is_number(), "{certified}");
    assert!(anderson_has_no_bound(rows));
    let anderson = rows
        .iter()
        .find(|r| r["solver"].as_str().unwrap().starts_with("anderson"))
        .unwrap();
    assert!(
        anderson["converged"].as_f64().unwrap() >= 0.99,
        "{anderson}"
    );
    // Converged solvers agree on the predictions.
    let accs: Vec<f64> = rows
        .iter()
        .filter(|r| r["converged"].as_f64().unwrap() == 1.0)
        .map(|r| r["accuracy"].as_f64().unwrap())
        .collect();
    assert!(
        accs.len() >= 2 && accs.iter().all(|a| (a - accs[0]).abs() < 0.01),
        "{rows:?}"
    );
    // Broyden's rows: limited memory, each on its own, on the same equilibria.
    let broyden: Vec<_> = rows
        .iter()
        .filter(|r| r["solver"].as_str().unwrap().starts_with("broyden"))
        .collect();
    assert_eq!(broyden.len(), 2, "{rows:?}");
    // (On a continuous-time model undamped steps may diverge: the damped start converges.)
    assert!(
        broyden
            .iter()
            .any(|r| r["converged"].as_f64().unwrap() >= 0.99),
        "{broyden:?}"
    );
    let bw = v["backward"].as_array().unwrap();
    // A continuous-time model: the certified adjoint is refused, and the study says why;
    // the iterative mode runs with Anderson and with Broyden on the adjoint problem; the
    // Jacobian-free and phantom rows run too (their bounds are weak on this certificate).
    assert_eq!(bw.len(), 5, "{bw:?}");
    assert_eq!(bw[3]["mode"], "jacobian_free", "{bw:?}");
    assert!(
        bw[4]["mode"].as_str().unwrap().starts_with("phantom"),
        "{bw:?}"
    );
    assert!(
        bw[2]["mode"].as_str().unwrap().contains("broyden")
            && bw[2]["relative_difference"].as_f64().unwrap() < 1e-3,
        "{bw:?}"
    );
    assert!(
        v["skipped"][0]
            .as_str()
            .unwrap()
            .starts_with("implicit_certified"),
        "{v}"
    );
    assert_eq!(bw[0]["relative_difference"].as_f64().unwrap(), 0.0);
    assert!(
        bw[1]["relative_difference"].as_f64().unwrap() < 1e-3,
        "{bw:?}"
    );

    // predict: a real test image written as PNG.
    let split = contractive_deq_datasets::idx::load_mnist(&mnist()).unwrap();
    let img = image::GrayImage::from_raw(28, 28, split.test.image(0).to_vec()).unwrap();
    let png = dir.path().join("seven.png");
    img.save(&png).unwrap();
    let o = cdeq(&["predict", "--checkpoint", s(&full), "--json", s(&png)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let probs: Vec<f64> = v[0]["probabilities"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_f64().unwrap())
        .collect();
    assert_eq!(probs.len(), 10);
    assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-4);
}

#[test]
fn bad_checkpoints_and_data_folders_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let o = cdeq(&["eval", "--checkpoint", s(&dir.path().join("missing"))]);
    assert!(
        !o.status.success() && stderr(&o).contains("does not exist"),
        "{}",
        stderr(&o)
    );
    // An incomplete checkpoint.
    let ck = dir.path().join("ck");
    std::fs::create_dir_all(&ck).unwrap();
    std::fs::copy(
        root().join("train/configs/mnist-quick.toml"),
        ck.join("config.toml"),
    )
    .unwrap();
    let o = cdeq(&["eval", "--checkpoint", s(&ck)]);
    assert!(
        !o.status.success() && stderr(&o).contains("weights.safetensors is missing"),
        "{}",
        stderr(&o)
    );
    // Corrupt weights.
    std::fs::write(ck.join("weights.safetensors"), b"garbage").unwrap();
    std::fs::write(ck.join("state.json"), b"{}").unwrap();
    let o = cdeq(&["eval", "--checkpoint", s(&ck)]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("weights") && e.lines().count() == 1,
        "{e}"
    );
    // A data folder without the files.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let cfg = tiny_config(dir.path(), "");
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--data-dir",
        s(&empty),
        "--out",
        s(&dir.path().join("run")),
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("train-images-idx3-ubyte"),
        "{e}"
    );
    assert!(!dir.path().join("run/last").exists());
}

#[test]
fn a_second_trainer_in_the_same_folder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), "");
    let out = dir.path().join("run");
    std::fs::create_dir_all(&out).unwrap();
    // Holds the folder's lock as a running trainer does.
    let held = std::fs::File::create(out.join(".lock")).unwrap();
    held.try_lock().unwrap();
    let o = train_tiny(&cfg, &out);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("in use by another `cdeq train`") && e.contains(".lock"),
        "{e}"
    );
    assert!(!out.join("last").exists() && !out.join("metrics.jsonl").exists());
    // Released, the folder is free again.
    drop(held);
    let o = train_tiny(&cfg, &out);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("last/state.json").is_file());
    // Resuming a run that is still being trained is refused too, and changes nothing.
    let before = std::fs::read(out.join("last/state.json")).unwrap();
    let held = std::fs::File::create(out.join(".lock")).unwrap();
    held.try_lock().unwrap();
    let o = cdeq(&[
        "train",
        "--resume",
        "--epochs",
        "3",
        "--out",
        s(&out),
        "--data-dir",
        s(&mnist()),
        "--no-plots",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("in use"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(out.join("last/state.json")).unwrap(), before);
}

/// `cdeq bench --checkpoint` measures from the checkpoint's weights (its solver statistics
/// differ from the seeded initialization's, which are deterministic), with the checkpoint's
/// config by default; weights that do not fit the given config are a one-line error.
#[test]
fn bench_from_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), "");
    let run = dir.path().join("run");
    let o = train_tiny(&cfg, &run);
    assert!(o.status.success(), "{}", stderr(&o));
    let data = mnist();
    let bench = |extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "bench",
            "--data-dir",
            s(&data),
            "--warmup",
            "1",
            "--steps",
            "2",
            "--runs",
            "1",
            "--json",
        ];
        args.extend_from_slice(extra);
        let o = cdeq(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let init = bench(&["--config", s(&cfg)]);
    let trained = bench(&["--checkpoint", s(&run)]);
    for r in [&init, &trained] {
        assert!(r["train_images_per_s"].as_f64().unwrap() > 0.0, "{r}");
        assert!(r["eval_images_per_s"].as_f64().unwrap() > 0.0, "{r}");
        // Peak memory: a step's own share is part of the process's peak, and is not 0
        // (Linux: the test machines).
        let (peak, step) = (
            r["train_peak_rss_bytes"].as_u64().unwrap(),
            r["train_step_memory_bytes"].as_u64().unwrap(),
        );
        assert!(step > 0 && step < peak, "{r}");
    }
    assert_ne!(
        init["mean_solver_steps"], trained["mean_solver_steps"],
        "the same solver statistics: were the weights loaded?"
    );
    let o = cdeq(&[
        "bench",
        "--config",
        s(&root().join("train/configs/cifar10.toml")),
        "--checkpoint",
        s(&run),
        "--data-dir",
        s(&mnist()),
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("no weights that fit") && e.lines().count() == 1,
        "{e}"
    );
}

#[test]
fn the_cifar10_fixture_trains_and_evaluates_end_to_end() {
    // The JPEG image-folder fixture (30 training, 20 test images), so that a fresh clone runs
    // the CIFAR-10 path too: one epoch with a validation split and a weight average.
    let dir = tempfile::tempdir().unwrap();
    let data = root().join("tests/fixtures/cifar10");
    let out = dir.path().join("run");
    let o = cdeq(&[
        "train",
        "--config",
        s(&root().join("train/configs/cifar10-aug-quick.toml")),
        "--data-dir",
        s(&data),
        "--out",
        s(&out),
        "--no-plots",
        "--set",
        "data.validation=10",
        "--set",
        "train.batch_size=8",
        "--set",
        r#"data.classes=["plane","car","bird","cat","deer","dog","frog","horse","ship","lorry"]"#,
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m = metrics(&out);
    assert_eq!(m.len(), 1);
    for key in [
        "validation_accuracy",
        "ema_validation_accuracy",
        "ema_test_accuracy",
    ] {
        assert!(m[0][key].is_number(), "{key}: {}", m[0]);
    }
    assert!(
        stderr(&o).contains("on 20 images") && stderr(&o).contains("10 held-out"),
        "{}",
        stderr(&o)
    );
    for ck in ["best", "best-ema"] {
        let o = cdeq(&[
            "eval",
            "--checkpoint",
            s(&out.join(ck)),
            "--data-dir",
            s(&data),
            "--json",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(v["samples"], 20);
        // The config's class names, stored in the checkpoint.
        assert_eq!(
            (v["classes"][0].as_str(), v["classes"][9].as_str()),
            (Some("plane"), Some("lorry"))
        );
    }
}

#[test]
fn training_on_the_tensor_ops_alone_matches_the_cpu_kernels() {
    // The path every other device takes (`--tensor-ops`: no CPU kernel, host loop or in-place
    // optimizer), end to end through `cdeq train`: the same losses to rounding, step by step.
    // (Weights are not compared: Adam's first steps are about sign(g) for every element, so
    // rounding flips the step of elements whose gradient is near 0.)
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), "");
    let data = mnist();
    let run = |name: &str, steps: u64, ops: bool| {
        let out = dir.path().join(format!("{name}{steps}"));
        let steps = steps.to_string();
        let mut args = vec![
            "train",
            "--config",
            s(&cfg),
            "--data-dir",
            s(&data),
            "--out",
            s(&out),
            "--no-plots",
            "--max-steps",
            &steps,
        ];
        if ops {
            args.push("--tensor-ops");
        }
        let o = cdeq(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        let st: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("last/state.json")).unwrap())
                .unwrap();
        let p = &st["partial"];
        (
            p["loss_sum"].as_f64().unwrap(),
            p["correct"].as_u64().unwrap(),
        )
    };
    let mut before = 0.0;
    for steps in 1..=3 {
        let (fast, ops) = (run("fast", steps, false), run("ops", steps, true));
        // The loss of step k alone (the sums accumulate over the steps).
        let (lf, lo) = (fast.0 - before, ops.0 - before);
        before = fast.0;
        assert!(
            (lf - lo).abs() <= 1e-4 * lf.abs(),
            "step {steps}: loss {lf} vs {lo}"
        );
        assert_eq!(fast.1, ops.1, "step {steps}: correct predictions");
    }
}

#[test]
fn device_choice_is_checked_and_cuda_says_how_to_build_it() {
    let cfg = root().join("train/configs/mnist-quick.toml");
    let o = cdeq(&["info", "--device", "cpu", "--config", s(&cfg)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = cdeq(&["info", "--device", "tpu", "--config", s(&cfg)]);
    assert!(
        !o.status.success() && stderr(&o).contains("expected cpu, cuda or cuda:N"),
        "{}",
        stderr(&o)
    );
    if !cfg!(feature = "cuda") {
        let o = cdeq(&["info", "--device", "cuda:1", "--config", s(&cfg)]);
        let e = stderr(&o);
        assert!(
            !o.status.success() && e.contains("--features cuda") && e.starts_with("error: "),
            "{e}"
        );
    }
}
