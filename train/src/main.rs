//! `cdeq`: train, evaluate, certify and benchmark contracting implicit models.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{bail, Result};
use candle_core::Device;
use clap::{Args, Parser, Subcommand};
use contractive_deq_train::config::TrainConfig;
use contractive_deq_train::{bench, certify, checkpoint, data, evaluate, predict, study, train};

// mimalloc keeps freed pages for reuse: the trunk's large activations are reallocated every
// step, and the system allocator would return them to the OS and fault them in again.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Train and certify contracting deep equilibrium models on the CPU.
#[derive(Parser)]
#[command(name = "cdeq", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a model from a TOML config (or resume a run).
    Train(TrainArgs),
    /// Test accuracy, loss, confusion matrix and solver statistics of a checkpoint.
    Eval(EvalArgs),
    /// Check the contraction certificate (LMI) of W(u) for every test sample.
    Certify(CertifyArgs),
    /// Classify PNG or JPEG files.
    Predict(PredictArgs),
    /// The architecture and parameter count of a config or checkpoint.
    Info(InfoArgs),
    /// Training and evaluation throughput, and the time split of a training step.
    Bench(BenchArgs),
    /// Compare the forward solvers and the backward modes on a trained checkpoint.
    Solvers(SolversArgs),
}

#[derive(Args)]
struct SolversArgs {
    /// A checkpoint folder or a run folder (the trained model).
    #[arg(long, required_unless_present = "config", conflicts_with = "config")]
    checkpoint: Option<PathBuf>,
    /// A config: the model at its seeded initialization instead of a checkpoint.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Data folder (default: the cache).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Iteration budget of every forward solver.
    #[arg(long, default_value_t = 200)]
    max_iter: usize,
    /// Test images used.
    #[arg(long, default_value_t = 10000)]
    limit: usize,
    /// Batches on which the backward modes are compared.
    #[arg(long, default_value_t = 4)]
    grad_batches: usize,
}

#[derive(Args)]
struct TrainArgs {
    /// The run's config, e.g. train/configs/mnist.toml.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Data folder; without it the data set is looked for (and downloaded) in the cache
    /// ($XDG_CACHE_HOME or ~/.cache, then contractive-deq/<dataset>).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// The run folder: checkpoints last/ and best/, metrics.jsonl, plots. One trainer at a
    /// time: a second one on the same folder is refused (the lock is .lock in it).
    #[arg(long, default_value = "runs/default")]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint (same epoch, step, optimizer,
    /// schedule and data order). The config is taken from the checkpoint.
    #[arg(long)]
    resume: bool,
    /// Override the number of epochs (also to extend a resumed run).
    #[arg(long)]
    epochs: Option<usize>,
    /// Override the seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Stop after this many optimizer steps (a checkpoint is written first).
    #[arg(long)]
    max_steps: Option<u64>,
    /// Do not draw PNG plots.
    #[arg(long)]
    no_plots: bool,
    /// Start a fresh run in --out even if it holds another run's checkpoints or metrics
    /// (they are deleted first); without it such a folder is refused.
    #[arg(long, conflicts_with = "resume")]
    force: bool,
    /// Override one config value, KEY=VALUE with KEY a dotted path as in the TOML file
    /// (e.g. --set model.deq.param.rho=0.5 --set 'model.deq.solver.method="anderson"');
    /// repeatable, checked like the file, recorded in the run's config.toml.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

#[derive(Args)]
struct CheckpointArgs {
    /// A checkpoint folder (e.g. runs/NAME/best) or a run folder (its best/ is used).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Data folder (default: the cache, as for train).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct EvalArgs {
    #[command(flatten)]
    ck: CheckpointArgs,
    /// Also draw a PNG grid of test predictions here.
    #[arg(long)]
    predictions: Option<PathBuf>,
}

#[derive(Args)]
struct CertifyArgs {
    #[command(flatten)]
    ck: CheckpointArgs,
    /// Check at most this many test samples.
    #[arg(long, default_value_t = usize::MAX)]
    limit: usize,
    /// Tolerance on the LMI's largest eigenvalue relative to its norm.
    #[arg(long, default_value_t = 1e-9)]
    tol: f64,
}

#[derive(Args)]
struct PredictArgs {
    /// A checkpoint folder or a run folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Print JSON on stdout.
    #[arg(long)]
    json: bool,
    /// PNG or JPEG files.
    #[arg(required = true)]
    images: Vec<PathBuf>,
}

#[derive(Args)]
struct InfoArgs {
    /// A config file.
    #[arg(long, conflicts_with = "checkpoint")]
    config: Option<PathBuf>,
    /// A checkpoint folder or a run folder.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
}

#[derive(Args)]
struct BenchArgs {
    /// The config to measure (default: the checkpoint's, with --checkpoint).
    #[arg(long, required_unless_present = "checkpoint")]
    config: Option<PathBuf>,
    /// Measure from the weights of this checkpoint (or run folder) instead of the seeded
    /// initialization: the solvers then take as many iterations as in training.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Data folder (default: the cache).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Warm-up steps.
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    /// Steps per measured run.
    #[arg(long, default_value_t = 10)]
    steps: usize,
    /// Measured runs (the median is reported).
    #[arg(long, default_value_t = 3)]
    runs: usize,
    /// Also measure candle's own ops (fast kernels off) in the same run, for the ratio.
    #[arg(long)]
    baseline: bool,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

fn load_checkpoint(
    ck: &CheckpointArgs,
) -> Result<(checkpoint::Loaded, contractive_deq_datasets::Batcher)> {
    let device = Device::Cpu;
    let l = checkpoint::load(&ck.checkpoint, &device)?;
    let split = data::load_split(&l.config, ck.data_dir.as_deref())?;
    let b = data::batcher(&l.config, Arc::new(split.test), false)?;
    Ok((l, b))
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train(a) => {
            if a.resume && !a.set.is_empty() {
                bail!("--set with --resume: a resumed run keeps the config saved in its checkpoint (only --epochs may change)");
            }
            let mut cfg = match (&a.config, a.resume) {
                (Some(p), true) => {
                    // The checkpoint's config is the run's: a different file is refused
                    // rather than silently ignored (only the epochs may change).
                    let mine = TrainConfig::load(p)?.with_overrides(&a.set)?;
                    let theirs = checkpoint::load(&a.out.join("last"), &Device::Cpu)?.config;
                    let mut same = mine.clone();
                    same.train.epochs = theirs.train.epochs;
                    if same != theirs {
                        bail!(
                            "--resume continues with the config saved in {}; {} differs from it (beyond train.epochs): drop --config to resume, or start a new run",
                            a.out.join("last/config.toml").display(),
                            p.display()
                        );
                    }
                    mine
                }
                (Some(p), false) => TrainConfig::load(p)?,
                (None, true) => checkpoint::load(&a.out.join("last"), &Device::Cpu)?.config,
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
            let opts = train::TrainOptions {
                out: a.out,
                data_dir: a.data_dir,
                resume: a.resume,
                max_steps: a.max_steps,
                plots: !a.no_plots,
                force: a.force,
            };
            let state = train::train(cfg.clone(), &opts)?;
            eprintln!("{}", train::summary(&cfg, &state));
        }
        Command::Eval(a) => {
            let (l, b) = load_checkpoint(&a.ck)?;
            let r = evaluate::evaluate(&l.model, &b, &Device::Cpu)?;
            if let Some(png) = &a.predictions {
                contractive_deq_train::plot::prediction_grid(png, &l.model, &b, &Device::Cpu)?;
            }
            if a.ck.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                r.print();
            }
        }
        Command::Certify(a) => {
            let (l, b) = load_checkpoint(&a.ck)?;
            // In f64: the certificate is about the parameterization's W(u), not its f32 rounding.
            let (_vm64, model64) = checkpoint::to_f64(&l, &Device::Cpu)?;
            let r = certify::certify(
                &model64,
                &b,
                &Device::Cpu,
                candle_core::DType::F64,
                a.limit,
                a.tol,
            )?;
            if a.ck.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("certificate        {}", r.certificate);
                println!("samples            {}", r.samples);
                println!(
                    "failures           {} (relative largest eigenvalue above {:e}, or P not positive definite)",
                    r.failures, r.tolerance
                );
                println!(
                    "largest eigenvalue min {:.2e} median {:.2e} max {:.2e} (relative to the LMI's norm)",
                    r.eigenvalue.min, r.eigenvalue.median, r.eigenvalue.max
                );
                println!(
                    "{}   configured {}, certified with its P and Q: min {:.4} median {:.4} max {:.4}",
                    if r.certificate == "fr_disc_mone" { "contraction factor" } else { "contraction rate  " },
                    r.configured_rate, r.certified_rate.min, r.certified_rate.median, r.certified_rate.max
                );
                println!(
                    "P conditioning     min {:.2e} median {:.2e} max {:.2e} (smallest over largest eigenvalue)",
                    r.p_conditioning.min, r.p_conditioning.median, r.p_conditioning.max
                );
                println!(
                    "solver steps       min {} median {} max {}",
                    r.solver_steps.min, r.solver_steps.median, r.solver_steps.max
                );
            }
            if r.failures > 0 {
                bail!(
                    "{} of {} samples fail the certificate",
                    r.failures,
                    r.samples
                );
            }
        }
        Command::Predict(a) => {
            let l = checkpoint::load(&a.checkpoint, &Device::Cpu)?;
            let classes = if l.state.classes.is_empty() {
                (0..l.config.model.classes).map(|i| i.to_string()).collect()
            } else {
                l.state.classes.clone()
            };
            let preds = predict::predict(&l.model, &l.config, &classes, &a.images, &Device::Cpu)?;
            if a.json {
                println!("{}", serde_json::to_string(&preds)?);
            } else {
                for p in preds {
                    let probs: Vec<String> =
                        p.probabilities.iter().map(|v| format!("{v:.3}")).collect();
                    println!(
                        "{}: {} ({:.1}%)  [{}]",
                        p.file,
                        p.class,
                        100.0 * p.probabilities[p.index],
                        probs.join(" ")
                    );
                }
            }
        }
        Command::Info(a) => {
            let cfg = match (a.config, a.checkpoint) {
                (Some(p), _) => TrainConfig::load(&p)?,
                (None, Some(c)) => checkpoint::load(&c, &Device::Cpu)?.config,
                (None, None) => bail!("give --config FILE or --checkpoint DIR"),
            };
            let (vm, _) = checkpoint::build(&cfg, &Device::Cpu)?;
            let total = contractive_deq::model::parameter_count(&vm);
            let mut groups: std::collections::BTreeMap<String, usize> = Default::default();
            for (name, v) in checkpoint::trainable(&vm) {
                let key = name.split('.').take(2).collect::<Vec<_>>().join(".");
                *groups.entry(key).or_default() += v.elem_count();
            }
            let m = &cfg.model;
            println!("model: trunk (conv3x3 {}->32, dw3x3+pw 32->64, dw3x3+pw 64->64, fc {}->{}) -> contracting DEQ (n = {}, hypernetworks {:?}, {}) -> linear {}->{}",
                m.in_channels, 64 * (m.image_size / 8) * (m.image_size / 8), m.features, m.deq.n, m.deq.hidden, m.deq.activation.name(), m.deq.n, m.classes);
            println!(
                "parameterization: c = {}, eps = {}, diagonal {:?}",
                m.deq.param.c, m.deq.param.eps, m.deq.param.diagonal
            );
            println!(
                "solver: {:?}, max_iter {}, tol {:e}; gradient {:?}",
                m.deq.solver.method, m.deq.solver.max_iter, m.deq.solver.tol, m.deq.gradient
            );
            for (k, v) in groups {
                println!("  {k:<14} {v:>8}");
            }
            println!("parameters: {total}");
        }
        Command::Solvers(a) => {
            let (varmap, mut model, cfg) = match (&a.checkpoint, &a.config) {
                (Some(ck), _) => {
                    let l = checkpoint::load(ck, &Device::Cpu)?;
                    (l.varmap, l.model, l.config)
                }
                (None, Some(c)) => {
                    let cfg = TrainConfig::load(c)?;
                    let (vm, m) = checkpoint::build(&cfg, &Device::Cpu)?;
                    contractive_deq::model::seeded_init(&vm, cfg.seed, &cfg.model)?;
                    (vm, m, cfg)
                }
                (None, None) => bail!("give --checkpoint DIR or --config FILE"),
            };
            let split = data::load_split(&cfg, a.data_dir.as_deref())?;
            let b = data::batcher(&cfg, Arc::new(split.test), false)?;
            let vars: Vec<candle_core::Var> = checkpoint::trainable(&varmap)
                .into_iter()
                .map(|(_, v)| v)
                .collect();
            let r = study::study(
                &mut model,
                &vars,
                &b,
                &Device::Cpu,
                a.max_iter,
                a.limit,
                a.grad_batches,
            )?;
            if a.json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!(
                    "forward solvers (tolerance {:e}, budget {} iterations):",
                    r.tol, a.max_iter
                );
                println!(
                    "  {:<34} {:>10} {:>6} {:>10} {:>9} {:>9}",
                    "solver", "mean steps", "max", "converged", "solve s", "accuracy"
                );
                for f in &r.forward {
                    println!(
                        "  {:<34} {:>10.1} {:>6} {:>9.2}% {:>9.3} {:>8.2}%",
                        f.solver,
                        f.mean_steps,
                        f.max_steps,
                        100.0 * f.converged,
                        f.solve_seconds,
                        100.0 * f.accuracy
                    );
                    if let (Some(e), Some(w), Some(n)) =
                        (f.max_error_bound, f.within_apriori, f.max_apriori_steps)
                    {
                        println!(
                            "  {:<34} certified error <= {e:.2e}; {:.2}% converged within the a-priori bound (largest bound {n} iterations)",
                            "",
                            100.0 * w
                        );
                    }
                }
                println!("backward modes (training loss, tight forward solve):");
                for bw in &r.backward {
                    println!(
                        "  {:<20} {:>8.1} ms per batch, relative difference from direct {:.2e}",
                        bw.mode,
                        1e3 * bw.backward_seconds,
                        bw.relative_difference
                    );
                }
            }
        }
        Command::Bench(a) => {
            let cfg = match (&a.config, &a.checkpoint) {
                (Some(p), _) => TrainConfig::load(p)?,
                (None, Some(ck)) => {
                    TrainConfig::load(&checkpoint::resolve(ck).join("config.toml"))?
                }
                (None, None) => bail!("--config or --checkpoint is required"),
            };
            let weights = a.checkpoint.as_deref();
            let r = bench::bench(
                &cfg,
                a.data_dir.as_deref(),
                a.warmup,
                a.steps.max(1),
                a.runs.max(1),
                weights,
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
                )?)
            } else {
                None
            };
            if a.json {
                let mut v = serde_json::to_value(&r)?;
                if let Some(b) = &base {
                    v["baseline_train_images_per_s"] = b.train_images_per_s.into();
                    v["baseline_eval_images_per_s"] = b.eval_images_per_s.into();
                }
                println!("{v}");
            } else {
                if let Some(b) = &base {
                    println!(
                        "candle's own ops (fast kernels off): training {:.0} images/s, evaluation {:.0} images/s; the fast kernels: {:.1}x and {:.1}x",
                        b.train_images_per_s,
                        b.eval_images_per_s,
                        r.train_images_per_s / b.train_images_per_s,
                        r.eval_images_per_s / b.eval_images_per_s
                    );
                }
                println!("batch {}: training {:.0} images/s, evaluation {:.0} images/s (median of {} runs of {} steps)", r.batch_size, r.train_images_per_s, r.eval_images_per_s, a.runs, a.steps);
                println!("mean solver iterations: {:.1}", r.mean_solver_steps);
                println!("time split of a training step (ms):");
                for (n, v) in &r.split {
                    println!("  {n:<58} {:8.2}", 1e3 * v);
                }
            }
        }
    }
    Ok(())
}

/// `msg` up to the first line of a backtrace ("stack backtrace:" or a frame "  12: name").
fn without_backtrace(msg: &str) -> String {
    let mut kept = Vec::new();
    for line in msg.lines() {
        let t = line.trim_start();
        let frame = t
            .split_once(": ")
            .is_some_and(|(n, _)| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
        if frame || t == "stack backtrace:" {
            break;
        }
        kept.push(line);
    }
    kept.join("\n").trim().to_string()
}

fn main() -> ExitCode {
    // Thread settings the kernels are measured with (a value set by the user wins).
    contractive_deq::threads::configure_threads();
    // mimalloc returns freed pages to the OS after 10 ms and faults them in again on the next
    // step (the kernel's page clearing was 11% of a training step): keep them. The option is
    // `mi_option_purge_delay` (index 15 in mimalloc v2 and v3), -1 = never purge.
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a plain integer option of the allocator; no memory is touched.
        unsafe { libmimalloc_sys::mi_option_set(15, -1) };
    }
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the error and its causes (without the backtrace candle appends to
            // its errors when RUST_BACKTRACE is set).
            let chain: Vec<String> = e
                .chain()
                .map(|c| without_backtrace(&c.to_string()))
                .filter(|l| !l.is_empty())
                .collect();
            eprintln!("error: {}", chain.join(": "));
            ExitCode::FAILURE
        }
    }
}
