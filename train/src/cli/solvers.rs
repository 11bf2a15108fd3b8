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
    /// damped iteration (about 0.024 s a sample for n = 32 on 2 cores: 4 minutes for the
    /// 10,000 MNIST test samples; see docs/forward-iteration.md).
    #[arg(long)]
    pub searched_certificate: bool,
    /// Anytime inference instead of the study: the eval solver stopped at iteration budgets
    /// 1, 2, 3, 4, 6, 8, ... up to --max-iter, with the test accuracy and the largest
    /// certified error bound at each, as a table and as this PNG plot (image and graph models).
    #[arg(long, value_name = "PNG")]
    pub budget_curve: Option<PathBuf>,
}

/// Every forward solver and both backward modes on the same model.
pub fn run(a: SolversArgs, kind: RunKind, device: &Device) -> Result<Report> {
    if let Some(png) = a.budget_curve.clone() {
        return budget_curve(a, &png, kind, device);
    }
    if kind == RunKind::Graph {
        anyhow::bail!("graph models have one solver, certified forward iteration: `cdeq eval` reports it, `cdeq bench` times it and `cdeq solvers --budget-curve PNG` gives its accuracy and certified bound at each iteration budget");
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

/// `cdeq solvers --budget-curve PNG`.
fn budget_curve(
    a: SolversArgs,
    png: &std::path::Path,
    kind: RunKind,
    device: &Device,
) -> Result<Report> {
    let budgets = study::budgets(a.max_iter.max(1));
    let (rows, what, tol) = if kind == RunKind::Graph {
        use contractive_deq_train::graph;
        let Some(ck) = &a.checkpoint else {
            bail!("--budget-curve on a graph model needs --checkpoint DIR");
        };
        let mut l = graph::load(ck, device, candle_core::DType::F32)?;
        let data = graph::load_data(&l.config, a.data_dir.as_deref(), device)?;
        let tol = l.model.deq().config().solver.tol;
        let rows = graph::budget_curve(&mut l.model, &data, &budgets)?;
        (
            rows,
            format!(
                "{} (graph, {} test nodes)",
                ck.display(),
                data.test.dims1()?
            ),
            tol,
        )
    } else {
        let (mut model, cfg, name) = match (&a.checkpoint, &a.config) {
            (Some(ck), _) => {
                let l = checkpoint::load(ck, device)?;
                (l.model, l.config, ck.display().to_string())
            }
            (None, Some(c)) => {
                let cfg = TrainConfig::load(c)?;
                let (vm, m) = checkpoint::build(&cfg, device)?;
                contractive_deq::model::seeded_init(&vm, cfg.seed, &cfg.model)?;
                (m, cfg, format!("{} (seeded initialization)", c.display()))
            }
            (None, None) => bail!("give --checkpoint DIR or --config FILE"),
        };
        let split = data::load_split(&cfg, a.data_dir.as_deref())?;
        let b = data::batcher(&cfg, Arc::new(split.test), false)?;
        let deq = model.deq().config();
        let tol = deq.eval_solver.unwrap_or(deq.solver).tol;
        let rows = study::budget_curve(&mut model, &b, device, &budgets, a.limit)?;
        let n = a.limit.min(b.set().len());
        (rows, format!("{name} ({n} test images)"), tol)
    };
    // Over several MPI ranks rank 0 alone draws.
    if contractive_deq_train::dist::is_root() {
        contractive_deq_train::plot::budget_curve(
            png,
            &format!("anytime inference: {what}"),
            &rows,
        )?;
    }
    let mut t = String::new();
    let _ = writeln!(t, "anytime inference: {what}, the eval solver stopped at each budget (tolerance {tol:e}, no fallback)");
    let _ = writeln!(
        t,
        "  {:>7} {:>9} {:>26} {:>10} {:>11}",
        "budget", "accuracy", "largest certified error", "converged", "mean steps"
    );
    for r in &rows {
        let bound = if r.max_error_bound.is_nan() {
            "- (no bound)".to_string()
        } else {
            format!("{:.2e}", r.max_error_bound)
        };
        let _ = writeln!(
            t,
            "  {:>7} {:>8.2}% {:>26} {:>9.2}% {:>11.1}",
            r.budget,
            100.0 * r.accuracy,
            bound,
            100.0 * r.converged,
            r.mean_steps
        );
    }
    let _ = writeln!(t, "plot: {}", png.display());
    #[derive(serde::Serialize)]
    struct Curve<'a> {
        model: &'a str,
        tol: f64,
        plot: String,
        budgets: &'a [study::BudgetRow],
    }
    let curve = Curve {
        model: &what,
        tol,
        plot: png.display().to_string(),
        budgets: &rows,
    };
    Ok(Report::new(t, &curve)?.json(a.json))
}
