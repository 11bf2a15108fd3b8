//! `cdeq info`.

use contractive_deq_train::kind::RunKind;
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
pub fn run(a: InfoArgs, kind: RunKind, device: &Device) -> Result<Report> {
    use contractive_deq_train::graph;
    let graph_cfg = match (kind, &a.config, &a.checkpoint) {
        (RunKind::Graph, Some(p), _) => Some(graph::config::GraphTrainConfig::load(p)?),
        (RunKind::Graph, None, Some(c)) => {
            Some(graph::load(c, device, candle_core::DType::F32)?.config)
        }
        _ => None,
    };
    if let Some(cfg) = graph_cfg {
        return graph_info(&cfg, device);
    }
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

/// `cdeq info` of a graph config (sizes not yet filled from the data are reported as such).
fn graph_info(
    cfg: &contractive_deq_train::graph::config::GraphTrainConfig,
    device: &Device,
) -> Result<Report> {
    let m = &cfg.model;
    let mut t = String::new();
    let _ = writeln!(t, "model: encoder {} -> {:?} -> {} (dropout {}) -> contracting graph layer (m = {}, {:?} time, {}) -> linear {} -> {}",
        if m.features == 0 { "features of the data".to_string() } else { m.features.to_string() },
        m.hidden, m.deq.m, m.dropout, m.deq.m, m.deq.param.time, m.deq.activation.name(), m.deq.m,
        if m.classes == 0 { "classes of the data".to_string() } else { m.classes.to_string() });
    let _ = writeln!(
        t,
        "parameterization: rho = {}, c = {}; adjacency {:?}",
        m.deq.param.rho, m.deq.param.c, cfg.data.normalization
    );
    let _ = writeln!(
        t,
        "solver: certified forward iteration, tol {:e}, max_iter {}; adjoint tol {:e}",
        m.deq.solver.tol, m.deq.solver.max_iter, m.deq.adjoint.tol
    );
    if m.features > 0 && m.classes > 0 {
        let (vm, _) = contractive_deq_train::graph::build(cfg, device, candle_core::DType::F32)?;
        let _ = writeln!(
            t,
            "parameters: {}",
            contractive_deq::model::parameter_count(&vm)
        );
    } else {
        let _ = writeln!(t, "parameters: known once the data fills in the sizes (`cdeq info --checkpoint` of a run)");
    }
    Ok(Report::text(t))
}
