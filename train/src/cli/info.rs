//! `cdeq info`.

use std::path::PathBuf;

use std::fmt::Write;

use anyhow::{bail, Result};
use candle_core::Device;
use clap::Args;
use contractive_deq_train::checkpoint;
use contractive_deq_train::config::TrainConfig;

use super::Report;

#[derive(Args)]
pub struct InfoArgs {
    /// A config file.
    #[arg(long, conflicts_with = "checkpoint")]
    pub config: Option<PathBuf>,
    /// A checkpoint folder or a run folder.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
}

/// Prints the architecture and parameter count.
pub fn run(a: InfoArgs, device: &Device) -> Result<Report> {
    let mut t = String::new();
    let cfg = match (a.config, a.checkpoint) {
        (Some(p), _) => TrainConfig::load(&p)?,
        (None, Some(c)) => checkpoint::load(&c, device)?.config,
        (None, None) => bail!("give --config FILE or --checkpoint DIR"),
    };
    let (vm, _) = checkpoint::build(&cfg, device)?;
    let total = contractive_deq::model::parameter_count(&vm);
    let mut groups: std::collections::BTreeMap<String, usize> = Default::default();
    for (name, v) in checkpoint::trainable(&vm) {
        let key = name.split('.').take(2).collect::<Vec<_>>().join(".");
        *groups.entry(key).or_default() += v.elem_count();
    }
    let m = &cfg.model;
    let _ = writeln!(t, "model: trunk (conv3x3 {}->32, dw3x3+pw 32->64, dw3x3+pw 64->64, fc {}->{}) -> contracting DEQ (n = {}, hypernetworks {:?}, {}) -> linear {}->{}",
        m.in_channels, 64 * (m.image_size / 8) * (m.image_size / 8), m.features, m.deq.n, m.deq.hidden, m.deq.activation.name(), m.deq.n, m.classes);
    let _ = writeln!(
        t,
        "parameterization: c = {}, eps = {}, diagonal {:?}",
        m.deq.param.c, m.deq.param.eps, m.deq.param.diagonal
    );
    let _ = writeln!(
        t,
        "solver: {:?}, max_iter {}, tol {:e}; gradient {:?}",
        m.deq.solver.method, m.deq.solver.max_iter, m.deq.solver.tol, m.deq.gradient
    );
    for (k, v) in groups {
        let _ = writeln!(t, "  {k:<14} {v:>8}");
    }
    let _ = writeln!(t, "parameters: {total}");
    Ok(Report::text(t))
}
