//! `cdeq bench`.

use contractive_deq_train::kind::RunKind;
use std::path::PathBuf;

use std::fmt::Write;

use anyhow::{bail, Result};

use candle_core::Device;
use clap::Args;
use contractive_deq_train::config::TrainConfig;
use contractive_deq_train::{bench, checkpoint};

use super::Report;

#[derive(Args)]
pub struct BenchArgs {
    /// The config to measure (default: the checkpoint's, with --checkpoint).
    #[arg(long, required_unless_present = "checkpoint")]
    pub config: Option<PathBuf>,
    /// Measure from the weights of this checkpoint (or run folder) instead of the seeded
    /// initialization: the solvers then take as many iterations as in training.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Data folder (default: the cache).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Warm-up steps.
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Steps per measured run (the steps cycle through the first 32 batches of an epoch).
    #[arg(long, default_value_t = 10, value_parser = super::at_least_one)]
    pub steps: usize,
    /// Measured runs (the median is reported).
    #[arg(long, default_value_t = 3, value_parser = super::at_least_one)]
    pub runs: usize,
    /// Also measure candle's tensor ops (`Backend::TensorOps`: no CPU kernel, host loop or
    /// in-place optimizer) in the same run, for the ratio.
    #[arg(long)]
    pub baseline: bool,
    /// Override one config value (KEY=VALUE, as `cdeq train --set`), e.g. --set
    /// data.nodes=100000 for the graph scale table, or --set 'model.deq.gradient="phantom"'.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Training and evaluation throughput and the time split of a step.
pub fn run(a: BenchArgs, kind: RunKind, device: &Device) -> Result<Report> {
    if kind == RunKind::Graph {
        match (a.config.clone(), a.checkpoint.clone()) {
            (Some(p), _) => return graph(a, &p, device),
            (None, Some(ck)) => {
                return graph(a, &checkpoint::resolve(&ck).join("config.toml"), device)
            }
            (None, None) => {}
        }
    }
    let cfg = match (&a.config, &a.checkpoint) {
        (Some(p), _) => TrainConfig::load(p)?,
        (None, Some(ck)) => TrainConfig::load(&checkpoint::resolve(ck).join("config.toml"))?,
        (None, None) => bail!("--config or --checkpoint is required"),
    }
    .with_overrides(&a.set)?;
    let weights = a.checkpoint.as_deref();
    let r = bench::bench(
        &cfg,
        a.data_dir.as_deref(),
        a.warmup,
        a.steps.max(1),
        a.runs.max(1),
        weights,
        device,
    )?;
    let base = if a.baseline {
        let mut c = cfg.clone();
        c.model.backend = contractive_deq::Backend::TensorOps;
        Some(bench::bench(
            &c,
            a.data_dir.as_deref(),
            1,
            a.steps.clamp(1, 3),
            1,
            weights,
            device,
        )?)
    } else {
        None
    };
    let mut v = serde_json::to_value(&r)?;
    if let Some(b) = &base {
        v["baseline_train_images_per_s"] = b.train_images_per_s.into();
        v["baseline_eval_images_per_s"] = b.eval_images_per_s.into();
    }
    let mut t = String::new();
    if let Some(b) = &base {
        let _ = writeln!(t,
            "candle's tensor ops (Backend::TensorOps): training {:.0} images/s, evaluation {:.0} images/s; the CPU kernels: {:.1}x and {:.1}x",
            b.train_images_per_s,
            b.eval_images_per_s,
            r.train_images_per_s / b.train_images_per_s,
            r.eval_images_per_s / b.eval_images_per_s
        );
    }
    let _ = writeln!(t, "batch {}: training {:.0} images/s (runs {:.0}-{:.0}), evaluation {:.0} images/s (median of {} runs of {} steps)", r.batch_size, r.train_images_per_s, r.train_images_per_s_range.0, r.train_images_per_s_range.1, r.eval_images_per_s, a.runs, a.steps);
    let _ = writeln!(
        t,
        "CPU kernels: {} (the widest the CPU has unless CDEQ_SIMD names a narrower one)",
        r.simd
    );
    let _ = writeln!(
        t,
        "mean solver iterations: {:.1}",
        r.summary.mean_solver_steps
    );
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    let _ = writeln!(
        t,
        "peak resident memory over the training steps: {:.0} MiB, of which a step: {:.0} MiB",
        mib(r.train_peak_rss_bytes),
        mib(r.train_step_memory_bytes)
    );
    let _ = writeln!(t, "time split of a training step (ms):");
    for (n, v) in &r.split {
        let _ = writeln!(t, "  {n:<58} {:8.2}", 1e3 * v);
    }
    Ok(Report {
        text: t,
        json: Some(v),
        json_mode: a.json,
        failure: None,
        stderr: false,
    })
}

/// `cdeq bench` on a graph config: solve and training-step time, iterations, memory.
fn graph(a: BenchArgs, path: &std::path::Path, device: &Device) -> Result<Report> {
    use contractive_deq_train::graph;
    let cfg = graph::config::GraphTrainConfig::load(path)?.with_overrides(&a.set)?;
    let r = graph::run::bench(
        cfg,
        a.data_dir.as_deref(),
        a.runs.max(1),
        a.checkpoint.as_deref(),
        device,
    )?;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "graph              {} nodes, {} stored entries, m = {}",
        r.nodes, r.nnz, r.m
    );
    let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
    let _ = writeln!(
        t,
        "solve              {:.3} s ({} iterations; encoder, solve, proof, readout)",
        r.solve_seconds, r.solve_iterations
    );
    let _ = writeln!(
        t,
        "iteration          {:.4} s (the certified loop per iteration), proof {:.3} s once a solve",
        r.iteration_seconds, r.proof_seconds
    );
    let _ = writeln!(
        t,
        "solve memory       peak {:.1} MiB (the process through graph building and a solve), {:.1} MiB resident before the solve",
        mib(r.solve_peak_rss_bytes),
        mib(r.resident_before_solve_bytes)
    );
    let _ = writeln!(
        t,
        "training step      {:.3} s (forward {} iterations, then the certified adjoint)",
        r.step_seconds, r.step_forward_iterations
    );
    let _ = writeln!(
        t,
        "peak memory        {:.1} MiB (the process, graph building and training steps included)",
        mib(r.peak_rss_bytes)
    );
    let _ = writeln!(t, "dense resolvent    {:.3e} bytes (what Peaceman-Rachford's (I - a A (x) W)^-1 would hold in f32)", r.dense_resolvent_bytes);
    Ok(Report::new(t, &r)?.json(a.json))
}
