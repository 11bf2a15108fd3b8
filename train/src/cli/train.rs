//! `cdeq train`.

use std::path::PathBuf;

use anyhow::{bail, Result};
use candle_core::Device;
use clap::Args;
use contractive_deq_train::checkpoint;
use contractive_deq_train::config::TrainConfig;
use contractive_deq_train::kind::RunKind;
use contractive_deq_train::{graph, train};

use super::Report;

#[derive(Args)]
pub struct TrainArgs {
    /// The run's config, e.g. train/configs/mnist.toml, or a graph config such as
    /// train/configs/cora.toml (node classification, full-batch).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Data folder; without it the data set is looked for (and downloaded) in the cache
    /// ($XDG_CACHE_HOME or ~/.cache, then contractive-deq/<dataset>).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// The run folder: checkpoints last/ and best/, metrics.jsonl, plots. One trainer at a
    /// time: a second one on the same folder is refused (the lock is .lock in it).
    #[arg(long, default_value = "runs/default")]
    pub out: PathBuf,
    /// Continue the run in --out from its last checkpoint (same epoch, step, optimizer,
    /// schedule and data order). The config is taken from the checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Override the number of epochs (also to extend a resumed run).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Override the seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop after this many optimizer steps (a checkpoint is written first).
    #[arg(long, value_parser = super::at_least_one_u64)]
    pub max_steps: Option<u64>,
    /// Do not draw PNG plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Start a fresh run in --out even if it holds another run's checkpoints or metrics
    /// (they are deleted first); without it such a folder is refused.
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// Run on candle's tensor ops only (`Backend::TensorOps`: no CPU kernel, host loop or
    /// in-place optimizer), the path other devices take; much slower on the CPU.
    #[arg(long)]
    pub tensor_ops: bool,
    /// Override one config value, KEY=VALUE with KEY a dotted path as in the TOML file
    /// (e.g. --set model.deq.param.rho=0.5 --set 'model.deq.solver.method="anderson"');
    /// repeatable, checked like the file, recorded in the run's config.toml.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// Trains (or resumes) and reports the run's summary.
pub fn run(a: TrainArgs, kind: RunKind, device: &Device) -> Result<Report> {
    if kind == RunKind::Graph {
        return run_graph(a, device);
    }
    if a.resume && !a.set.is_empty() {
        bail!("--set with --resume: a resumed run keeps the config saved in its checkpoint (only --epochs may change)");
    }
    let mut cfg = match (&a.config, a.resume) {
        (Some(p), true) => {
            // The checkpoint's config is the run's: a different file is refused
            // rather than silently ignored (only the epochs may change).
            let mine = TrainConfig::load(p)?.with_overrides(&a.set)?;
            let theirs = checkpoint::load(&a.out.join("last"), device)?.config;
            let mut same = mine.clone();
            same.train.epochs = theirs.train.epochs;
            if same != theirs {
                return Err(config_differs(&a.out, p));
            }
            mine
        }
        (Some(p), false) => TrainConfig::load(p)?,
        (None, true) => checkpoint::load(&a.out.join("last"), device)?.config,
        (None, false) => {
            bail!("--config is required (or --resume with --out of an existing run)")
        }
    };
    cfg = cfg.with_overrides(&a.set)?;
    if let Some(e) = a.epochs {
        cfg.train.epochs = e;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    cfg.validate()?;
    let state = train::train(cfg.clone(), &options(a, device, true))?;
    Ok(Report::text(format!("{}\n", train::summary(&cfg, &state))).on_stderr())
}

/// `cdeq train` on a graph config: full-batch node classification.
fn run_graph(a: TrainArgs, device: &Device) -> Result<Report> {
    use graph::config::GraphTrainConfig;
    if a.resume && !a.set.is_empty() {
        bail!("--set with --resume: a resumed run keeps the config saved in its checkpoint (only --epochs may change)");
    }
    let mut cfg = match (&a.config, a.resume) {
        (Some(p), true) => {
            // As for image runs: a different config is refused, not silently ignored.
            let mine = GraphTrainConfig::load(p)?;
            let theirs = graph::load(&a.out.join("last"), device, candle_core::DType::F32)?.config;
            let mut same = mine.clone();
            same.train.epochs = theirs.train.epochs;
            same.model.features = theirs.model.features;
            same.model.classes = theirs.model.classes;
            if same != theirs {
                return Err(config_differs(&a.out, p));
            }
            // The file's epochs count, as for image runs.
            let mut cfg = theirs;
            cfg.train.epochs = mine.train.epochs;
            cfg
        }
        (None, true) => graph::load(&a.out.join("last"), device, candle_core::DType::F32)?.config,
        (Some(p), false) => GraphTrainConfig::load(p)?.with_overrides(&a.set)?,
        (None, false) => bail!("--config is required (or --resume with --out of an existing run)"),
    };
    if let Some(e) = a.epochs {
        cfg.train.epochs = e;
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    cfg.validate()?;
    let opts = options(a, device, false);
    let state = graph::run::train(cfg, &opts)?;
    Ok(Report::text(format!("{}\n", graph::run::summary(&state))).on_stderr())
}

/// The run options of the arguments (`plots`: whether the run draws plots).
fn options(a: TrainArgs, device: &Device, plots: bool) -> train::TrainOptions {
    train::TrainOptions {
        out: a.out,
        data_dir: a.data_dir,
        resume: a.resume,
        max_steps: a.max_steps,
        plots: plots && !a.no_plots,
        force: a.force,
        device: device.clone(),
        backend: if a.tensor_ops {
            contractive_deq::Backend::TensorOps
        } else {
            contractive_deq::Backend::Auto
        },
    }
}

/// `--resume --config FILE` where FILE is not the run's saved config (beyond the epochs).
fn config_differs(out: &std::path::Path, file: &std::path::Path) -> anyhow::Error {
    anyhow::anyhow!(
        "--resume continues with the config saved in {}; {} differs from it (beyond train.epochs): drop --config to resume, or start a new run",
        out.join("last/config.toml").display(),
        file.display()
    )
}
