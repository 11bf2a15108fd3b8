//! `cdeq predict`.

use contractive_deq_train::kind::RunKind;
use std::path::PathBuf;

use std::fmt::Write;

use anyhow::Result;
use candle_core::Device;
use clap::Args;
use contractive_deq_train::{checkpoint, predict};

use super::Report;

#[derive(Args)]
pub struct PredictArgs {
    /// A checkpoint folder or a run folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Print JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// PNG or JPEG files.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
}

/// Classifies image files.
pub fn run(a: PredictArgs, kind: RunKind, device: &Device) -> Result<Report> {
    if kind == RunKind::Graph {
        anyhow::bail!("{}: a graph checkpoint classifies the nodes of its graph (`cdeq eval`), not image files", a.checkpoint.display());
    }
    let l = checkpoint::load(&a.checkpoint, device)?;
    let classes = if l.state.classes.is_empty() {
        (0..l.config.model.classes).map(|i| i.to_string()).collect()
    } else {
        l.state.classes.clone()
    };
    let preds = predict::predict(&l.model, &l.config, &classes, &a.images, device)?;
    let mut t = String::new();
    for p in &preds {
        let probs: Vec<String> = p.probabilities.iter().map(|v| format!("{v:.3}")).collect();
        let _ = writeln!(
            t,
            "{}: {} ({:.1}%)  [{}]",
            p.file,
            p.class,
            100.0 * p.probabilities[p.index],
            probs.join(" ")
        );
    }
    Ok(Report::new(t, &preds)?.json(a.json))
}
