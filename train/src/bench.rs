//! `cdeq bench`: training and evaluation throughput and the time split of a training step.

use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use contractive_deq::model::{seeded_init, Mode};
use contractive_deq::optim::Optimizer;
use contractive_deq::profile;
use serde::Serialize;

use crate::checkpoint;
use crate::config::TrainConfig;
use crate::data;
use crate::step::train_step;

/// What `cdeq bench` measures.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    /// The fields every `cdeq bench` has (docs/json.md).
    #[serde(flatten)]
    pub summary: BenchSummary,
    /// Median training throughput (forward, backward, optimizer step), images/s.
    pub train_images_per_s: f64,
    /// Median evaluation throughput, images/s.
    pub eval_images_per_s: f64,
    /// The slowest and the fastest run's training throughput, images/s: on a shared machine
    /// the fastest is the least disturbed.
    pub train_images_per_s_range: (f64, f64),
    /// Batch size.
    pub batch_size: usize,
    /// Peak resident memory of the process over the training steps, bytes (Linux; 0
    /// elsewhere): the model, the batches held for the bench and what a step allocates.
    pub train_peak_rss_bytes: u64,
    /// That peak less what was resident before the first step: the memory of a training
    /// step itself (activations, solver buffers, the backward pass), bytes.
    pub train_step_memory_bytes: u64,
    /// Seconds per training step, by part (medians over the measured steps are not taken:
    /// these are totals over all measured steps divided by their number).
    pub split: Vec<(String, f64)>,
    /// The vector instructions the CPU kernels ran with (`contractive_deq::backend::Simd`):
    /// `portable`, `avx2` or `avx512`.
    pub simd: String,
}

/// The fields every `cdeq bench --json` carries at its top level, for image and graph
/// configs and checkpoints alike (docs/json.md).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct BenchSummary {
    /// Seconds of one training step (forward, backward, optimizer step): the median.
    pub train_step_seconds: f64,
    /// Seconds of evaluating one batch (a graph: its one solve): the median.
    pub eval_seconds: f64,
    /// Mean forward solver iterations of the measured training steps.
    pub mean_solver_steps: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The most batches [`bench`] prepares before it measures (and then cycles through).
pub const BENCH_BATCHES: usize = 32;

/// Runs `runs` rounds of `steps` training steps and of `steps` evaluation batches after
/// `warmup` steps, on real batches of the configured data set (the first [`BENCH_BATCHES`]
/// of an epoch, cycled through), from the seeded
/// initialization or from the weights of a checkpoint.
pub fn bench(
    cfg: &TrainConfig,
    data_dir: Option<&std::path::Path>,
    warmup: usize,
    steps: usize,
    runs: usize,
    weights: Option<&std::path::Path>,
    device: &Device,
) -> Result<BenchReport> {
    let device = device.clone();
    let (mut varmap, model) = checkpoint::build(cfg, &device)?;
    seeded_init(&varmap, cfg.seed, &cfg.model)?;
    if let Some(path) = weights {
        // A trained state: the solvers then take as many iterations as in training (at the
        // initialization, W(u) is near 0 and they stop after one or two).
        let file = checkpoint::resolve(path).join("weights.safetensors");
        varmap.load(&file).with_context(|| {
            format!(
                "{}: no weights that fit the model of this config",
                file.display()
            )
        })?;
    }
    let mut opt = Optimizer::new(cfg.optimizer, checkpoint::trainable(&varmap))?
        .with_backend(cfg.model.backend);
    let split = data::load_split(cfg, data_dir)?;
    let batcher = data::batcher(cfg, Arc::new(split.train), true)?;
    // The first batches of an epoch, prepared before the clock starts and cycled through
    // (PyTorch's peer cycles through 4): at most BENCH_BATCHES, so that long runs do not
    // hold hundreds of batches in memory, which the peak-memory figure would count.
    let need = (warmup + steps * runs).min(BENCH_BATCHES);
    let batches: Vec<_> = batcher
        .epoch(0, 0, &device)
        .take(need.min(batcher.num_batches()))
        .collect::<Result<_, _>>()?;
    if batches.is_empty() {
        anyhow::bail!("bench: the training set gives no batch (0 images, or fewer than one batch with drop_last): nothing to measure");
    }
    let bs = cfg.train.batch_size;
    let mut split_tot: Vec<(String, f64)> = Vec::new();
    let mut measured = 0usize;
    let mut solver_steps = 0.0;
    let mut train_rates = Vec::new();
    let mut step_idx = 0usize;
    let resident_before = crate::graph::run::reset_peak_rss();
    let mut one_step =
        |k: usize, record: bool, split_tot: &mut Vec<(String, f64)>| -> Result<f64> {
            let b = &batches[k % batches.len()];
            profile::take();
            let t0 = Instant::now();
            let out = train_step(
                &model,
                &mut opt,
                b,
                cfg.optimizer.lr(),
                cfg.train.grad_clip,
                k as u64,
                cfg.train.max_unconverged_adjoint,
                None,
            )?;
            let [t_fwd, t_bwd, t_opt] = out.seconds;
            if record {
                let spans = profile::take();
                let get = |name: &str| {
                    spans
                        .iter()
                        .find(|(s, _)| s.name() == name)
                        .map(|x| x.1)
                        .unwrap_or(0.0)
                };
                let fwd_known = get("trunk_forward")
                    + get("hypernetworks")
                    + get("parameterization")
                    + get("equilibrium_solve");
                let parts = [
                    ("trunk_forward", get("trunk_forward")),
                    ("hypernetworks_forward", get("hypernetworks")),
                    ("parameterization_forward", get("parameterization")),
                    ("equilibrium_solve", get("equilibrium_solve")),
                    ("head_and_loss_forward", (t_fwd - fwd_known).max(0.0)),
                    ("adjoint_solve", get("adjoint_solve")),
                    ("trunk_backward (fused kernels)", get("trunk_backward")),
                    (
                        "parameterization_backward",
                        get("parameterization_backward"),
                    ),
                    ("hypernetworks_backward", get("hypernetworks_backward")),
                    (
                        "backward_rest (head, loss, graph)",
                        (t_bwd
                            - get("adjoint_solve")
                            - get("trunk_backward")
                            - get("parameterization_backward")
                            - get("hypernetworks_backward"))
                        .max(0.0),
                    ),
                    ("optimizer (clip + update)", t_opt),
                ];
                for (name, v) in parts {
                    match split_tot.iter_mut().find(|(n, _)| n == name) {
                        Some(e) => e.1 += v,
                        None => split_tot.push((name.to_string(), v)),
                    }
                }
                solver_steps += out.stats.mean_steps();
            }
            Ok(t0.elapsed().as_secs_f64())
        };
    for _ in 0..warmup {
        one_step(step_idx, false, &mut split_tot)?;
        step_idx += 1;
    }
    for _ in 0..runs {
        let t = Instant::now();
        for _ in 0..steps {
            one_step(step_idx, true, &mut split_tot)?;
            step_idx += 1;
            measured += 1;
        }
        train_rates.push((steps * bs) as f64 / t.elapsed().as_secs_f64());
    }
    let train_peak = crate::graph::run::peak_rss();
    // Data preparation is timed on its own, as training consumes it (an epoch's batches in
    // order, prepared by the batcher's thread) with nothing else running: the producer's pace.
    let t = Instant::now();
    let mut prepared = 0usize;
    for b in batcher.epoch(1, 0, &device).take(steps) {
        b?;
        prepared += 1;
    }
    // Per batch already (an epoch may hold fewer than `steps` batches); the other parts are
    // averaged over the measured steps below.
    let data_per_batch = t.elapsed().as_secs_f64() / prepared.max(1) as f64;
    let mut eval_rates = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        for k in 0..steps {
            let b = &batches[k % batches.len()];
            let out = model.forward_mode(&b.images, Mode::Eval)?;
            let _ = out.logits.sum_all()?.to_scalar::<f32>()?;
        }
        eval_rates.push((steps * bs) as f64 / t.elapsed().as_secs_f64());
    }
    let m = measured.max(1) as f64;
    let mut split: Vec<(String, f64)> = split_tot.into_iter().map(|(n, v)| (n, v / m)).collect();
    split.push((
        "data (prepared ahead on a background thread)".into(),
        data_per_batch,
    ));
    let train_range = train_rates
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), &r| {
            (lo.min(r), hi.max(r))
        });
    let (train, eval) = (median(train_rates), median(eval_rates));
    Ok(BenchReport {
        summary: BenchSummary {
            train_step_seconds: bs as f64 / train,
            eval_seconds: bs as f64 / eval,
            mean_solver_steps: solver_steps / m,
        },
        train_images_per_s: train,
        eval_images_per_s: eval,
        train_images_per_s_range: train_range,
        batch_size: bs,
        train_peak_rss_bytes: train_peak,
        train_step_memory_bytes: train_peak.saturating_sub(resident_before),
        split,
        simd: contractive_deq::backend::Simd::current().name().to_string(),
    })
}
