//! `cdeq solvers`.

use contractive_deq_train::kind::RunKind;
use std::path::PathBuf;
use std::sync::Arc;

use std::fmt::Write;

use anyhow::{bail, Result};
use candle_core::Device;
use clap::Args;
use contractive_deq_train::config::TrainConfig;
use contractive_deq_train::{checkpoint, data, study};

use super::Report;

#[derive(Args)]
pub struct SolversArgs {
    /// A checkpoint folder or a run folder (the trained model).
    #[arg(long, required_unless_present = "config", conflicts_with = "config")]
    pub checkpoint: Option<PathBuf>,
    /// A config: the model at its seeded initialization instead of a checkpoint.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Data folder (default: the cache).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Iteration budget of every forward solver.
    #[arg(long, default_value_t = 200)]
    pub max_iter: usize,
    /// Test images used.
    #[arg(long, default_value_t = 10000, value_parser = super::at_least_one)]
    pub limit: usize,
    /// Batches on which the backward modes are compared.
    #[arg(long, default_value_t = 4)]
    pub grad_batches: usize,
    /// Also run certified forward iteration with a certificate searched per sample for the
    /// damped iteration (about 0.3 s a sample for n = 32; see docs/forward-iteration.md).
    #[arg(long)]
    pub searched_certificate: bool,
}

/// Every forward solver and both backward modes on the same model.
pub fn run(a: SolversArgs, kind: RunKind, device: &Device) -> Result<Report> {
    if kind == RunKind::Graph {
        anyhow::bail!("graph models have one solver, certified forward iteration: `cdeq eval` reports it and `cdeq bench` times it");
    }
    let (varmap, mut model, cfg) = match (&a.checkpoint, &a.config) {
        (Some(ck), _) => {
            let l = checkpoint::load(ck, device)?;
            (l.varmap, l.model, l.config)
        }
        (None, Some(c)) => {
            let cfg = TrainConfig::load(c)?;
            let (vm, m) = checkpoint::build(&cfg, device)?;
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
        device,
        study::StudyOptions {
            max_iter: a.max_iter,
            limit: a.limit,
            grad_batches: a.grad_batches,
            searched: a.searched_certificate,
        },
    )?;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "forward solvers (tolerance {:e}, budget {} iterations):",
        r.tol, a.max_iter
    );
    let _ = writeln!(
        t,
        "  {:<50} {:>10} {:>6} {:>10} {:>9} {:>9}",
        "solver", "mean steps", "max", "converged", "solve s", "accuracy"
    );
    for f in &r.forward {
        let _ = writeln!(
            t,
            "  {:<50} {:>10.1} {:>6} {:>9.2}% {:>9.3} {:>8.2}%",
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
            let _ = writeln!(t,
                "  {:<50} certified error <= {e:.2e}; {:.2}% converged within the a-priori bound (largest bound {n} iterations)",
                "",
                100.0 * w
            );
        }
    }
    let _ = writeln!(t, "backward modes (training loss, tight forward solve):");
    for bw in &r.backward {
        let bounds = match (bw.max_error_bound, bw.max_apriori_bound) {
            (Some(b), Some(a)) => {
                format!("; adjoint error <= {b:.2e} proven, <= {a:.2e} a priori")
            }
            (Some(b), None) => format!("; adjoint error <= {b:.2e} proven"),
            _ => String::new(),
        };
        let _ = writeln!(
            t,
            "  {:<36} {:>8.1} ms per batch, relative difference from direct {:.2e}{bounds}",
            bw.mode,
            1e3 * bw.backward_seconds,
            bw.relative_difference
        );
    }
    for why in &r.skipped {
        let _ = writeln!(t, "  skipped {why}");
    }
    Ok(Report::new(t, &r)?.json(a.json))
}
