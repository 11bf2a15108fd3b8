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
    let (l, b) = load_checkpoint(&a.ck, device)?;
    let r = evaluate::evaluate(&l.model, &b, device)?;
    if let Some(png) = &a.predictions {
        contractive_deq_train::plot::prediction_grid(png, &l.model, &b, device)?;
    }
    Ok(Report::new(r.text(), &r)?.json(a.ck.json))
}
