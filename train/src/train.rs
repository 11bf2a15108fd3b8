//! Image runs in the one training loop (`run.rs`): the image classifier as a [`Trainee`]
//! (mini-batches, the weight average, plots) and its fresh start or resume.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use contractive_deq::model::{seeded_init, ImplicitClassifier};
use contractive_deq::optim::ema::Ema;
use contractive_deq::optim::Optimizer;
use contractive_deq_datasets::Batcher;

use crate::checkpoint::{self, EpochRecord, PartialEpoch, RunState};
use crate::config::TrainConfig;
use crate::data;
use crate::evaluate::{evaluate, EvalReport};
use crate::run::{EpochEval, LoopConfig, Score, Slot, Trainee};
use crate::step::train_step;

pub use crate::run::{lock_run_folder, write_metrics, TrainOptions};

/// What a run starts from: a fresh initialization or the `last` checkpoint.
struct Start {
    cfg: TrainConfig,
    varmap: candle_nn::VarMap,
    model: ImplicitClassifier,
    state: RunState,
    optimizer: HashMap<String, Tensor>,
    ema: Option<HashMap<String, Tensor>>,
    /// The saved warm starts of a resumed run with `train.warm_start`.
    warm: Option<Tensor>,
}

/// Each training image's last equilibrium (`train.warm_start`), on the host in f64 (rows of
/// `n`, zero before the image's first visit: the cold start).
struct WarmStarts {
    x: Vec<f64>,
    n: usize,
}

impl WarmStarts {
    fn new(images: usize, n: usize, saved: Option<Tensor>) -> Result<Self> {
        let Some(t) = saved else {
            return Ok(WarmStarts {
                x: vec![0.0; images * n],
                n,
            });
        };
        anyhow::ensure!(
            t.dims() == [images, n],
            "the saved warm starts have shape {:?}, the run needs [{images}, {n}]",
            t.dims()
        );
        Ok(WarmStarts {
            x: t.flatten_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_vec1()?,
            n,
        })
    }

    /// The starts of the images `idx` [len, n], in `dtype` on `device`.
    fn gather(&self, idx: &[usize], dtype: candle_core::DType, device: &Device) -> Result<Tensor> {
        let n = self.n;
        let mut rows = Vec::with_capacity(idx.len() * n);
        for &i in idx {
            rows.extend_from_slice(&self.x[i * n..(i + 1) * n]);
        }
        Ok(Tensor::from_vec(rows, (idx.len(), n), device)?.to_dtype(dtype)?)
    }

    /// Stores the equilibria `x` [len, n] of the images `idx`.
    fn scatter(&mut self, idx: &[usize], x: &Tensor) -> Result<()> {
        let n = self.n;
        let rows: Vec<f64> = x
            .to_dtype(candle_core::DType::F64)?
            .flatten_all()?
            .to_vec1()?;
        for (k, &i) in idx.iter().enumerate() {
            self.x[i * n..(i + 1) * n].copy_from_slice(&rows[k * n..(k + 1) * n]);
        }
        Ok(())
    }

    fn saved(&self) -> Result<HashMap<String, Tensor>> {
        let rows = self.x.len() / self.n;
        let t = Tensor::from_vec(self.x.clone(), (rows, self.n), &Device::Cpu)?;
        Ok(HashMap::from([("train".to_string(), t)]))
    }
}

/// Loads `out/last` for a resume (only the number of epochs of `cfg` may differ).
fn resume(cfg: &TrainConfig, last: &Path, device: &Device) -> Result<Start> {
    let l = checkpoint::load(last, device)?;
    let mut c = l.config;
    c.train.epochs = cfg.train.epochs;
    let optimizer = checkpoint::load_optimizer(last, device)?;
    let ema = match c.train.ema {
        Some(_) => Some(checkpoint::load_ema(last, device)?),
        None => None,
    };
    let warm = if c.train.warm_start && l.state.step > 0 {
        checkpoint::load_equilibria(last, device)?.remove("train")
    } else {
        None
    };
    Ok(Start {
        cfg: c,
        varmap: l.varmap,
        model: l.model,
        state: l.state,
        optimizer,
        ema,
        warm,
    })
}

/// A fresh, seeded initialization.
fn fresh(cfg: TrainConfig, device: &Device) -> Result<Start> {
    let (varmap, model) = checkpoint::build(&cfg, device)?;
    seeded_init(&varmap, cfg.seed, &cfg.model)?;
    let parameters = contractive_deq::model::parameter_count(&varmap);
    let state = crate::run::fresh_state(parameters, Vec::new());
    Ok(Start {
        cfg,
        varmap,
        model,
        state,
        optimizer: Default::default(),
        ema: None,
        warm: None,
    })
}

/// The weight average of a run: its model and the running average feeding it.
struct Averaged {
    varmap: candle_nn::VarMap,
    model: ImplicitClassifier,
    ema: Ema,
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

/// An image classifier in training: the model, its optimizer, the weight average and the
/// batches.
struct ImageTrainee {
    cfg: TrainConfig,
    varmap: candle_nn::VarMap,
    model: ImplicitClassifier,
    opt: Optimizer,
    averaged: Option<Averaged>,
    train: Batcher,
    validation: Option<Batcher>,
    test: Batcher,
    device: Device,
    plots: bool,
    warm: Option<WarmStarts>,
}

/// A shard's sums made the whole batch's: summed (and the bounds' maxima taken) over the
/// ranks, so that every rank's epoch record is one process's.
fn whole_batch(d: &mut PartialEpoch) {
    let mut sums = [
        d.loss_sum,
        d.correct as f64,
        d.seen as f64,
        d.solves as f64,
        d.processed as f64,
        d.steps_sum,
        d.converged as f64,
        d.fallbacks as f64,
        d.weaker_certificates as f64,
        d.adjoint_steps_sum,
        d.adjoint_unconverged as f64,
    ];
    crate::dist::sum_f64(&mut sums);
    let count = |v: f64| v.round() as usize;
    d.loss_sum = sums[0];
    (d.correct, d.seen, d.solves, d.processed) = (
        count(sums[1]),
        count(sums[2]),
        count(sums[3]),
        count(sums[4]),
    );
    d.steps_sum = sums[5];
    (d.converged, d.fallbacks, d.weaker_certificates) =
        (count(sums[6]), count(sums[7]), count(sums[8]));
    d.adjoint_steps_sum = sums[9];
    d.adjoint_unconverged = count(sums[10]);
    // Every rank has a bound or none (the same gradient mode); -inf stands for none.
    let none = f64::NEG_INFINITY;
    let mut bounds = [
        d.adjoint_max_bound.unwrap_or(none),
        d.adjoint_max_apriori.unwrap_or(none),
    ];
    crate::dist::max_f64(&mut bounds);
    let some = |v: f64| (v > none).then_some(v);
    (d.adjoint_max_bound, d.adjoint_max_apriori) = (some(bounds[0]), some(bounds[1]));
}

fn score(r: &EvalReport) -> Score {
    Score {
        loss: r.loss,
        accuracy: r.accuracy,
        mean_steps: r.mean_steps,
        converged: r.converged,
    }
}

impl Trainee for ImageTrainee {
    type Batch = contractive_deq_datasets::Batch;

    fn batches_per_epoch(&self) -> usize {
        self.train.num_batches()
    }

    fn batches(&self, epoch: usize, start: usize) -> Box<dyn Iterator<Item = Result<Self::Batch>>> {
        Box::new(
            self.train
                .epoch(epoch, start, &self.device)
                .map(|b| b.map_err(anyhow::Error::from)),
        )
    }

    fn optimizer_step(&self) -> u64 {
        self.opt.step
    }

    fn train_batch(&mut self, batch: Self::Batch, lr: f64, seed: u64) -> Result<PartialEpoch> {
        let x0 = match &self.warm {
            Some(w) => Some(w.gather(&batch.indices, batch.images.dtype(), &self.device)?),
            None => None,
        };
        let out = train_step(
            &self.model,
            &mut self.opt,
            &batch,
            lr,
            self.cfg.train.grad_clip,
            seed,
            self.cfg.train.max_unconverged_adjoint,
            x0.as_ref(),
        )?;
        if let Some(w) = self.warm.as_mut() {
            if crate::dist::size() > 1 {
                // Every rank keeps the whole table: the equilibria of the whole batch.
                let rows: Vec<f64> = out
                    .equilibrium
                    .to_dtype(candle_core::DType::F64)?
                    .flatten_all()?
                    .to_vec1()?;
                let all = crate::dist::all_gather(vec![(batch.indices.clone(), rows)])?;
                for (idx, rows) in all {
                    let x = Tensor::from_vec(rows, (idx.len(), w.n), &Device::Cpu)?;
                    w.scatter(&idx, &x)?;
                }
            } else {
                w.scatter(&batch.indices, &out.equilibrium)?;
            }
        }
        if let Some(a) = self.averaged.as_mut() {
            a.ema.update(self.opt.step)?;
        }
        let bs = batch.indices.len();
        let mut d = PartialEpoch {
            loss_sum: out.loss * bs as f64,
            correct: out.correct,
            seen: bs,
            solves: bs,
            processed: bs,
            steps_sum: out.stats.steps.iter().sum::<usize>() as f64,
            converged: (out.stats.converged_fraction() * bs as f64).round() as usize,
            fallbacks: out.stats.fallbacks(),
            weaker_certificates: out.weaker_certificates,
            ..Default::default()
        };
        if let Some(a) = &out.adjoint {
            d.adjoint_steps_sum = a.steps.iter().sum::<usize>() as f64;
            d.adjoint_unconverged = crate::step::unconverged(a);
            d.adjoint_max_bound = crate::step::proven_bound(a);
            d.adjoint_max_apriori = out.adjoint_apriori;
        }
        if crate::dist::size() > 1 {
            whole_batch(&mut d);
        }
        Ok(d)
    }

    fn evaluate(&mut self) -> Result<EpochEval> {
        let run_on =
            |m: &ImplicitClassifier, b: &Batcher| evaluate(m, b, &self.device).map(|r| score(&r));
        Ok(EpochEval {
            validation: self
                .validation
                .as_ref()
                .map(|b| run_on(&self.model, b))
                .transpose()?,
            test: run_on(&self.model, &self.test)?,
            ema_validation: match (&self.averaged, &self.validation) {
                (Some(a), Some(b)) => Some(run_on(&a.model, b)?),
                _ => None,
            },
            ema_test: self
                .averaged
                .as_ref()
                .map(|a| run_on(&a.model, &self.test))
                .transpose()?,
        })
    }

    fn save(&self, slot: Slot, dir: &Path, state: &RunState) -> Result<()> {
        match slot {
            Slot::Last => {
                let ema = self.averaged.as_ref().map(|a| a.ema.state()).transpose()?;
                let warm = self.warm.as_ref().map(|w| w.saved()).transpose()?;
                checkpoint::save(
                    dir,
                    &self.varmap,
                    &self.opt.state()?,
                    &self.cfg,
                    state,
                    ema.as_ref(),
                    warm.as_ref(),
                )
            }
            Slot::Best => checkpoint::save(
                dir,
                &self.varmap,
                &self.opt.state()?,
                &self.cfg,
                state,
                None,
                None,
            ),
            Slot::BestEma => match &self.averaged {
                // A complete checkpoint whose weights are the average: `cdeq eval` reads it as is.
                Some(a) => checkpoint::save(
                    dir,
                    &a.varmap,
                    &HashMap::new(),
                    &self.cfg,
                    state,
                    None,
                    None,
                ),
                None => Ok(()),
            },
        }
    }

    fn epoch_line(&self, rec: &EpochRecord, epochs: usize) -> String {
        epoch_line(rec, epochs)
    }

    fn after_epoch(&mut self, out: &Path, state: &RunState) -> Result<()> {
        if self.plots && crate::dist::is_root() {
            if let Err(e) = crate::plot::curves(&out.join("curves.png"), &state.history) {
                eprintln!("warning: could not draw curves.png: {e:#}");
            }
        }
        Ok(())
    }

    fn finish(&mut self, out: &Path) -> Result<()> {
        if self.plots && crate::dist::is_root() {
            let best = checkpoint::load(&out.join("best"), &self.device)?;
            if let Err(e) = crate::plot::prediction_grid(
                &out.join("predictions.png"),
                &best.model,
                &self.test,
                &self.device,
            ) {
                eprintln!("warning: could not draw predictions.png: {e:#}");
            }
        }
        Ok(())
    }
}

/// Trains `cfg` (or resumes the run in `opts.out`); returns the final run state.
pub fn train(cfg: TrainConfig, opts: &TrainOptions) -> Result<RunState> {
    let device = opts.device.clone();
    let last = opts.out.join("last");
    let _lock = crate::run::open_run_folder(opts)?;
    let ranks = crate::dist::size();
    if ranks > 1 {
        // Data-parallel: each rank its shard of every batch, batch norm over the whole batch.
        if !device.is_cpu() {
            anyhow::bail!("cdeq train over {ranks} MPI ranks runs on the CPU (--device cpu)");
        }
        if opts.backend != contractive_deq::Backend::Auto {
            anyhow::bail!("cdeq train over {ranks} MPI ranks needs the CPU kernels backend: its synchronized batch norm lives there");
        }
    }
    let Start {
        mut cfg,
        varmap,
        mut model,
        mut state,
        optimizer: opt_state,
        ema: ema_state,
        warm: warm_state,
    } = if opts.resume {
        resume(&cfg, &last, &device)?
    } else {
        fresh(cfg, &device)?
    };
    cfg.model.backend = opts.backend;
    model.set_backend(opts.backend);
    if ranks > 1 {
        crate::dist::check_agree("the run's config", toml::to_string(&cfg)?.as_bytes())?;
        crate::dist::check_agree(
            "the model's parameters (the checkpoint resumed from)",
            &crate::dist::parameters_fingerprint(&varmap)?,
        )?;
        model.set_replicas(Some(Arc::new(crate::dist::Ranks::new())));
    }
    let mut opt =
        Optimizer::new(cfg.optimizer, checkpoint::trainable(&varmap))?.with_backend(opts.backend);
    opt.load_state_exact(&opt_state, state.step)
        .with_context(|| format!("--resume from {}", last.display()))?;
    let averaged = match cfg.train.ema {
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
    if ranks > 1 {
        crate::dist::check_agree("the training set", &crate::dist::fingerprint(&train_set))?;
    }
    let train_b = data::batcher(&cfg, Arc::new(train_set), true)?
        .shard(crate::dist::rank(), ranks)
        .context("splitting every batch over the MPI ranks")?;
    let validation_b = validation_set
        .map(|v| data::batcher(&cfg, Arc::new(v), false))
        .transpose()?;
    let test_b = data::batcher(&cfg, Arc::new(split.test), false)?;
    eprintln!(
        "training {} parameters on {} images ({} batches per epoch){}, {} epochs, into {}",
        state.parameters,
        train_b.set().len(),
        train_b.num_batches(),
        validation_b.as_ref().map_or(String::new(), |v| format!(
            ", choosing best/ on {} held-out validation images",
            v.set().len()
        )),
        cfg.train.epochs,
        opts.out.display()
    );
    let schedule = LoopConfig {
        epochs: cfg.train.epochs,
        seed: cfg.seed,
        lr: cfg.schedule,
        base_lr: cfg.optimizer.lr(),
        checkpoint_every: cfg.train.checkpoint_every,
    };
    let warm = if cfg.train.warm_start {
        let images = train_b.set().len();
        Some(
            WarmStarts::new(images, cfg.model.deq.n, warm_state)
                .with_context(|| format!("--resume from {}", last.display()))?,
        )
    } else {
        None
    };
    let mut trainee = ImageTrainee {
        cfg,
        varmap,
        model,
        opt,
        averaged,
        train: train_b,
        validation: validation_b,
        test: test_b,
        device,
        plots: opts.plots,
        warm,
    };
    crate::run::run(&mut trainee, &schedule, opts, state)
}

/// The line printed after each epoch.
fn epoch_line(rec: &EpochRecord, epochs: usize) -> String {
    let pct = |a: Option<f64>| a.map_or(String::new(), |a| format!("{:.2}%", 100.0 * a));
    let adjoint_bound = rec
        .train_adjoint_error_bound
        .map_or(String::new(), |b| format!(", proven error <= {b:.1e}"));
    let adjoint_bound = match rec.train_adjoint_apriori_bound {
        Some(a) => format!("{adjoint_bound} (a priori {a:.1e})"),
        None => adjoint_bound,
    };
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
