//! The `cdeq` binary end to end on real MNIST: configs refused with the key's name, bad
//! checkpoints refused without overwriting anything, eval / certify / predict / info output,
//! and exact resume after SIGKILL in the middle of an epoch.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn mnist() -> PathBuf {
    std::env::var_os("CDEQ_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/data"))
        .join("mnist")
}

fn cdeq(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cdeq"))
        .args(args)
        .env("XDG_CACHE_HOME", root().join("target/test-cache"))
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// A tiny MNIST config: 1,024 training and 512 test images, 2 epochs of 8 batches.
fn tiny_config(dir: &Path, extra: &str) -> PathBuf {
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
fn train_tiny(cfg: &Path, out: &Path) -> Output {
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

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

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

fn metrics(dir: &Path) -> Vec<serde_json::Value> {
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

#[test]
fn killed_run_resumes_to_the_same_metrics_and_weights() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), "checkpoint_every = 2\n");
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
    // The best checkpoint's accuracy is the best test accuracy that training recorded.
    let best = metrics(&full)
        .iter()
        .map(|r| r["test_accuracy"].as_f64().unwrap())
        .fold(0.0, f64::max);
    assert_eq!(v["accuracy"].as_f64().unwrap(), best, "{v}");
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
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["forward"].as_array().unwrap();
    assert_eq!(rows.len(), 9);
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
    let bw = v["backward"].as_array().unwrap();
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

/// Serves the files of `root` on a loopback port (a minimal HTTP/1.1 server for the test).
fn serve(root: PathBuf) -> String {
    use std::io::{BufRead, BufReader, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut s) = stream else { continue };
            let mut r = BufReader::new(s.try_clone().unwrap());
            let mut line = String::new();
            r.read_line(&mut line).unwrap();
            loop {
                let mut h = String::new();
                if r.read_line(&mut h).unwrap() == 0 || h == "\r\n" {
                    break;
                }
            }
            let name = line
                .split_whitespace()
                .nth(1)
                .unwrap_or("/")
                .trim_start_matches('/')
                .to_string();
            match std::fs::read(root.join(&name)) {
                Ok(body) => {
                    let _ = write!(
                        s,
                        "HTTP/1.1 200 OK\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                        body.len()
                    );
                    let _ = s.write_all(&body);
                }
                Err(_) => {
                    let _ = write!(
                        s,
                        "HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
                    );
                }
            }
        }
    });
    format!("http://{addr}")
}

#[test]
fn train_without_data_dir_downloads_into_the_cache() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let base = serve(mnist());
    let mut cfg_text = std::fs::read_to_string(tiny_config(dir.path(), "")).unwrap();
    cfg_text = cfg_text.replace("epochs = 2", "epochs = 1");
    let cfg = dir.path().join("one.toml");
    std::fs::write(&cfg, cfg_text).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_cdeq"))
        .args([
            "train",
            "--config",
            s(&cfg),
            "--out",
            s(&dir.path().join("run")),
            "--no-plots",
        ])
        .env("XDG_CACHE_HOME", &cache)
        .env("CDEQ_MNIST_URL", &base)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("downloading"), "{}", stderr(&o));
    for f in ["train-images-idx3-ubyte.gz", "t10k-labels-idx1-ubyte.gz"] {
        assert!(
            cache.join("contractive-deq/mnist").join(f).is_file(),
            "{f} not cached"
        );
    }
    assert!(dir.path().join("run/best/weights.safetensors").is_file());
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

/// The discrete-time MNIST model end to end: trained with certified forward iteration only,
/// every equilibrium within the certified tolerance, `eval` reports the bound, `certify`
/// checks the discrete-time LMI, and overrides are typed.
#[test]
fn discrete_time_model_trains_with_certified_forward_iteration_and_certifies() {
    let dir = tempfile::tempdir().unwrap();
    let base =
        std::fs::read_to_string(root().join("train/configs/mnist-quick-discrete.toml")).unwrap();
    let cfg = dir.path().join("disc.toml");
    std::fs::write(
        &cfg,
        base.replace("train_limit = 2048", "train_limit = 512")
            .replace("test_limit = 1024", "test_limit = 256"),
    )
    .unwrap();
    let out = dir.path().join("run");
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--data-dir",
        s(&mnist()),
        "--out",
        s(&out),
        "--no-plots",
        "--set",
        "model.deq.param.rho=0.8",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m = metrics(&out);
    assert!(
        m.iter()
            .all(|r| r["train_converged"] == 1.0 && r["test_converged"] == 1.0),
        "{m:?}"
    );
    assert!(
        m.iter()
            .all(|r| r["train_fallbacks"] == 0.0 || r["train_fallbacks"] == 0),
        "{m:?}"
    );
    let saved = std::fs::read_to_string(out.join("last/config.toml")).unwrap();
    assert!(
        saved.contains("rho = 0.8") && saved.contains("time = \"discrete\""),
        "{saved}"
    );
    let full = out.join("best");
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
    assert_eq!(v["converged"], 1.0);
    assert!(v["max_error_bound"].as_f64().unwrap() <= 1e-4, "{v}");
    assert_eq!(v["over_apriori"], 0);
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
    assert_eq!(v["certificate"], "fr_disc_mone");
    assert_eq!(v["samples"], 64);
    assert_eq!(v["failures"], 0);
    assert!(
        v["certified_rate"]["max"].as_f64().unwrap() <= 0.8 + 1e-6,
        "{v}"
    );
    assert!(v["p_conditioning"]["min"].as_f64().unwrap() > 0.0, "{v}");
    // Checking nothing is not a pass.
    let o = cdeq(&[
        "certify",
        "--checkpoint",
        s(&full),
        "--data-dir",
        s(&mnist()),
        "--limit",
        "0",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("no test sample"),
        "{}",
        stderr(&o)
    );
    // Overrides are checked like the file, with the override named.
    for (set, needle) in [
        ("model.deq.param.rhoo=0.5", "rhoo"),
        ("model.deq.param.rho=1.5", "rho"),
        ("model.deq.solver.method=newton", "newton"),
        ("novalue", "KEY=VALUE"),
    ] {
        let o = cdeq(&[
            "train",
            "--config",
            s(&cfg),
            "--out",
            s(&dir.path().join("x")),
            "--set",
            set,
        ]);
        let e = stderr(&o);
        assert!(
            !o.status.success() && e.contains(needle) && e.contains("--set"),
            "{set}: {e}"
        );
        assert_eq!(e.trim().lines().count(), 1, "one line: {e}");
    }
}

/// A fresh run never overwrites another run's files unless told to, a resume refuses a
/// different config and a corrupt optimizer file, and eval does not need the optimizer file.
#[test]
fn run_folders_are_protected_and_resume_is_exact_or_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), "");
    let data = mnist();
    let out = dir.path().join("run");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("metrics.jsonl"), "{\"epoch\": 1}\n").unwrap();
    let o = train_tiny(&cfg, &out);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("metrics.jsonl") && e.contains("--force"),
        "{e}"
    );
    let kept = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert_eq!(kept, "{\"epoch\": 1}\n");
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--data-dir",
        s(&data),
        "--out",
        s(&out),
        "--no-plots",
        "--max-steps",
        "3",
        "--force",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("last/state.json").is_file());
    // A best/ alone is protected too.
    let other = dir.path().join("other");
    std::fs::create_dir_all(other.join("best")).unwrap();
    let o = train_tiny(&cfg, &other);
    assert!(
        !o.status.success() && stderr(&o).contains("best"),
        "{}",
        stderr(&o)
    );
    // --resume with a different config is refused, naming the saved one; --set too.
    let changed = dir.path().join("changed.toml");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("lr = 1e-3", "lr = 2e-3");
    std::fs::write(&changed, text).unwrap();
    let o = cdeq(&[
        "train",
        "--resume",
        "--config",
        s(&changed),
        "--out",
        s(&out),
        "--data-dir",
        s(&data),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("config.toml"),
        "{}",
        stderr(&o)
    );
    let o = cdeq(&[
        "train",
        "--resume",
        "--out",
        s(&out),
        "--set",
        "optimizer.lr=2e-3",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--set"),
        "{}",
        stderr(&o)
    );
    // A corrupt optimizer file: resume refuses, eval does not care.
    std::fs::write(out.join("last/optimizer.safetensors"), b"not safetensors").unwrap();
    let resume = [
        "train",
        "--resume",
        "--out",
        s(&out),
        "--data-dir",
        s(&data),
        "--no-plots",
    ];
    let o = cdeq(&resume);
    assert!(
        !o.status.success() && stderr(&o).contains("optimizer"),
        "{}",
        stderr(&o)
    );
    let o = cdeq(&[
        "eval",
        "--checkpoint",
        s(&out.join("last")),
        "--data-dir",
        s(&data),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // An optimizer file without the moments: refused, not reset to zero.
    let empty: std::collections::HashMap<String, candle_core::Tensor> = Default::default();
    candle_core::safetensors::save(&empty, out.join("last/optimizer.safetensors")).unwrap();
    let o = cdeq(&resume);
    assert!(
        !o.status.success() && stderr(&o).contains("missing"),
        "{}",
        stderr(&o)
    );
}

/// A data set whose class count differs from the model's is refused up front, naming both.
#[test]
fn a_class_count_mismatch_is_named_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("folder");
    for split in ["train", "test"] {
        for c in 0..12 {
            let d = data.join(split).join(format!("class{c:02}"));
            std::fs::create_dir_all(&d).unwrap();
            image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([x as u8, y as u8, c as u8]))
                .save(d.join("0.png"))
                .unwrap();
        }
    }
    let cfg = root().join("train/configs/cifar10-quick.toml");
    let out = dir.path().join("run");
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--data-dir",
        s(&data),
        "--out",
        s(&out),
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("12 classes") && e.contains("model.classes is 10"),
        "{e}"
    );
    assert!(!out.join("last").exists());
}

/// Every state an interrupted checkpoint swap can leave on disk is recovered by `load`:
/// only the previous copy, only a complete new copy, an incomplete new copy beside the
/// previous one, and the normal state beside leftovers.
#[test]
fn an_interrupted_checkpoint_swap_is_recovered_at_every_point() {
    use contractive_deq_train::{checkpoint, config::TrainConfig};
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig::load(&root().join("train/configs/mnist-quick.toml")).unwrap();
    let (vm, _) = checkpoint::build(&cfg, &candle_core::Device::Cpu).unwrap();
    let state = |epoch: usize| checkpoint::RunState {
        epoch,
        batch: 0,
        step: 0,
        best_accuracy: 0.0,
        elapsed_seconds: 0.0,
        history: Vec::new(),
        partial: None,
        parameters: 1,
        classes: Vec::new(),
    };
    let last = dir.path().join("last");
    let (tmp, old) = (dir.path().join(".last.tmp"), dir.path().join(".last.old"));
    let opt = Default::default();
    let epoch = |p: &Path| {
        checkpoint::load(p, &candle_core::Device::Cpu)
            .unwrap()
            .state
            .epoch
    };
    checkpoint::save(&last, &vm, &opt, &cfg, &state(1)).unwrap();
    checkpoint::save(&last, &vm, &opt, &cfg, &state(2)).unwrap();
    assert_eq!(epoch(&last), 2);
    assert!(!tmp.exists() && !old.exists());
    // Crash after "last -> .last.old", before ".last.tmp -> last": the new copy is complete.
    checkpoint::save(&dir.path().join("scratch"), &vm, &opt, &cfg, &state(3)).unwrap();
    std::fs::rename(&last, &old).unwrap();
    std::fs::rename(dir.path().join("scratch"), &tmp).unwrap();
    std::fs::write(tmp.join(".complete"), b"").unwrap();
    assert_eq!(epoch(&last), 3);
    // The same with the new copy not yet marked complete: the previous copy.
    std::fs::remove_file(tmp.join(".complete")).unwrap();
    assert_eq!(epoch(&last), 2);
    // Only the previous copy.
    std::fs::remove_dir_all(&tmp).unwrap();
    assert_eq!(epoch(&last), 2);
    // A save from that state keeps a checkpoint and ends clean.
    checkpoint::save(&last, &vm, &opt, &cfg, &state(4)).unwrap();
    assert_eq!(epoch(&last), 4);
    assert!(!tmp.exists() && !old.exists());
    // The normal state beside leftovers: the final folder wins.
    checkpoint::save(&dir.path().join("scratch"), &vm, &opt, &cfg, &state(9)).unwrap();
    std::fs::rename(dir.path().join("scratch"), &old).unwrap();
    assert_eq!(epoch(&last), 4);
    // And a fresh run refuses a folder holding only leftovers.
    std::fs::remove_dir_all(&last).unwrap();
    let o = train_tiny(&tiny_config(dir.path(), ""), dir.path());
    assert!(
        !o.status.success() && stderr(&o).contains(".last.old"),
        "{}",
        stderr(&o)
    );
}

/// The checkpoint fuzz target's entry point on mutations of a real checkpoint's files and on
/// random bytes: `load` refuses or loads, never panics.
#[test]
fn checkpoint_loading_survives_random_and_mutated_bytes() {
    use contractive_deq_train::{checkpoint, config::TrainConfig};
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig::load(&root().join("train/configs/mnist-quick.toml")).unwrap();
    let (vm, _) = checkpoint::build(&cfg, &candle_core::Device::Cpu).unwrap();
    let st = checkpoint::RunState {
        epoch: 1,
        batch: 0,
        step: 3,
        best_accuracy: 0.5,
        elapsed_seconds: 1.0,
        history: Vec::new(),
        partial: None,
        parameters: 1,
        classes: Vec::new(),
    };
    let ck = dir.path().join("ck");
    checkpoint::save(&ck, &vm, &Default::default(), &cfg, &st).unwrap();
    let read = |f: &str| std::fs::read(ck.join(f)).unwrap();
    let (c, s, w) = (
        read("config.toml"),
        read("state.json"),
        read("weights.safetensors"),
    );
    let join = |c: &[u8], s: &[u8], w: &[u8]| [c, &[0xff], s, &[0xff], w].concat();
    checkpoint::fuzz_load(&join(&c, &s, &w));
    assert!(checkpoint::load(&ck, &candle_core::Device::Cpu).is_ok());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for k in 0..150 {
        let (mut c, mut s, mut w) = (c.clone(), s.clone(), w.clone());
        let target = match k % 3 {
            0 => &mut c,
            1 => &mut s,
            _ => &mut w,
        };
        // Header and small files get byte flips; the weights also get truncations.
        for _ in 0..rng.random_range(1..4) {
            let i = rng.random_range(0..target.len().min(4096));
            target[i] = rng.random();
        }
        if rng.random_bool(0.3) {
            let keep = rng.random_range(0..target.len());
            target.truncate(keep);
        }
        let c: Vec<u8> = c
            .into_iter()
            .map(|b| if b == 0xff { 0xfe } else { b })
            .collect();
        let s: Vec<u8> = s
            .into_iter()
            .map(|b| if b == 0xff { 0xfe } else { b })
            .collect();
        checkpoint::fuzz_load(&join(&c, &s, &w));
        let junk: Vec<u8> = (0..rng.random_range(0..200))
            .map(|_| rng.random())
            .collect();
        checkpoint::fuzz_load(&junk);
    }
}
