//! The training loop: seeded, resumable, with progress, metrics, checkpoints and plots.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, D};
use contractive_deq::model::{seeded_init, Mode};
use contractive_deq::optim::{clip_scale, Optimizer};

use crate::checkpoint::{self, EpochRecord, RunState};
use crate::config::TrainConfig;
use crate::data;
use crate::evaluate::evaluate;

/// Options of one `cdeq train` call.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// The run folder (checkpoints `last` and `best`, `metrics.jsonl`, plots).
    pub out: PathBuf,
    /// Where the data is (None: the cache, downloading when missing).
    pub data_dir: Option<PathBuf>,
    /// Continue from `out/last`.
    pub resume: bool,
    /// Stop after this many optimizer steps in this call (for tests and benchmarks).
    pub max_steps: Option<u64>,
    /// Draw plots after each epoch.
    pub plots: bool,
    /// Start a fresh run even if `out` holds another run's files (they are deleted first).
    pub force: bool,
}

/// The files of a run in its folder, which a fresh run would overwrite.
const RUN_FILES: &[&str] = &[
    "last",
    "best",
    "metrics.jsonl",
    ".last.tmp",
    ".last.old",
    ".best.tmp",
    ".best.old",
    "curves.png",
    "predictions.png",
];

fn dropout_seed(seed: u64, step: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step.wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// Writes `metrics.jsonl` from the history, atomically.
pub fn write_metrics(out: &Path, history: &[EpochRecord]) -> Result<()> {
    let mut text = String::new();
    for r in history {
        text.push_str(&serde_json::to_string(r)?);
        text.push('\n');
    }
    let tmp = out.join(".metrics.jsonl.tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, out.join("metrics.jsonl"))?;
    Ok(())
}

/// Takes the run folder `out` (created if missing) for this process: two trainers in one
/// folder would overwrite each other's checkpoints and metrics. The lock is the OS's advisory
/// lock on `out/.lock`, held while the returned file is open, so a killed trainer releases it.
pub fn lock_run_folder(out: &Path) -> Result<std::fs::File> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let path = out.join(".lock");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => bail!(
            "{} is in use by another `cdeq train` (it holds {}); wait for it to finish or stop it, or choose another --out",
            out.display(),
            path.display()
        ),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("cannot lock {}", path.display()))
        }
    }
}

/// Trains `cfg` (or resumes the run in `opts.out`); returns the final run state.
pub fn train(cfg: TrainConfig, opts: &TrainOptions) -> Result<RunState> {
    let device = Device::Cpu;
    let last = opts.out.join("last");
    let _lock = lock_run_folder(&opts.out)?;
    let (cfg, varmap, model, mut state, opt_state) = if opts.resume {
        if !checkpoint::resolve(&last).join("state.json").is_file() {
            bail!("--resume: no checkpoint at {}", last.display());
        }
        let l = checkpoint::load(&last, &device)?;
        let mut c = l.config;
        // Only the number of epochs may change on resume (to extend a run).
        if cfg.train.epochs != c.train.epochs {
            c.train.epochs = cfg.train.epochs;
        }
        let opt = checkpoint::load_optimizer(&last, &device)?;
        (c, l.varmap, l.model, l.state, opt)
    } else {
        let found: Vec<&str> = RUN_FILES
            .iter()
            .copied()
            .filter(|f| opts.out.join(f).exists())
            .collect();
        if !found.is_empty() {
            if !opts.force {
                bail!(
                    "{} already holds a run ({}); pass --resume to continue it, --force to replace it, or choose another --out",
                    opts.out.display(),
                    found.join(", ")
                );
            }
            for f in found {
                let p = opts.out.join(f);
                let r = if p.is_dir() {
                    std::fs::remove_dir_all(&p)
                } else {
                    std::fs::remove_file(&p)
                };
                r.with_context(|| format!("--force: cannot remove {}", p.display()))?;
            }
        }
        let (varmap, model) = checkpoint::build(&cfg, &device)?;
        seeded_init(&varmap, cfg.seed, &cfg.model)?;
        let parameters = contractive_deq::model::parameter_count(&varmap);
        let state = RunState {
            epoch: 0,
            batch: 0,
            step: 0,
            best_accuracy: -1.0,
            elapsed_seconds: 0.0,
            history: Vec::new(),
            partial: None,
            parameters,
            classes: Vec::new(),
        };
        (cfg, varmap, model, state, Default::default())
    };
    let mut opt = Optimizer::new(cfg.optimizer, checkpoint::trainable(&varmap))?;
    opt.load_state_exact(&opt_state, state.step)
        .with_context(|| format!("--resume from {}", last.display()))?;

    let split = data::load_split(&cfg, opts.data_dir.as_deref())?;
    state.classes = split.train.classes.clone();
    let train_b = data::batcher(&cfg, Arc::new(split.train), true)?;
    let test_b = data::batcher(&cfg, Arc::new(split.test), false)?;
    let per_epoch = train_b.num_batches();
    let total = per_epoch * cfg.train.epochs;
    let base_lr = cfg.optimizer.lr();
    let interactive = std::io::stderr().is_terminal();
    eprintln!(
        "training {} parameters on {} images ({} batches per epoch), {} epochs, into {}",
        state.parameters,
        train_b.set().len(),
        per_epoch,
        cfg.train.epochs,
        opts.out.display()
    );
    let mut steps_this_call = 0u64;
    while state.epoch < cfg.train.epochs {
        let epoch = state.epoch;
        let mut part = state.partial.take().unwrap_or_default();
        let bar = if interactive {
            let b = indicatif::ProgressBar::new(per_epoch as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "epoch {prefix} [{bar:25}] {pos}/{len} {msg} ({eta})",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            b.set_prefix(format!("{}/{}", epoch + 1, cfg.train.epochs));
            b.set_position(state.batch as u64);
            b
        } else {
            indicatif::ProgressBar::hidden()
        };
        let mut lr = base_lr;
        let mut t_mark = Instant::now();
        for (i, batch) in train_b.epoch(epoch, state.batch, &device).enumerate() {
            let bi = state.batch + i;
            let batch = batch?;
            let gstep = (epoch * per_epoch + bi) as usize;
            lr = cfg.schedule.lr(base_lr, gstep, epoch, total);
            let out = model.forward_with_stats(
                &batch.images,
                Mode::Train {
                    dropout_seed: dropout_seed(cfg.seed, opt.step),
                },
            )?;
            let loss = candle_nn::loss::cross_entropy(&out.logits, &batch.labels)?;
            let loss_v = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
            if !loss_v.is_finite() {
                bail!("epoch {} batch {bi}: the loss is {loss_v}; stopping (the last checkpoint is intact)", epoch + 1);
            }
            let grads = loss.backward()?;
            let norm = opt.grad_norm(&grads)?;
            if !norm.is_finite() {
                bail!("epoch {} batch {bi}: the gradient norm is {norm}; stopping (the last checkpoint is intact)", epoch + 1);
            }
            opt.step(&grads, lr, clip_scale(norm, cfg.train.grad_clip))?;
            let bs = batch.indices.len();
            let correct = out
                .logits
                .argmax(D::Minus1)?
                .eq(&batch.labels)?
                .to_dtype(DType::F64)?
                .sum_all()?
                .to_scalar::<f64>()? as usize;
            part.loss_sum += loss_v * bs as f64;
            part.correct += correct;
            part.seen += bs;
            part.steps_sum += out.stats.steps.iter().sum::<usize>() as f64;
            part.converged += (out.stats.converged_fraction() * bs as f64).round() as usize;
            part.fallbacks += out.stats.fallbacks();
            let now = Instant::now();
            part.seconds += (now - t_mark).as_secs_f64();
            t_mark = now;
            let msg = format!(
                "loss {:.4} acc {:.2}% {:.0} img/s steps {:.1} conv {:.1}% fallbacks {}",
                part.loss_sum / part.seen as f64,
                100.0 * part.correct as f64 / part.seen as f64,
                part.seen as f64 / part.seconds.max(1e-9),
                part.steps_sum / part.seen as f64,
                100.0 * part.converged as f64 / part.seen as f64,
                part.fallbacks
            );
            bar.set_position(bi as u64 + 1);
            bar.set_message(msg.clone());
            if !interactive && ((bi + 1) % (per_epoch / 10).max(1) == 0) {
                eprintln!(
                    "epoch {}/{} batch {}/{}: {msg}",
                    epoch + 1,
                    cfg.train.epochs,
                    bi + 1,
                    per_epoch
                );
            }
            steps_this_call += 1;
            let stop = opts.max_steps.is_some_and(|m| steps_this_call >= m);
            if (cfg.train.checkpoint_every > 0
                && (bi + 1) % cfg.train.checkpoint_every == 0
                && bi + 1 < per_epoch)
                || stop
            {
                let mut s = state.clone();
                s.batch = bi + 1;
                s.step = opt.step;
                s.partial = Some(part.clone());
                checkpoint::save(&last, &varmap, &opt.state()?, &cfg, &s)?;
            }
            if stop {
                bar.abandon();
                return Ok(state);
            }
        }
        bar.finish_and_clear();
        let train_secs = part.seconds;
        let report = evaluate(&model, &test_b, &device)?;
        let seen = part.seen.max(1) as f64;
        state.elapsed_seconds += train_secs + report.samples as f64 / report.images_per_s.max(1e-9);
        let rec = EpochRecord {
            epoch: epoch + 1,
            train_loss: part.loss_sum / seen,
            train_accuracy: part.correct as f64 / seen,
            test_loss: report.loss,
            test_accuracy: report.accuracy,
            lr,
            epoch_seconds: train_secs,
            elapsed_seconds: state.elapsed_seconds,
            train_mean_steps: part.steps_sum / seen,
            train_converged: part.converged as f64 / seen,
            test_mean_steps: report.mean_steps,
            test_converged: report.converged,
            train_images_per_s: seen / train_secs.max(1e-9),
            train_fallbacks: part.fallbacks as f64 / seen,
        };
        eprintln!(
            "epoch {:>3}/{}: train loss {:.4} acc {:.2}% | test loss {:.4} acc {:.2}% | {:.0} img/s, {:.1} s | solver steps {:.1} (test {:.1}), converged {:.2}% (test {:.2}%), fallbacks {:.2}%",
            rec.epoch,
            cfg.train.epochs,
            rec.train_loss,
            100.0 * rec.train_accuracy,
            rec.test_loss,
            100.0 * rec.test_accuracy,
            rec.train_images_per_s,
            rec.epoch_seconds,
            rec.train_mean_steps,
            rec.test_mean_steps,
            100.0 * rec.train_converged,
            100.0 * rec.test_converged,
            100.0 * rec.train_fallbacks
        );
        state.history.push(rec);
        state.epoch += 1;
        state.batch = 0;
        state.step = opt.step;
        let improved = report.accuracy > state.best_accuracy;
        if improved {
            state.best_accuracy = report.accuracy;
        }
        checkpoint::save(&last, &varmap, &opt.state()?, &cfg, &state)?;
        if improved {
            checkpoint::save(&opts.out.join("best"), &varmap, &opt.state()?, &cfg, &state)?;
        }
        write_metrics(&opts.out, &state.history)?;
        if opts.plots {
            if let Err(e) = crate::plot::curves(&opts.out.join("curves.png"), &state.history) {
                eprintln!("warning: could not draw curves.png: {e:#}");
            }
        }
    }
    if opts.plots {
        let best = checkpoint::load(&opts.out.join("best"), &device)?;
        if let Err(e) = crate::plot::prediction_grid(
            &opts.out.join("predictions.png"),
            &best.model,
            &test_b,
            &device,
        ) {
            eprintln!("warning: could not draw predictions.png: {e:#}");
        }
    }
    Ok(state)
}
