//! One schema for `cdeq eval`, `certify` and `bench --json`: an image checkpoint and a graph
//! checkpoint read with one reader per command (`EvalSummary`, `CertifySummary`,
//! `BenchSummary`: the fields docs/json.md lists at the top level).

mod common;

use common::*;
use contractive_deq_train::evaluate::EvalSummary;

/// `cdeq COMMAND --json ARGS`: its JSON, and the same read as the command's shared summary.
fn run<T: serde::de::DeserializeOwned>(command: &str, args: &[&str]) -> (serde_json::Value, T) {
    let mut all = vec![command, "--json"];
    all.extend_from_slice(args);
    let o = cdeq(&all);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let s: T = serde_json::from_value(v.clone())
        .unwrap_or_else(|e| panic!("{e}: not the one schema: {v}"));
    (v, s)
}

fn eval(args: &[&str]) -> (serde_json::Value, EvalSummary) {
    run("eval", args)
}

#[test]
fn image_and_graph_evaluations_share_their_top_level_fields() {
    // The committed discrete-time MNIST checkpoint (certified solver: a proven bound) on
    // the MNIST folder, and the committed chains graph.
    let ck = root().join("results/mnist-discrete/best");
    let (_, image) = eval(&["--checkpoint", s(&ck), "--data-dir", s(&mnist())]);
    assert!(
        image.samples >= 1024 && (0.9..=1.0).contains(&image.accuracy),
        "{image:?}"
    );
    assert!(
        image.max_error_bound.is_some_and(|b| b <= 1e-4),
        "{image:?}"
    );
    assert_eq!(image.converged, 1.0);

    let ck = root().join("results/chains/length-200/best");
    let (v, graph) = eval(&["--checkpoint", s(&ck)]);
    // The same things as the nested report, under the shared names.
    assert_eq!(Some(graph.accuracy), v["test"]["accuracy"].as_f64());
    assert_eq!(Some(graph.samples as u64), v["test"]["nodes"].as_u64());
    assert_eq!(
        graph.max_steps as u64,
        v["solve"]["steps"][0].as_u64().unwrap()
    );
    assert_eq!(graph.converged, 1.0, "{v}");
    assert!(
        graph.max_error_bound.is_some_and(|b| b <= 2e-5),
        "{graph:?}"
    );
}

#[test]
fn image_and_graph_certificates_share_their_top_level_fields() {
    use contractive_deq_train::certify::CertifySummary;
    let run = |args: &[&str]| run::<CertifySummary>("certify", args);
    let ck = root().join("results/mnist-discrete/best");
    let (v, image) = run(&[
        "--checkpoint",
        s(&ck),
        "--data-dir",
        s(&mnist()),
        "--limit",
        "64",
    ]);
    assert_eq!(
        (image.certificate.as_str(), image.samples),
        ("fr_disc_mone", 64)
    );
    assert!(image.certified && image.failures == 0, "{v}");
    assert_eq!(Some(image.worst_margin), v["margin"]["min"].as_f64());
    assert!(image.worst_margin > 0.0);

    let ck = root().join("results/chains/length-200/best");
    let (v, graph) = run(&["--checkpoint", s(&ck)]);
    assert_eq!(
        (graph.certificate.as_str(), graph.samples),
        ("fr_disc_mone", 1)
    );
    assert!(graph.certified && graph.failures == 0, "{v}");
    assert_eq!(Some(graph.worst_margin), v["lmi_margin"].as_f64());
    assert!(
        v["failure_reasons"]
            .as_array()
            .is_some_and(|f| f.is_empty()),
        "{v}"
    );
}

#[test]
fn image_and_graph_benchmarks_share_their_top_level_fields() {
    use contractive_deq_train::bench::BenchSummary;
    let run = |args: &[&str]| {
        let mut all = vec!["--runs", "1"];
        all.extend_from_slice(args);
        run::<BenchSummary>("bench", &all)
    };
    let ck = root().join("results/mnist-discrete/best");
    let (v, image) = run(&[
        "--checkpoint",
        s(&ck),
        "--data-dir",
        s(&mnist()),
        "--warmup",
        "1",
        "--steps",
        "2",
    ]);
    let bs = v["batch_size"].as_f64().unwrap();
    let rel = |a: f64, b: f64| (a - b).abs() / b;
    assert!(
        rel(
            image.train_step_seconds,
            bs / v["train_images_per_s"].as_f64().unwrap()
        ) < 1e-9
    );
    assert!(
        rel(
            image.eval_seconds,
            bs / v["eval_images_per_s"].as_f64().unwrap()
        ) < 1e-9
    );
    assert!(image.mean_solver_steps >= 1.0, "{v}");

    let ck = root().join("results/chains/length-200/best");
    let (v, graph) = run(&["--checkpoint", s(&ck)]);
    assert_eq!(Some(graph.train_step_seconds), v["step_seconds"].as_f64());
    assert_eq!(Some(graph.eval_seconds), v["solve_seconds"].as_f64());
    assert_eq!(
        Some(graph.mean_solver_steps),
        v["step_forward_iterations"].as_f64()
    );
}
