//! The training loop: seeded, resumable, with progress, metrics, checkpoints and plots.

use std::collections::HashMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use contractive_deq::model::{seeded_init, ImplicitClassifier};
use contractive_deq::optim::ema::Ema;
use contractive_deq::optim::Optimizer;
use contractive_deq_datasets::Batcher;

use crate::checkpoint::{self, EpochRecord, RunState};
use crate::config::TrainConfig;
use crate::data;
use crate::evaluate::{evaluate, EvalReport};
use crate::step::train_step;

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
    /// The CPU kernels where they apply, or candle's tensor ops everywhere.
    pub backend: contractive_deq::Backend,
    /// Where the model and the batches live.
    pub device: Device,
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
    "best-ema",
    ".best-ema.tmp",
    ".best-ema.old",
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

/// What a run starts from: a fresh initialization or the `last` checkpoint.
struct Start {
    cfg: TrainConfig,
    varmap: candle_nn::VarMap,
    model: ImplicitClassifier,
    state: RunState,
    optimizer: HashMap<String, Tensor>,
    ema: Option<HashMap<String, Tensor>>,
}

/// Loads `out/last` for a resume (only the number of epochs of `cfg` may differ).
fn resume(cfg: &TrainConfig, last: &Path, device: &Device) -> Result<Start> {
    if !checkpoint::resolve(last).join("state.json").is_file() {
        bail!("--resume: no checkpoint at {}", last.display());
    }
    let l = checkpoint::load(last, device)?;
    let mut c = l.config;
    c.train.epochs = cfg.train.epochs;
    let optimizer = checkpoint::load_optimizer(last, device)?;
    let ema = match c.train.ema {
        Some(_) => Some(checkpoint::load_ema(last, device)?),
        None => None,
    };
    Ok(Start {
        cfg: c,
        varmap: l.varmap,
        model: l.model,
        state: l.state,
        optimizer,
        ema,
    })
}

/// A fresh run in `opts.out`: refused where another run's files are, unless `--force`.
fn fresh(cfg: TrainConfig, opts: &TrainOptions, device: &Device) -> Result<Start> {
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
    let (varmap, model) = checkpoint::build(&cfg, device)?;
    seeded_init(&varmap, cfg.seed, &cfg.model)?;
    let parameters = contractive_deq::model::parameter_count(&varmap);
    let state = RunState {
        epoch: 0,
        batch: 0,
        step: 0,
        best_accuracy: -1.0,
        best_epoch: 0,
        best_ema: None,
        elapsed_seconds: 0.0,
        history: Vec::new(),
        partial: None,
        parameters,
        classes: Vec::new(),
    };
    Ok(Start {
        cfg,
        varmap,
        model,
        state,
        optimizer: Default::default(),
        ema: None,
    })
}

/// The weight average of a run: its model and the running average feeding it.
struct Averaged {
    varmap: candle_nn::VarMap,
    model: ImplicitClassifier,
    ema: Ema,
}

/// The end-of-epoch evaluations: the raw weights and (when kept) the average, each on the
/// validation set (when held out) and the test set.
struct EpochEval {
    validation: Option<EvalReport>,
    test: EvalReport,
    ema_validation: Option<EvalReport>,
    ema_test: Option<EvalReport>,
}

impl EpochEval {
    /// The accuracy that chooses `best` (validation when held out, else test), and the same
    /// for the average.
    fn selection(&self) -> (f64, Option<f64>) {
        let raw = self.validation.as_ref().unwrap_or(&self.test).accuracy;
        let ema = self
            .ema_validation
            .as_ref()
            .or(self.ema_test.as_ref())
            .map(|r| r.accuracy);
        (raw, ema)
    }
}

/// The line `cdeq train` prints at the end: which set chose the checkpoints, and the test
/// accuracy of each at its chosen epoch and at the last epoch.
pub fn summary(cfg: &TrainConfig, state: &RunState) -> String {
    let on = if cfg.data.validation.is_some() {
        "validation"
    } else {
        "test"
    };
    let test_at = |epoch: usize, ema: bool| {
        state
            .history
            .get(epoch.wrapping_sub(1))
            .and_then(|r| {
                if ema {
                    r.ema_test_accuracy
                } else {
                    Some(r.test_accuracy)
                }
            })
            .map_or("-".to_string(), |a| format!("{:.2}%", 100.0 * a))
    };
    let mut s = format!(
        "done: {} epochs; best/ chosen on {on} accuracy {:.2}% at epoch {}, its test accuracy {}; final-epoch test accuracy {}",
        state.epoch,
        100.0 * state.best_accuracy.max(0.0),
        state.best_epoch,
        test_at(state.best_epoch, false),
        test_at(state.epoch, false)
    );
    if let Some((acc, epoch)) = state.best_ema {
        s.push_str(&format!(
            "; weight average: best-ema/ chosen on {on} accuracy {:.2}% at epoch {epoch}, its test accuracy {}; final-epoch test accuracy {}",
            100.0 * acc,
            test_at(epoch, true),
            test_at(state.epoch, true)
        ));
    }
    s
}

/// Trains `cfg` (or resumes the run in `opts.out`); returns the final run state.
pub fn train(cfg: TrainConfig, opts: &TrainOptions) -> Result<RunState> {
    let device = opts.device.clone();
    let last = opts.out.join("last");
    let _lock = lock_run_folder(&opts.out)?;
    let Start {
        mut cfg,
        varmap,
        mut model,
        mut state,
        optimizer: opt_state,
        ema: ema_state,
    } = if opts.resume {
        resume(&cfg, &last, &device)?
    } else {
        fresh(cfg, opts, &device)?
    };
    cfg.model.backend = opts.backend;
    model.set_backend(opts.backend);
    let mut opt =
        Optimizer::new(cfg.optimizer, checkpoint::trainable(&varmap))?.with_backend(opts.backend);
    opt.load_state_exact(&opt_state, state.step)
        .with_context(|| format!("--resume from {}", last.display()))?;
    let mut averaged = match cfg.train.ema {
        Some(decay) => {
            // cfg carries the run's backend: the average runs on it too.
            let (avg_varmap, avg_model) = checkpoint::build(&cfg, &device)?;
            let mut ema = Ema::new(&varmap, &avg_varmap, decay)?;
            if let Some(saved) = &ema_state {
                ema.load_state(saved)
                    .with_context(|| format!("--resume from {}", last.display()))?;
            }
            Some(Averaged {
                varmap: avg_varmap,
                model: avg_model,
                ema,
            })
        }
        None => None,
    };

    let split = data::load_split(&cfg, opts.data_dir.as_deref())?;
    state.classes = split.train.classes.clone();
    let (train_set, validation_set) = data::holdout(&cfg, split.train)?;
    let train_b = data::batcher(&cfg, Arc::new(train_set), true)?;
    let validation_b = validation_set
        .map(|v| data::batcher(&cfg, Arc::new(v), false))
        .transpose()?;
    let test_b = data::batcher(&cfg, Arc::new(split.test), false)?;
    let per_epoch = train_b.num_batches();
    let total = per_epoch * cfg.train.epochs;
    let base_lr = cfg.optimizer.lr();
    let interactive = std::io::stderr().is_terminal();
    eprintln!(
        "training {} parameters on {} images ({} batches per epoch){}, {} epochs, into {}",
        state.parameters,
        train_b.set().len(),
        per_epoch,
        validation_b.as_ref().map_or(String::new(), |v| format!(
            ", choosing best/ on {} held-out validation images",
            v.set().len()
        )),
        cfg.train.epochs,
        opts.out.display()
    );
    let ema_state_of = |a: &Option<Averaged>| a.as_ref().map(|a| a.ema.state()).transpose();
    let mut steps_this_call = 0u64;
    while state.epoch < cfg.train.epochs {
        let epoch = state.epoch;
        let mut part = state.partial.take().unwrap_or_default();
        let bar = progress_bar(interactive, per_epoch, epoch, cfg.train.epochs, state.batch);
        let mut lr = base_lr;
        let mut t_mark = Instant::now();
        for (i, batch) in train_b.epoch(epoch, state.batch, &device).enumerate() {
            let bi = state.batch + i;
            let batch = batch?;
            let gstep = (epoch * per_epoch + bi) as usize;
            lr = cfg.schedule.lr(base_lr, gstep, epoch, total);
            let seed = dropout_seed(cfg.seed, opt.step);
            let out = train_step(
                &model,
                &mut opt,
                &batch,
                lr,
                cfg.train.grad_clip,
                seed,
                cfg.train.max_unconverged_adjoint,
            )
            .with_context(|| {
                format!(
                    "epoch {} batch {bi}: stopping (the last checkpoint is intact)",
                    epoch + 1
                )
            })?;
            if let Some(a) = averaged.as_mut() {
                a.ema.update(opt.step)?;
            }
            let bs = batch.indices.len();
            part.loss_sum += out.loss * bs as f64;
            part.correct += out.correct;
            part.seen += bs;
            part.steps_sum += out.stats.steps.iter().sum::<usize>() as f64;
            part.converged += (out.stats.converged_fraction() * bs as f64).round() as usize;
            part.fallbacks += out.stats.fallbacks();
            if let Some(a) = &out.adjoint {
                part.adjoint_steps_sum += a.steps.iter().sum::<usize>() as f64;
                part.adjoint_unconverged += crate::step::unconverged(a);
                if let Some(b) = crate::step::proven_bound(a) {
                    part.adjoint_max_bound = Some(part.adjoint_max_bound.map_or(b, |m| m.max(b)));
                }
            }
            part.weaker_certificates += out.weaker_certificates;
            let now = Instant::now();
            part.seconds += (now - t_mark).as_secs_f64();
            t_mark = now;
            let msg = format!(
                "loss {:.4} acc {:.2}% {:.0} img/s steps {:.1} conv {:.1}% fallbacks {} adjoint steps {:.1} unconverged {}{}",
                part.loss_sum / part.seen as f64,
                100.0 * part.correct as f64 / part.seen as f64,
                part.seen as f64 / part.seconds.max(1e-9),
                part.steps_sum / part.seen as f64,
                100.0 * part.converged as f64 / part.seen as f64,
                part.fallbacks,
                part.adjoint_steps_sum / part.seen as f64,
                part.adjoint_unconverged,
                if part.weaker_certificates > 0 {
                    format!(" weaker certificates {}", part.weaker_certificates)
                } else {
                    String::new()
                }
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
                let ema = ema_state_of(&averaged)?;
                checkpoint::save(&last, &varmap, &opt.state()?, &cfg, &s, ema.as_ref())?;
            }
            if stop {
                bar.abandon();
                return Ok(state);
            }
        }
        bar.finish_and_clear();
        let train_secs = part.seconds;
        let t_eval = Instant::now();
        let run_on = |m: &ImplicitClassifier, b: &Batcher| evaluate(m, b, &device);
        let ev = EpochEval {
            validation: validation_b
                .as_ref()
                .map(|b| run_on(&model, b))
                .transpose()?,
            test: run_on(&model, &test_b)?,
            ema_validation: match (&averaged, &validation_b) {
                (Some(a), Some(b)) => Some(run_on(&a.model, b)?),
                _ => None,
            },
            ema_test: averaged
                .as_ref()
                .map(|a| run_on(&a.model, &test_b))
                .transpose()?,
        };
        state.elapsed_seconds += train_secs + t_eval.elapsed().as_secs_f64();
        let seen = part.seen.max(1) as f64;
        let rec = EpochRecord {
            epoch: epoch + 1,
            train_loss: part.loss_sum / seen,
            train_accuracy: part.correct as f64 / seen,
            validation_loss: ev.validation.as_ref().map(|r| r.loss),
            validation_accuracy: ev.validation.as_ref().map(|r| r.accuracy),
            ema_validation_accuracy: ev.ema_validation.as_ref().map(|r| r.accuracy),
            ema_test_accuracy: ev.ema_test.as_ref().map(|r| r.accuracy),
            test_loss: ev.test.loss,
            test_accuracy: ev.test.accuracy,
            lr,
            epoch_seconds: train_secs,
            elapsed_seconds: state.elapsed_seconds,
            train_mean_steps: part.steps_sum / seen,
            train_converged: part.converged as f64 / seen,
            test_mean_steps: ev.test.mean_steps,
            test_converged: ev.test.converged,
            train_images_per_s: seen / train_secs.max(1e-9),
            train_fallbacks: part.fallbacks as f64 / seen,
            train_adjoint_steps: part.adjoint_steps_sum / seen,
            train_adjoint_unconverged: part.adjoint_unconverged as f64 / seen,
            train_adjoint_error_bound: part.adjoint_max_bound,
            train_weaker_certificates: part.weaker_certificates as f64 / seen,
        };
        eprintln!("{}", epoch_line(&rec, cfg.train.epochs));
        state.history.push(rec);
        state.epoch += 1;
        state.batch = 0;
        state.step = opt.step;
        let (selected, ema_selected) = ev.selection();
        let improved = selected > state.best_accuracy;
        if improved {
            state.best_accuracy = selected;
            state.best_epoch = state.epoch;
        }
        let ema_improved = ema_selected.filter(|a| state.best_ema.is_none_or(|(b, _)| *a > b));
        if let Some(a) = ema_improved {
            state.best_ema = Some((a, state.epoch));
        }
        let ema = ema_state_of(&averaged)?;
        checkpoint::save(&last, &varmap, &opt.state()?, &cfg, &state, ema.as_ref())?;
        if improved {
            checkpoint::save(
                &opts.out.join("best"),
                &varmap,
                &opt.state()?,
                &cfg,
                &state,
                None,
            )?;
        }
        if let (Some(a), Some(_)) = (&averaged, ema_improved) {
            // A complete checkpoint whose weights are the average: `cdeq eval` reads it as is.
            let no_optimizer = HashMap::new();
            checkpoint::save(
                &opts.out.join("best-ema"),
                &a.varmap,
                &no_optimizer,
                &cfg,
                &state,
                None,
            )?;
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

fn progress_bar(
    interactive: bool,
    per_epoch: usize,
    epoch: usize,
    epochs: usize,
    position: usize,
) -> indicatif::ProgressBar {
    if !interactive {
        return indicatif::ProgressBar::hidden();
    }
    let b = indicatif::ProgressBar::new(per_epoch as u64);
    b.set_style(
        indicatif::ProgressStyle::with_template(
            "epoch {prefix} [{bar:25}] {pos}/{len} {msg} ({eta})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    b.set_prefix(format!("{}/{}", epoch + 1, epochs));
    b.set_position(position as u64);
    b
}

/// The line printed after each epoch.
fn epoch_line(rec: &EpochRecord, epochs: usize) -> String {
    let pct = |a: Option<f64>| a.map_or(String::new(), |a| format!("{:.2}%", 100.0 * a));
    let adjoint_bound = rec
        .train_adjoint_error_bound
        .map_or(String::new(), |b| format!(", proven error <= {b:.1e}"));
    let weaker = if rec.train_weaker_certificates > 0.0 {
        format!(
            ", weaker certificates {:.2}%",
            100.0 * rec.train_weaker_certificates
        )
    } else {
        String::new()
    };
    let mut held = String::new();
    if let Some(v) = rec.validation_accuracy {
        held.push_str(&format!(" | validation acc {}", pct(Some(v))));
    }
    if rec.ema_test_accuracy.is_some() {
        held.push_str(" | average:");
        if let Some(v) = rec.ema_validation_accuracy {
            held.push_str(&format!(" validation {}", pct(Some(v))));
        }
        held.push_str(&format!(" test {}", pct(rec.ema_test_accuracy)));
    }
    format!(
        "epoch {:>3}/{epochs}: train loss {:.4} acc {:.2}%{held} | test loss {:.4} acc {:.2}% | {:.0} img/s, {:.1} s | solver steps {:.1} (test {:.1}), converged {:.2}% (test {:.2}%), fallbacks {:.2}% | adjoint steps {:.1}, unconverged {:.2}%{adjoint_bound}{weaker}",
        rec.epoch,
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
        100.0 * rec.train_fallbacks,
        rec.train_adjoint_steps,
        100.0 * rec.train_adjoint_unconverged,
    )
}
