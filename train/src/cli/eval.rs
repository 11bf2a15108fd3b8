//! `cdeq eval`.

use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;
use clap::Args;
use contractive_deq_train::evaluate;

use super::{load_checkpoint, CheckpointArgs, Report};

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub ck: CheckpointArgs,
    /// Also draw a PNG grid of test predictions here.
    #[arg(long)]
    pub predictions: Option<PathBuf>,
}

/// Evaluates a checkpoint on its test set.
pub fn run(a: EvalArgs, device: &Device) -> Result<Report> {
    if contractive_deq_train::graph::is_graph_checkpoint(&a.ck.checkpoint) {
        use contractive_deq_train::graph;
        let l = graph::load(&a.ck.checkpoint, device, candle_core::DType::F32)?;
        let data = graph::load_data(&l.config, a.ck.data_dir.as_deref(), device)?;
        let (r, _) = graph::evaluate(&l.model, &data, None)?;
        return Ok(Report::new(r.text(), &r)?.json(a.ck.json));
    }
    let (l, b) = load_checkpoint(&a.ck, device)?;
    let r = evaluate::evaluate(&l.model, &b, device)?;
    if let Some(png) = &a.predictions {
        contractive_deq_train::plot::prediction_grid(png, &l.model, &b, device)?;
    }
    Ok(Report::new(r.text(), &r)?.json(a.ck.json))
}
