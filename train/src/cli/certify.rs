//! `cdeq certify`.

use std::fmt::Write;

use anyhow::Result;
use candle_core::Device;
use clap::Args;
use contractive_deq_train::{certify, checkpoint};

use super::{load_checkpoint, CheckpointArgs, Report};

#[derive(Args)]
pub struct CertifyArgs {
    #[command(flatten)]
    pub ck: CheckpointArgs,
    /// Check at most this many test samples.
    #[arg(long, default_value_t = usize::MAX)]
    pub limit: usize,
    /// Tolerance on the LMI's largest eigenvalue relative to its norm.
    #[arg(long, default_value_t = 1e-9)]
    pub tol: f64,
    /// Also bound each sample's equilibrium map, ||x*(b) - x*(b')|| <= L ||b - b'||, from the
    /// contraction certificate and from Lyapunov diagonal stability (a small SDP per sample).
    #[arg(long)]
    pub lipschitz: bool,
}

/// Checks the certificate of every test sample's W(u); a failing sample makes the command
/// fail after its report.
pub fn run(a: CertifyArgs, device: &Device) -> Result<Report> {
    if contractive_deq_train::graph::is_graph_checkpoint(&a.ck.checkpoint) {
        return graph(a, device);
    }
    let (l, b) = load_checkpoint(&a.ck, device)?;
    // In f64: the certificate is about the parameterization's W(u), not its f32 rounding.
    let (_vm64, model64) = checkpoint::to_f64(&l, device)?;
    let r = certify::certify(
        &model64,
        &b,
        device,
        candle_core::DType::F64,
        a.limit,
        a.tol,
        a.lipschitz,
    )?;
    let mut t = String::new();
    let _ = writeln!(t, "certificate        {}", r.certificate);
    let _ = writeln!(t, "samples            {}", r.samples);
    let _ = writeln!(t,
        "failures           {} (relative largest eigenvalue above {:e}, or P not positive definite)",
        r.failures, r.tolerance
    );
    let _ = writeln!(
        t,
        "largest eigenvalue min {:.2e} median {:.2e} max {:.2e} (relative to the LMI's norm)",
        r.eigenvalue.min, r.eigenvalue.median, r.eigenvalue.max
    );
    let _ = writeln!(
        t,
        "{}   configured {}, certified with its P and Q: min {:.4} median {:.4} max {:.4}",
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
        "P conditioning     min {:.2e} median {:.2e} max {:.2e} (smallest over largest eigenvalue)",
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
    let mut report = Report::new(t, &r)?.json(a.ck.json);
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
        &a.ck.checkpoint,
        a.ck.data_dir.as_deref(),
        device,
        a.tol,
    )?;
    let mut t = String::new();
    let _ = writeln!(t, "certificate        {}", r.certificate);
    let _ = writeln!(
        t,
        "LMI max eigenvalue {:.3e} (relative; holds at <= {:.0e})",
        r.lmi_relative, a.tol
    );
    if let Some(g) = r.graph_condition {
        let _ = writeln!(
            t,
            "P - 4 (1 - c) Q    {g:.3e} (largest eigenvalue relative to ||P||; holds at <= {:.0e})",
            a.tol
        );
    }
    let _ = writeln!(t, "P min eigenvalue   {:.3e}", r.p_min_eigenvalue);
    let _ = writeln!(
        t,
        "adjacency          {}, spectrum proven in [{:.6}, {:.6}], needed [{}, {}]",
        if r.symmetric {
            "symmetric"
        } else {
            "NOT symmetric"
        },
        r.spectrum.0,
        r.spectrum.1,
        r.spectrum_needed.0,
        r.spectrum_needed.1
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
        if r.certified { "certified" } else { "FAILED" }
    );
    for f in &r.failures {
        let _ = writeln!(t, "  failed: {f}");
    }
    let mut rep = Report::new(t, &r)?.json(a.ck.json);
    if !r.certified {
        rep.failure = Some("the graph certificate does not hold".into());
    }
    Ok(rep)
}
