//! The commands of `cdeq`, one module each: each parses its arguments (clap), calls the
//! library and returns a [`Report`] that `main` prints in one place.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Result;
use candle_core::Device;
use clap::{Args, Parser, Subcommand};
use contractive_deq_train::kind::RunKind;
use contractive_deq_train::{checkpoint, data};

pub mod bench;
pub mod certify;
pub mod eval;
pub mod info;
pub mod predict;
pub mod solvers;
pub mod train;

/// Train and certify contracting deep equilibrium models on the CPU.
#[derive(Parser)]
#[command(name = "cdeq", version, about, long_about = None)]
pub struct Cli {
    /// Where tensors live: `cpu` (the CPU kernels run there), or `cuda` / `cuda:N` (candle's
    /// tensor ops on GPU N; needs a build with `--features cuda`).
    #[arg(long, global = true, default_value = "cpu")]
    pub device: String,
    #[command(subcommand)]
    pub command: Command,
}

/// The device named by `--device`.
pub fn device(name: &str) -> Result<Device> {
    let index = match name {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => i,
            _ => anyhow::bail!("--device {other}: expected cpu, cuda or cuda:N"),
        },
    };
    cuda(index)
}

#[cfg(feature = "cuda")]
fn cuda(index: usize) -> Result<Device> {
    Ok(Device::new_cuda(index)?)
}

#[cfg(not(feature = "cuda"))]
fn cuda(index: usize) -> Result<Device> {
    anyhow::bail!(
        "--device cuda:{index}: this cdeq was built without CUDA; build it with `cargo build --release -p contractive-deq-train --features cuda` (needs the CUDA toolkit)"
    )
}

#[derive(Subcommand)]
pub enum Command {
    /// Train a model from a TOML config (or resume a run).
    Train(train::TrainArgs),
    /// Test accuracy, loss, confusion matrix and solver statistics of a checkpoint.
    Eval(eval::EvalArgs),
    /// Check the contraction certificate (LMI) of W(u) for every test sample, or search one
    /// for any W (--search, --matrix).
    Certify(certify::CertifyArgs),
    /// Classify PNG or JPEG files.
    Predict(predict::PredictArgs),
    /// The architecture and parameter count of a config or checkpoint.
    Info(info::InfoArgs),
    /// Training and evaluation throughput, and the time split of a training step.
    Bench(bench::BenchArgs),
    /// Compare the forward solvers and the backward modes on a trained checkpoint.
    Solvers(solvers::SolversArgs),
}

/// What a command has to say: text for people, JSON for programs (printed instead of the
/// text with `--json`), and a failure that makes the exit status non-zero after the report.
pub struct Report {
    /// The human-readable report.
    pub text: String,
    /// The machine-readable report, where the command has one.
    pub json: Option<serde_json::Value>,
    /// Print the JSON instead of the text.
    pub json_mode: bool,
    /// A failure found by the command (the report is printed first).
    pub failure: Option<String>,
    /// Print the text on stderr (progress-style output of long commands).
    pub stderr: bool,
}

impl Report {
    /// A text-only report.
    pub fn text(text: String) -> Self {
        Report {
            text,
            json: None,
            json_mode: false,
            failure: None,
            stderr: false,
        }
    }

    /// A report with its JSON form.
    pub fn new(text: String, value: &impl serde::Serialize) -> Result<Self> {
        Ok(Report {
            json: Some(serde_json::to_value(value)?),
            ..Report::text(text)
        })
    }

    /// Prints the JSON form when `on`.
    pub fn json(mut self, on: bool) -> Self {
        self.json_mode = on;
        self
    }

    /// Prints the text on stderr.
    pub fn on_stderr(mut self) -> Self {
        self.stderr = true;
        self
    }

    /// Prints the report; the failure, if any, becomes the error.
    pub fn print(self) -> Result<()> {
        match (&self.json, self.json_mode) {
            (Some(v), true) => println!("{v}"),
            _ if self.stderr => eprint!("{}", self.text),
            _ => print!("{}", self.text),
        }
        match self.failure {
            Some(f) => anyhow::bail!(f),
            None => Ok(()),
        }
    }
}

/// Arguments of the commands that read a checkpoint and its test set.
#[derive(Args)]
pub struct CheckpointArgs {
    /// A checkpoint folder (e.g. runs/NAME/best) or a run folder (its best/ is used).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Data folder (default: the cache, as for train).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The checkpoint of `ck` and the batcher of its test set.
pub fn load_checkpoint(
    ck: &CheckpointArgs,
    device: &Device,
) -> Result<(checkpoint::Loaded, contractive_deq_datasets::Batcher)> {
    let l = checkpoint::load(&ck.checkpoint, device)?;
    let split = data::load_split(&l.config, ck.data_dir.as_deref())?;
    let b = data::batcher(&l.config, Arc::new(split.test), false)?;
    Ok((l, b))
}

/// Whether the command works on an image run or a graph run: the one place that asks,
/// from the config or checkpoint its arguments name.
fn kind_of(command: &Command) -> Result<RunKind> {
    let p = |o: &Option<PathBuf>| o.clone();
    let (config, checkpoint) = match command {
        // A resume's run is its folder's last checkpoint.
        Command::Train(a) => (p(&a.config), a.resume.then(|| a.out.join("last"))),
        Command::Eval(a) => (None, Some(a.ck.checkpoint.clone())),
        Command::Certify(a) => (None, p(&a.checkpoint)),
        Command::Predict(a) => (None, Some(a.checkpoint.clone())),
        Command::Info(a) => (p(&a.config), p(&a.checkpoint)),
        Command::Bench(a) => (p(&a.config), p(&a.checkpoint)),
        Command::Solvers(a) => (p(&a.config), p(&a.checkpoint)),
    };
    RunKind::of(config.as_deref(), checkpoint.as_deref())
}

/// Runs the command.
pub fn dispatch(cli: Cli) -> Result<Report> {
    let dev = device(&cli.device)?;
    let kind = kind_of(&cli.command)?;
    if contractive_deq_train::dist::size() > 1 {
        // Every rank must run the same command (one mpirun line gives them the same).
        let line: Vec<String> = std::env::args().skip(1).collect();
        contractive_deq_train::dist::check_agree("the command line", line.join("\0").as_bytes())?;
        if kind == RunKind::Graph && matches!(cli.command, Command::Train(_) | Command::Solvers(_))
        {
            anyhow::bail!(
                "cdeq train and cdeq solvers of a graph model run as one process (its one batch is the whole graph; docs/distributed.md says why): start them without mpirun"
            );
        }
    }
    match cli.command {
        Command::Train(a) => train::run(a, kind, &dev),
        Command::Eval(a) => eval::run(a, kind, &dev),
        Command::Certify(a) => certify::run(a, kind, &dev),
        Command::Predict(a) => predict::run(a, kind, &dev),
        Command::Info(a) => info::run(a, kind, &dev),
        Command::Bench(a) => bench::run(a, kind, &dev),
        Command::Solvers(a) => solvers::run(a, kind, &dev),
    }
}

/// A count that must be at least 1: a measurement of nothing is not a result.
pub fn at_least_one(v: &str) -> std::result::Result<usize, String> {
    match v.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// [`at_least_one`] for u64 counts.
pub fn at_least_one_u64(v: &str) -> std::result::Result<u64, String> {
    at_least_one(v).map(|n| n as u64)
}
