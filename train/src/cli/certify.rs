//! `cdeq certify`.

use contractive_deq_train::kind::RunKind;
use std::fmt::Write;

use anyhow::Result;
use candle_core::Device;
use clap::Args;
use contractive_deq_train::{certify, checkpoint};

use std::path::PathBuf;

use contractive_deq::search::SearchConfig;
use contractive_deq_train::search::{self as csearch, SearchReport};

use super::{load_checkpoint, CheckpointArgs, Report};

impl CertifyArgs {
    fn checkpoint_args(&self) -> CheckpointArgs {
        CheckpointArgs {
            checkpoint: self
                .checkpoint
                .clone()
                .expect("clap requires --checkpoint or --matrix"),
            data_dir: self.data_dir.clone(),
            json: self.json,
        }
    }
}

/// `--search` / `--matrix`: the best certified rate per condition, per sample.
fn search(a: CertifyArgs, kind: RunKind, device: &Device) -> Result<Report> {
    let conditions = csearch::conditions(&a.conditions)?;
    if !(a.search_tol > 0.0 && a.search_tol < 1.0) {
        anyhow::bail!("--search-tol {}: expected a value in (0, 1)", a.search_tol);
    }
    let cfg = SearchConfig {
        tol: a.search_tol,
        ..SearchConfig::default()
    };
    // Over several MPI ranks only rank 0 writes the lines.
    let mut file = match a
        .output
        .as_ref()
        .filter(|_| contractive_deq_train::dist::is_root())
    {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p)
                .map_err(|e| anyhow::anyhow!("--output {}: {e}", p.display()))?,
        )),
        None => None,
    };
    let out = file.as_mut().map(|f| f as &mut dyn std::io::Write);
    let r = match &a.matrix {
        Some(path) => {
            csearch::search_file(path, a.tensor.as_deref(), a.limit, conditions, &cfg, out)?
        }
        None => {
            let ck = a.checkpoint_args();
            if kind == RunKind::Graph {
                anyhow::bail!("--search: graph checkpoints have one W; save it and use --matrix");
            }
            let (l, b) = load_checkpoint(&ck, device)?;
            let (_vm64, model64) = checkpoint::to_f64(&l, device)?;
            csearch::search_checkpoint(
                &model64,
                &b,
                device,
                a.limit,
                conditions,
                &cfg,
                out,
                a.save_matrices.as_deref(),
            )?
        }
    };
    let mut report = Report::new(search_text(&r), &r)?.json(a.json);
    if r.uncertified > 0 {
        report.failure = Some(format!(
            "{} of {} matrices are certified under none of the conditions asked",
            r.uncertified, r.samples
        ));
    }
    Ok(report)
}

fn search_text(r: &SearchReport) -> String {
    let mut t = String::new();
    let _ = writeln!(
        t,
        "searched {} matrices of size {} in {:.1} s (P > 0 and diagonal Q > 0 per condition, re-checked exactly)",
        r.samples, r.n, r.seconds
    );
    let _ = writeln!(
        t,
        "{:<14} {:>10}  {:>5}  {:>27}  {:>10}",
        "condition", "certified", "rate", "min / median / max", "s/sample"
    );
    for c in &r.conditions {
        let rate = if c.certified > 0 {
            format!(
                "{:.4} / {:.4} / {:.4}",
                c.rate.min, c.rate.median, c.rate.max
            )
        } else {
            "-".to_string()
        };
        let _ = writeln!(
            t,
            "{:<14} {:>9.1}%  {:>5}  {:>27}  {:>10.3}{}",
            c.condition,
            100.0 * c.certified_fraction,
            c.rate_kind,
            rate,
            c.seconds_per_sample,
            match (c.ruled_out, c.not_converged) {
                (0, 0) => String::new(),
                (r, 0) => format!("  ({r} ruled out by the spectrum)"),
                (0, m) => format!("  ({m} searches hit the Newton budget)"),
                (r, m) =>
                    format!("  ({r} ruled out by the spectrum, {m} searches hit the Newton budget)"),
            }
        );
    }
    t
}

#[derive(Args)]
#[command(group(clap::ArgGroup::new("what").required(true).args(["checkpoint", "matrix"])))]
pub struct CertifyArgs {
    /// A checkpoint folder (e.g. runs/NAME/best) or a run folder (its best/ is used).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Data folder (default: the cache, as for train).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Certify the W in this file instead of a checkpoint's: a .npy or .safetensors tensor,
    /// n x n or a batch b x n x n (implies --search).
    #[arg(long)]
    pub matrix: Option<PathBuf>,
    /// The tensor to read from a safetensors file with several.
    #[arg(long, requires = "matrix")]
    pub tensor: Option<String>,
    /// Instead of checking the parameterization's own P and Q, search P > 0 and diagonal
    /// Q > 0 for each sample's W(u) under the conditions of Table I: the sharpest rate of
    /// each, every certificate re-checked exactly.
    #[arg(long)]
    pub search: bool,
    /// Conditions to search, comma-separated (default all eight): fr_cts_mone, fr_cts_cone,
    /// fr_disc_mone, fr_disc_cone, h_cts_mone, h_cts_cone, h_disc_mone, h_disc_cone.
    #[arg(long, value_delimiter = ',')]
    pub conditions: Vec<String>,
    /// Write one JSON line per sample and condition to this file (with --search).
    #[arg(long)]
    pub output: Option<PathBuf>,
    /// Also write the searched samples' W(u) to this .npy file (b x n x n, f64, test-set
    /// order), so that `--matrix FILE` reproduces the search without the model or the data.
    #[arg(long, requires = "search", conflicts_with = "matrix")]
    pub save_matrices: Option<PathBuf>,
    /// Relative tolerance of the search on 2 (1 - c) or rho^2.
    #[arg(long, default_value_t = 1e-4)]
    pub search_tol: f64,
    /// Check at most this many test samples.
    #[arg(long, default_value_t = usize::MAX)]
    pub limit: usize,
    /// The proven margin each sample's LMI must have, relative to its norm (>= 0; 0: the
    /// LMI proven negative definite with rounding accounted for is enough).
    #[arg(long, default_value_t = 0.0)]
    pub min_margin: f64,
    /// Which W(u) to certify: `model`, the values the checkpoint computes in the dtype it
    /// runs in (what eval and the solver use), or `f64`, the parameterization evaluated in
    /// f64 (its map, without the f32 rounding of W(u)).
    #[arg(long, value_enum, default_value_t = Precision::Model)]
    pub precision: Precision,
    /// Also bound each sample's equilibrium map, ||x*(b) - x*(b')|| <= L ||b - b'||, from the
    /// contraction certificate and from Lyapunov diagonal stability (a small SDP per sample).
    #[arg(long)]
    pub lipschitz: bool,
}

/// The W(u) `cdeq certify` checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Precision {
    /// As the model computes it (its dtype, f32 for the committed checkpoints).
    Model,
    /// The parameterization evaluated in f64.
    F64,
}

/// Checks the certificate of every test sample's W(u); a failing sample makes the command
/// fail after its report.
pub fn run(a: CertifyArgs, kind: RunKind, device: &Device) -> Result<Report> {
    if !(a.matrix.is_some() || a.search) && (a.output.is_some() || !a.conditions.is_empty()) {
        anyhow::bail!("--output and --conditions belong to --search (or --matrix)");
    }
    if a.matrix.is_some() || a.search {
        return search(a, kind, device);
    }
    let ck = a.checkpoint_args();
    if kind == RunKind::Graph {
        return graph(a, device);
    }
    if !(a.min_margin >= 0.0 && a.min_margin < 1.0) {
        anyhow::bail!(
            "--min-margin {}: expected a value in [0, 1) (a negative margin would accept a violated LMI)",
            a.min_margin
        );
    }
    let (l, b) = load_checkpoint(&ck, device)?;
    let r = match a.precision {
        Precision::F64 => {
            let (_vm64, model64) = checkpoint::to_f64(&l, device)?;
            certify::certify(
                &model64,
                &b,
                device,
                candle_core::DType::F64,
                a.limit,
                a.min_margin,
                a.lipschitz,
            )?
        }
        Precision::Model => certify::certify(
            &l.model,
            &b,
            device,
            candle_core::DType::F32,
            a.limit,
            a.min_margin,
            a.lipschitz,
        )?,
    };
    let mut t = String::new();
    let _ = writeln!(t, "certificate        {}", r.certificate);
    let _ = writeln!(
        t,
        "W(u) certified     {} (as computed, exactly as stored)",
        r.dtype
    );
    let _ = writeln!(t, "samples            {}", r.samples);
    let _ = writeln!(
        t,
        "failures           {} (LMI or P > 0 not proven, or proven margin below {:e})",
        r.failures, r.min_margin
    );
    let _ = writeln!(
        t,
        "proven margin      min {:.2e} median {:.2e} max {:.2e} (lambda_max <= -margin ||M||, rounding included)",
        r.margin.min, r.margin.median, r.margin.max
    );
    let _ = writeln!(
        t,
        "largest eigenvalue min {:.2e} median {:.2e} max {:.2e} (computed, relative; an estimate)",
        r.eigenvalue.min, r.eigenvalue.median, r.eigenvalue.max
    );
    let _ = writeln!(
        t,
        "{}   configured {}, proven with its P and Q: min {:.4} median {:.4} max {:.4}",
        if r.certificate == "fr_disc_mone" {
            "contraction factor"
        } else {
            "contraction rate  "
        },
        r.configured_rate,
        r.certified_rate.min,
        r.certified_rate.median,
        r.certified_rate.max
    );
    let _ =
        writeln!(t,
        "P conditioning     min {:.2e} median {:.2e} max {:.2e} (proven lower bound of smallest over largest eigenvalue)",
        r.p_conditioning.min, r.p_conditioning.median, r.p_conditioning.max
    );
    let _ = writeln!(
        t,
        "solver steps       min {} median {} max {}",
        r.solver_steps.min, r.solver_steps.median, r.solver_steps.max
    );
    if let Some(l) = &r.lipschitz {
        let _ = writeln!(
            t,
            "Lipschitz bound of b -> x*(b), per sample ({:.1} ms each):",
            1e3 * l.seconds_per_sample
        );
        let _ = writeln!(
            t,
            "  contraction      min {:.3} median {:.3} max {:.3}",
            l.contraction.min, l.contraction.median, l.contraction.max
        );
        let _ = writeln!(t, "  diag. stability  min {:.3} median {:.3} max {:.3} ({} of {} samples diagonally stable)", l.diagonal_stability.min, l.diagonal_stability.median, l.diagonal_stability.max, l.diagonally_stable, r.samples);
        let _ = writeln!(
            t,
            "  the smaller      min {:.3} median {:.3} max {:.3}",
            l.bound.min, l.bound.median, l.bound.max
        );
    }
    let mut report = Report::new(t, &r)?.json(a.json);
    if r.failures > 0 {
        report.failure = Some(format!(
            "{} of {} samples fail the certificate",
            r.failures, r.samples
        ));
    }
    Ok(report)
}

/// `cdeq certify` on a graph checkpoint: W's LMI (and the graph condition), P > 0, the
/// adjacency's symmetry and proven spectrum, the equilibrium's certified bound.
fn graph(a: CertifyArgs, device: &Device) -> Result<Report> {
    let r = contractive_deq_train::graph::run::certify(
        &a.checkpoint_args().checkpoint,
        a.data_dir.as_deref(),
        device,
        a.min_margin,
    )?;
    let mut t = String::new();
    let _ = writeln!(t, "certificate        {}", r.condition);
    let _ = writeln!(
        t,
        "LMI proven margin  {:.3e} (relative; required >= {:e}; computed largest eigenvalue {:.3e})",
        r.lmi_margin, a.min_margin, r.lmi_relative
    );
    if let Some(g) = r.graph_condition {
        let _ = writeln!(
            t,
            "P - 4 (1 - c) Q    proven margin {g:.3e} (relative; > 0 proves P < 4 (1 - c) Q)"
        );
    }
    let _ = writeln!(
        t,
        "P                  smallest eigenvalue proven >= {:.3e}, conditioning >= {:.3e}",
        r.p_min_eigenvalue, r.p_conditioning
    );
    let _ = writeln!(
        t,
        "adjacency          {}, ||A||_2 proven <= {:.6}{}; needed: {}",
        if r.symmetric { "symmetric" } else { "directed" },
        r.norm_bound,
        r.spectrum.map_or(String::new(), |(lo, hi)| format!(
            ", spectrum proven in [{lo:.6}, {hi:.6}]"
        )),
        r.adjacency_needed
    );
    let _ = writeln!(
        t,
        "iteration          step {:.4}, factor {:.4}",
        r.step, r.factor
    );
    let _ = writeln!(
        t,
        "equilibrium        {} iterations (a-priori bound {}), certified relative error {:.2e}",
        r.iterations, r.apriori, r.error_bound
    );
    let _ = writeln!(
        t,
        "result             {}",
        if r.summary.certified {
            "certified"
        } else {
            "FAILED"
        }
    );
    for f in &r.failure_reasons {
        let _ = writeln!(t, "  failed: {f}");
    }
    let mut rep = Report::new(t, &r)?.json(a.json);
    if !r.summary.certified {
        rep.failure = Some("the graph certificate does not hold".into());
    }
    Ok(rep)
}
