//! The one training loop, for image and graph runs alike: the run folder (its lock and the
//! fresh-run guard), the per-step seed, the learning-rate schedule, progress, the epoch
//! record, validation selection, the crash-safe checkpoint swap, mid-epoch checkpoints and
//! the resume rules. What differs between a mini-batch image model and a full-batch graph
//! model is the small [`Trainee`] interface: its batches, one training step, the end-of-epoch
//! evaluation, and how it writes a checkpoint.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;

use crate::checkpoint::{self, EpochRecord, PartialEpoch, RunState};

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
    ".metrics.jsonl.tmp",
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

/// The seed of the dropout masks of optimizer step `step` of a run seeded `seed`.
pub fn step_seed(seed: u64, step: u64) -> u64 {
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
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    let path = out.join("metrics.jsonl");
    std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {}", path.display()))?;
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

/// Locks the run folder and readies it: for a resume, `out/last` must hold a checkpoint; a
/// fresh run is refused where another run's files are, unless `--force`, which deletes them
/// (every deletion checked). Keep the returned lock for the whole run.
///
/// Over several MPI ranks only rank 0 takes the folder (the one that writes; the others
/// get None), and every rank learns whether it could.
pub fn open_run_folder(opts: &TrainOptions) -> Result<Option<std::fs::File>> {
    if crate::dist::size() == 1 {
        return take_run_folder(opts).map(Some);
    }
    let opened = crate::dist::is_root().then(|| take_run_folder(opts));
    let ok = opened.as_ref().is_none_or(|r| r.is_ok());
    let verdict = crate::dist::broadcast_bytes(vec![ok as u8])?;
    match opened {
        Some(r) => r.map(Some),
        None if verdict == [1] => Ok(None),
        None => bail!(
            "rank 0 could not open the run folder {}",
            opts.out.display()
        ),
    }
}

fn take_run_folder(opts: &TrainOptions) -> Result<std::fs::File> {
    let lock = lock_run_folder(&opts.out)?;
    let last = opts.out.join("last");
    if opts.resume {
        if !checkpoint::resolve(&last).join("state.json").is_file() {
            bail!("--resume: no checkpoint at {}", last.display());
        }
        return Ok(lock);
    }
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
    Ok(lock)
}

/// The state of a run before its first step.
pub fn fresh_state(parameters: usize, classes: Vec<String>) -> RunState {
    RunState {
        epoch: 0,
        batch: 0,
        step: 0,
        // Below every accuracy: the first epoch is the first best.
        best_accuracy: -1.0,
        best_epoch: 0,
        best_ema: None,
        elapsed_seconds: 0.0,
        history: Vec::new(),
        partial: None,
        parameters,
        classes,
    }
}

/// One set's score at the end of an epoch.
#[derive(Debug, Clone, Copy)]
pub struct Score {
    /// Mean cross-entropy.
    pub loss: f64,
    /// Accuracy in [0, 1].
    pub accuracy: f64,
    /// Mean solver iterations per solve.
    pub mean_steps: f64,
    /// Fraction of solves that converged.
    pub converged: f64,
}

/// The end-of-epoch evaluations: the raw weights and (when kept) the weight average, each on
/// the validation set (when held out) and the test set.
#[derive(Debug, Clone)]
pub struct EpochEval {
    /// The raw weights on the validation set.
    pub validation: Option<Score>,
    /// The raw weights on the test set.
    pub test: Score,
    /// The average on the validation set.
    pub ema_validation: Option<Score>,
    /// The average on the test set.
    pub ema_test: Option<Score>,
}

impl EpochEval {
    /// The score that chooses `best` (validation when held out, else test), and the
    /// accuracy that chooses `best-ema`.
    fn selection(&self) -> (Score, Option<f64>) {
        let raw = *self.validation.as_ref().unwrap_or(&self.test);
        let ema = self
            .ema_validation
            .as_ref()
            .or(self.ema_test.as_ref())
            .map(|r| r.accuracy);
        (raw, ema)
    }
}

/// Which checkpoint [`Trainee::save`] writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Slot {
    /// `last/`: weights, optimizer state, weight average (what a resume needs).
    Last,
    /// `best/`: the weights of the best selection epoch, with their optimizer state.
    Best,
    /// `best-ema/`: a complete checkpoint whose weights are the average.
    BestEma,
}

impl Slot {
    fn folder(self) -> &'static str {
        match self {
            Slot::Last => "last",
            Slot::Best => "best",
            Slot::BestEma => "best-ema",
        }
    }
}

/// What the loop needs of a model in training: an image classifier over mini-batches
/// (`train.rs`) or a node classifier over its whole graph (`graph/run.rs`).
pub trait Trainee {
    /// One unit of training data.
    type Batch;
    /// Batches an epoch.
    fn batches_per_epoch(&self) -> usize;
    /// The batches of `epoch` from batch `start` on.
    fn batches(&self, epoch: usize, start: usize) -> Box<dyn Iterator<Item = Result<Self::Batch>>>;
    /// Optimizer steps taken.
    fn optimizer_step(&self) -> u64;
    /// One optimizer step on `batch` at learning rate `lr`, dropout seeded `seed`: its sums
    /// (its `seconds` are filled in by the loop).
    fn train_batch(&mut self, batch: Self::Batch, lr: f64, seed: u64) -> Result<PartialEpoch>;
    /// The end-of-epoch evaluation.
    fn evaluate(&mut self) -> Result<EpochEval>;
    /// Writes checkpoint `slot` into `dir` with `state`.
    fn save(&self, slot: Slot, dir: &Path, state: &RunState) -> Result<()>;
    /// The line printed after each epoch.
    fn epoch_line(&self, rec: &EpochRecord, epochs: usize) -> String;
    /// Whether batches are worth a progress bar and progress lines (not for one batch an epoch).
    fn batch_progress(&self) -> bool {
        self.batches_per_epoch() > 1
    }
    /// After each epoch's checkpoints (plots).
    fn after_epoch(&mut self, _out: &Path, _state: &RunState) -> Result<()> {
        Ok(())
    }
    /// After the last epoch.
    fn finish(&mut self, _out: &Path) -> Result<()> {
        Ok(())
    }
}

/// What the loop takes from a run's config.
#[derive(Debug, Clone, Copy)]
pub struct LoopConfig {
    /// Epochs in all.
    pub epochs: usize,
    /// The run's seed.
    pub seed: u64,
    /// The learning-rate schedule.
    pub lr: contractive_deq::optim::schedule::Schedule,
    /// The base learning rate.
    pub base_lr: f64,
    /// A mid-epoch checkpoint every this many batches (0: at epoch ends only).
    pub checkpoint_every: usize,
}

/// Adds one batch's sums to the epoch's.
fn accumulate(part: &mut PartialEpoch, d: &PartialEpoch) {
    part.loss_sum += d.loss_sum;
    part.correct += d.correct;
    part.seen += d.seen;
    part.solves += d.solves;
    part.processed += d.processed;
    part.steps_sum += d.steps_sum;
    part.converged += d.converged;
    part.fallbacks += d.fallbacks;
    part.adjoint_steps_sum += d.adjoint_steps_sum;
    part.adjoint_unconverged += d.adjoint_unconverged;
    if let Some(b) = d.adjoint_max_bound {
        part.adjoint_max_bound = Some(part.adjoint_max_bound.map_or(b, |m| m.max(b)));
    }
    if let Some(b) = d.adjoint_max_apriori {
        part.adjoint_max_apriori = Some(part.adjoint_max_apriori.map_or(b, |m| m.max(b)));
    }
    part.weaker_certificates += d.weaker_certificates;
}

/// The running message of an epoch in progress.
fn progress_message(part: &PartialEpoch) -> String {
    let (seen, solves) = (part.seen.max(1) as f64, part.solves().max(1) as f64);
    format!(
        "loss {:.4} acc {:.2}% {:.0} img/s steps {:.1} conv {:.1}% fallbacks {} adjoint steps {:.1} unconverged {}{}",
        part.loss_sum / seen,
        100.0 * part.correct as f64 / seen,
        part.processed() as f64 / part.seconds.max(1e-9),
        part.steps_sum / solves,
        100.0 * part.converged as f64 / solves,
        part.fallbacks,
        part.adjoint_steps_sum / solves,
        part.adjoint_unconverged,
        if part.weaker_certificates > 0 {
            format!(" weaker certificates {}", part.weaker_certificates)
        } else {
            String::new()
        }
    )
}

/// Trains `t` from `state` to `schedule.epochs` epochs (or `opts.max_steps` steps in this
/// call, after which `last/` holds the epoch in progress); returns the final state.
pub fn run<T: Trainee>(
    t: &mut T,
    schedule: &LoopConfig,
    opts: &TrainOptions,
    mut state: RunState,
) -> Result<RunState> {
    let last = opts.out.join("last");
    // Over several MPI ranks every rank runs the loop (the same state, the same decisions);
    // rank 0 alone writes and prints.
    let root = crate::dist::is_root();
    let per_epoch = t.batches_per_epoch();
    if per_epoch == 0 {
        bail!("an epoch of zero batches: nothing to train on");
    }
    let total = per_epoch * schedule.epochs;
    let interactive = root && std::io::stderr().is_terminal() && t.batch_progress();
    let mut steps_this_call = 0u64;
    while state.epoch < schedule.epochs {
        let epoch = state.epoch;
        let mut part = state.partial.take().unwrap_or_default();
        let bar = progress_bar(interactive, per_epoch, epoch, schedule.epochs, state.batch);
        let mut lr = schedule.base_lr;
        let mut t_mark = Instant::now();
        for (i, batch) in t.batches(epoch, state.batch).enumerate() {
            let bi = state.batch + i;
            let batch = batch?;
            let gstep = epoch * per_epoch + bi;
            lr = schedule.lr.lr(schedule.base_lr, gstep, epoch, total);
            let seed = step_seed(schedule.seed, t.optimizer_step());
            let d = t.train_batch(batch, lr, seed).with_context(|| {
                format!(
                    "epoch {} batch {bi}: stopping (the last checkpoint is intact)",
                    epoch + 1
                )
            })?;
            accumulate(&mut part, &d);
            let now = Instant::now();
            part.seconds += (now - t_mark).as_secs_f64();
            t_mark = now;
            if t.batch_progress() {
                let msg = progress_message(&part);
                bar.set_position(bi as u64 + 1);
                bar.set_message(msg.clone());
                if root && !interactive && (bi + 1).is_multiple_of((per_epoch / 10).max(1)) {
                    eprintln!(
                        "epoch {}/{} batch {}/{}: {msg}",
                        epoch + 1,
                        schedule.epochs,
                        bi + 1,
                        per_epoch
                    );
                }
            }
            steps_this_call += 1;
            let stop = opts.max_steps.is_some_and(|m| steps_this_call >= m);
            if (schedule.checkpoint_every > 0
                && (bi + 1).is_multiple_of(schedule.checkpoint_every)
                && bi + 1 < per_epoch)
                || stop
            {
                let mut s = state.clone();
                s.batch = bi + 1;
                s.step = t.optimizer_step();
                s.partial = Some(part.clone());
                if root {
                    t.save(Slot::Last, &last, &s)?;
                }
            }
            if stop {
                bar.abandon();
                return Ok(state);
            }
        }
        bar.finish_and_clear();
        let train_secs = part.seconds;
        let t_eval = Instant::now();
        let ev = t.evaluate()?;
        state.elapsed_seconds += train_secs + t_eval.elapsed().as_secs_f64();
        let rec = record(epoch + 1, &part, &ev, lr, state.elapsed_seconds);
        if root {
            eprintln!("{}", t.epoch_line(&rec, schedule.epochs));
        }
        let (selected, ema_selected) = ev.selection();
        // Best on the selection accuracy; ties go to the lower selection loss.
        let best_loss = state
            .history
            .get(state.best_epoch.wrapping_sub(1))
            .map(|r| match ev.validation {
                Some(_) => r.validation_loss.unwrap_or(f64::INFINITY),
                None => r.test_loss,
            })
            .unwrap_or(f64::INFINITY);
        let improved = selected.accuracy > state.best_accuracy
            || (selected.accuracy == state.best_accuracy && selected.loss < best_loss);
        state.history.push(rec);
        state.epoch += 1;
        state.batch = 0;
        state.step = t.optimizer_step();
        if improved {
            state.best_accuracy = selected.accuracy;
            state.best_epoch = state.epoch;
        }
        let ema_improved = ema_selected.filter(|a| state.best_ema.is_none_or(|(b, _)| *a > b));
        if let Some(a) = ema_improved {
            state.best_ema = Some((a, state.epoch));
        }
        if root {
            t.save(Slot::Last, &last, &state)?;
            if improved {
                t.save(Slot::Best, &opts.out.join(Slot::Best.folder()), &state)?;
            }
            if ema_improved.is_some() {
                t.save(
                    Slot::BestEma,
                    &opts.out.join(Slot::BestEma.folder()),
                    &state,
                )?;
            }
            write_metrics(&opts.out, &state.history)?;
        }
        t.after_epoch(&opts.out, &state)?;
    }
    t.finish(&opts.out)?;
    Ok(state)
}

/// The record of a completed epoch.
fn record(
    epoch: usize,
    part: &PartialEpoch,
    ev: &EpochEval,
    lr: f64,
    elapsed_seconds: f64,
) -> EpochRecord {
    let seen = part.seen.max(1) as f64;
    let solves = part.solves().max(1) as f64;
    let train_secs = part.seconds;
    EpochRecord {
        epoch,
        train_loss: part.loss_sum / seen,
        train_accuracy: part.correct as f64 / seen,
        validation_loss: ev.validation.map(|r| r.loss),
        validation_accuracy: ev.validation.map(|r| r.accuracy),
        ema_validation_accuracy: ev.ema_validation.map(|r| r.accuracy),
        ema_test_accuracy: ev.ema_test.map(|r| r.accuracy),
        test_loss: ev.test.loss,
        test_accuracy: ev.test.accuracy,
        lr,
        epoch_seconds: train_secs,
        elapsed_seconds,
        train_mean_steps: part.steps_sum / solves,
        train_converged: part.converged as f64 / solves,
        test_mean_steps: ev.test.mean_steps,
        test_converged: ev.test.converged,
        train_images_per_s: part.processed() as f64 / train_secs.max(1e-9),
        train_fallbacks: part.fallbacks as f64 / solves,
        train_adjoint_steps: part.adjoint_steps_sum / solves,
        train_adjoint_unconverged: part.adjoint_unconverged as f64 / solves,
        train_adjoint_error_bound: part.adjoint_max_bound,
        train_adjoint_apriori_bound: part.adjoint_max_apriori,
        train_weaker_certificates: part.weaker_certificates as f64 / solves,
    }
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
