//! `cdeq eval`.

use contractive_deq_train::kind::RunKind;
use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;
use clap::Args;
use contractive_deq_train::evaluate;
use contractive_deq_train::verify::{self, VerifySummary};

use super::{load_checkpoint, CheckpointArgs, Report};

#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub ck: CheckpointArgs,
    /// Also draw a PNG grid of test predictions here.
    #[arg(long)]
    pub predictions: Option<PathBuf>,
    /// Check the certified solver's reported error bounds: every test sample (a graph's
    /// whole equilibrium) solved again in f64 to a relative tolerance of 1e-12 from the
    /// returned iterate; prints how many samples' true error exceeds the reported bound and
    /// the largest ratio true / reported (`verify` in --json); exit status 1 if any does.
    #[arg(long)]
    pub verify: bool,
}

/// Evaluates a checkpoint on its test set.
pub fn run(a: EvalArgs, kind: RunKind, device: &Device) -> Result<Report> {
    if kind == RunKind::Graph {
        use contractive_deq_train::graph;
        let l = graph::load(&a.ck.checkpoint, device, candle_core::DType::F32)?;
        let data = graph::load_data(&l.config, a.ck.data_dir.as_deref(), device)?;
        let (r, _) = graph::evaluate(&l.model, &data, None)?;
        let check = a
            .verify
            .then(|| {
                let c =
                    l.model
                        .check_bound(&data.features, &data.adjacency, verify::REFERENCE_TOL)?;
                VerifySummary::of(&c)
            })
            .transpose()?;
        return with_verify(r.text(), &r, check, a.ck.json);
    }
    let (l, b) = load_checkpoint(&a.ck, device)?;
    let r = evaluate::evaluate(&l.model, &b, device)?;
    if let Some(png) = &a.predictions {
        contractive_deq_train::plot::prediction_grid(png, &l.model, &b, device)?;
    }
    let check = a
        .verify
        .then(|| verify::verify_images(&l.model, &b, device))
        .transpose()?;
    with_verify(r.text(), &r, check, a.ck.json)
}

/// The report with the verification's line and `verify` object, failing if a bound was
/// exceeded.
fn with_verify(
    mut text: String,
    report: &impl serde::Serialize,
    check: Option<VerifySummary>,
    json: bool,
) -> Result<Report> {
    let mut value = serde_json::to_value(report)?;
    let mut failure = None;
    if let Some(c) = check {
        if !text.ends_with('\n') {
            text.push('\n');
        }
        text.push_str(&c.text());
        text.push('\n');
        failure = c.failure();
        if let serde_json::Value::Object(m) = &mut value {
            m.insert("verify".into(), serde_json::to_value(&c)?);
        }
    }
    let mut r = Report::new(text, &value)?.json(json);
    r.failure = failure;
    Ok(r)
}
