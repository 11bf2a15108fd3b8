//! The discrete-time model through `cdeq`: certified training, eval and certify.

mod common;

use common::*;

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
    // The certified adjoint is counted: solved directly, every sample's bound proven within
    // its tolerance, so no iteration step, and the largest proven bound is reported.
    assert!(
        m.iter().all(|r| r["train_adjoint_steps"] == 0.0
            && r["train_adjoint_unconverged"] == 0.0
            && r["train_adjoint_error_bound"].as_f64().unwrap() <= 1e-5),
        "{m:?}"
    );
    // An adjoint that cannot meet its tolerance (here the iterative one, with a budget of
    // 2 steps: the certified one meets it directly) is an error past the configured share...
    let short = [
        "--set",
        "model.deq.gradient=\"implicit_iterative\"",
        "--set",
        "model.deq.adjoint.method=\"forward_iteration\"",
        "--set",
        "model.deq.adjoint.max_iter=2",
    ];
    let data = mnist();
    let run = |extra: &[&str], out: &std::path::Path| {
        let mut args = vec![
            "train",
            "--config",
            s(&cfg),
            "--data-dir",
            s(&data),
            "--out",
            s(out),
            "--no-plots",
            "--max-steps",
            "2",
        ];
        args.extend_from_slice(extra);
        cdeq(&args)
    };
    let o = run(&short, &dir.path().join("short"));
    assert!(
        !o.status.success() && stderr(&o).contains("adjoint solve stopped above its tolerance"),
        "{}",
        stderr(&o)
    );
    // ... and counted in the training line when the share allows it.
    let mut allowed = short.to_vec();
    allowed.extend_from_slice(&["--set", "train.max_unconverged_adjoint=1", "--epochs", "1"]);
    let o = run(&allowed[..], &dir.path().join("allowed"));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("unconverged"), "{}", stderr(&o));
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
    // W(u) as the model computes it (f32) is proven with the configured margin: without it
    // 11 of these 64 samples were not (a computed eigenvalue up to +2.4e-8 relative).
    assert!(v["margin"]["min"].as_f64().unwrap() > 1e-6, "{v}");
    // The reported bounds against an f64 reference, every test sample.
    let o = cdeq(&[
        "eval",
        "--checkpoint",
        s(&full),
        "--data-dir",
        s(&mnist()),
        "--json",
        "--verify",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["verify"]["samples"], 256, "{v}");
    assert_eq!(v["verify"]["exceeded"], 0, "{v}");
    let ratio = v["verify"]["worst_ratio"].as_f64().unwrap();
    assert!(ratio > 0.0 && ratio <= 1.0, "{v}");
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
        // The continuous-time certificate does not make the certified adjoint converge.
        ("model.deq.param.time=\"continuous\"", "implicit_certified"),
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

/// The Jacobian-free and phantom gradients through `cdeq`: a run trains with each and
/// records its bounds (a priori 0.8^k at rho = 0.8), and `cdeq solvers` compares them with
/// the implicit gradient on the trained model.
#[test]
fn the_jacobian_free_and_phantom_gradients_train_and_report_their_bounds() {
    let dir = tempfile::tempdir().unwrap();
    let base =
        std::fs::read_to_string(root().join("train/configs/mnist-quick-discrete.toml")).unwrap();
    let cfg = dir.path().join("disc.toml");
    std::fs::write(
        &cfg,
        base.replace("train_limit = 2048", "train_limit = 512")
            .replace("test_limit = 1024", "test_limit = 128"),
    )
    .unwrap();
    let data = mnist();
    for (gradient, steps) in [("jacobian_free", 1), ("phantom", 3)] {
        let out = dir.path().join(gradient);
        let set = format!("model.deq.gradient=\"{gradient}\"");
        let o = cdeq(&[
            "train",
            "--config",
            s(&cfg),
            "--data-dir",
            s(&data),
            "--out",
            s(&out),
            "--no-plots",
            "--epochs",
            "1",
            "--set",
            "model.deq.param.rho=0.8",
            "--set",
            &set,
            "--set",
            "model.deq.phantom.steps=3",
        ]);
        assert!(o.status.success(), "{gradient}: {}", stderr(&o));
        assert!(stderr(&o).contains("a priori"), "{}", stderr(&o));
        let r = &metrics(&out)[0];
        assert_eq!(r["train_adjoint_steps"].as_f64(), Some(steps as f64), "{r}");
        let apriori = r["train_adjoint_apriori_bound"].as_f64().unwrap();
        let theta_k = 0.8f64.powi(steps);
        assert!(
            apriori >= theta_k && apriori < theta_k * (1.0 + 1e-12),
            "{r}"
        );
        let proven = r["train_adjoint_error_bound"].as_f64().unwrap();
        assert!(proven > 0.0 && proven.is_finite(), "{r}");
    }
    let o = cdeq(&[
        "solvers",
        "--checkpoint",
        s(&dir.path().join("phantom/best")),
        "--data-dir",
        s(&data),
        "--json",
        "--limit",
        "64",
        "--grad-batches",
        "1",
        "--max-iter",
        "300",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let bw = v["backward"].as_array().unwrap();
    let row = |name: &str| {
        bw.iter()
            .find(|r| r["mode"].as_str().unwrap().starts_with(name))
            .unwrap_or_else(|| panic!("no {name} row: {bw:?}"))
    };
    let (jf, ph) = (row("jacobian_free"), row("phantom"));
    // Five phantom steps are closer to the implicit gradient than none, and both report
    // their bounds: 0.8 and 0.8^5 a priori.
    let d = |r: &serde_json::Value| r["relative_difference"].as_f64().unwrap();
    assert!(d(ph) < d(jf) && d(jf) > 0.0, "{bw:?}");
    assert!(
        (jf["max_apriori_bound"].as_f64().unwrap() - 0.8).abs() < 1e-12,
        "{jf}"
    );
    assert!(
        (ph["max_apriori_bound"].as_f64().unwrap() - 0.8f64.powi(5)).abs() < 1e-12,
        "{ph}"
    );
    assert!(ph["max_error_bound"].as_f64().unwrap() < jf["max_error_bound"].as_f64().unwrap());
    // The certified adjoint is the direct gradient to f32's resolution (both solve the same
    // system, one in f32, one in f64 rounded to f32: their difference is rounding, about
    // 1e-7, where five phantom steps can land as well, so no order between the two).
    assert!(d(row("implicit_certified")) < 1e-6, "{bw:?}");
}

/// Warm starts (`train.warm_start`): each training image's solve starts from its equilibrium
/// of the previous epoch, with every equilibrium still within its certified tolerance; a run
/// stopped mid-epoch and resumed ends as the unbroken run (the warm starts are in `last/`).
#[test]
fn warm_starts_keep_the_certified_rule_and_resume_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let base =
        std::fs::read_to_string(root().join("train/configs/mnist-quick-discrete.toml")).unwrap();
    let cfg = dir.path().join("disc.toml");
    std::fs::write(
        &cfg,
        base.replace("train_limit = 2048", "train_limit = 640")
            .replace("test_limit = 1024", "test_limit = 128")
            .replace("ema = 0.99\n", ""),
    )
    .unwrap();
    let data = mnist();
    let train = |out: &std::path::Path, extra: &[&str]| {
        let mut a = vec![
            "train",
            "--config",
            s(&cfg),
            "--data-dir",
            s(&data),
            "--out",
            s(out),
            "--no-plots",
            "--epochs",
            "3",
        ];
        a.extend_from_slice(extra);
        let o = cdeq(&a);
        assert!(o.status.success(), "{}", stderr(&o));
    };
    let warm = ["--set", "train.warm_start=true"];
    let (cold_run, warm_run) = (dir.path().join("cold"), dir.path().join("warm"));
    train(&cold_run, &[]);
    train(&warm_run, &warm);
    let (mc, mw) = (metrics(&cold_run), metrics(&warm_run));
    let steps = |m: &[serde_json::Value], e: usize| m[e]["train_mean_steps"].as_f64().unwrap();
    // The first epoch starts every image from zero in both runs.
    assert_eq!(steps(&mc, 0), steps(&mw, 0));
    // From the second epoch the warm starts are used (fewer iterations only once the model
    // changes slowly: measured on MNIST in docs/results.md; these 3-step epochs do not),
    // and every equilibrium still meets its certified tolerance.
    for e in 1..3 {
        assert_ne!(steps(&mw, e), steps(&mc, e), "epoch {e}: {mw:?} vs {mc:?}");
        assert_eq!(mw[e]["train_converged"], 1.0, "{mw:?}");
    }
    assert!(warm_run.join("last/equilibria.safetensors").is_file());
    assert!(!cold_run.join("last/equilibria.safetensors").exists());
    // Stopped mid-epoch (384 training images: 3 batches an epoch) and resumed twice.
    let parts = dir.path().join("parts");
    let mut a = warm.to_vec();
    a.extend(["--max-steps", "4"]);
    train(&parts, &a);
    for extra in [&["--max-steps", "2"][..], &[]] {
        let mut a = vec![
            "train",
            "--resume",
            "--out",
            s(&parts),
            "--no-plots",
            "--data-dir",
            s(&data),
        ];
        a.extend_from_slice(extra);
        let o = cdeq(&a);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let weights = |d: &std::path::Path| std::fs::read(d.join("last/weights.safetensors")).unwrap();
    assert!(
        weights(&warm_run) == weights(&parts),
        "weights differ after two resumes"
    );
    assert_eq!(metrics(&parts).len(), 3);
    assert_eq!(metrics(&parts), mw);
    // A resume whose warm starts are gone says so.
    std::fs::remove_file(parts.join("last/equilibria.safetensors")).unwrap();
    let o = cdeq(&[
        "train",
        "--resume",
        "--out",
        s(&parts),
        "--epochs",
        "4",
        "--no-plots",
        "--data-dir",
        s(&data),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("equilibria.safetensors"),
        "{}",
        stderr(&o)
    );
}

/// Anytime inference on the committed discrete-time checkpoint: the certified bound at each
/// iteration budget, the accuracy, and the plot.
#[test]
fn the_budget_curve_reports_a_certified_bound_at_every_budget() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("curve.png");
    let o = cdeq(&[
        "solvers",
        "--checkpoint",
        s(&root().join("results/mnist-discrete/best")),
        "--data-dir",
        s(&mnist()),
        "--budget-curve",
        s(&png),
        "--max-iter",
        "40",
        "--limit",
        "64",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = v["budgets"].as_array().unwrap();
    let budgets: Vec<u64> = rows.iter().map(|r| r["budget"].as_u64().unwrap()).collect();
    assert_eq!(budgets, [1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 40]);
    let tol = v["tol"].as_f64().unwrap();
    let bound = |r: &serde_json::Value| r["max_error_bound"].as_f64().unwrap();
    // One step proves little; the full budget proves every sample within the tolerance.
    assert!(
        bound(&rows[0]) > tol && rows[0]["converged"] == 0.0,
        "{rows:?}"
    );
    let last = rows.last().unwrap();
    assert!(bound(last) <= tol && last["converged"] == 1.0, "{last}");
    // Each sample takes at most its budget.
    for r in rows {
        assert!(r["mean_steps"].as_f64().unwrap() <= r["budget"].as_f64().unwrap());
    }
}
