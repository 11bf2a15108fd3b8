//! `cdeq eval --verify`: the certified solver's reported error bounds checked against an
//! independent f64 reference on every test sample (image or graph checkpoints).

use anyhow::{bail, Result};
use candle_core::Device;
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq::solver::BoundCheck;
use contractive_deq_datasets::Batcher;
use serde::Serialize;

/// The reference's relative tolerance: far below any bound a model reports (1e-4 to 1e-6),
/// far above f64's rounding.
pub const REFERENCE_TOL: f64 = 1e-12;

/// What `--verify` reports (`verify` in `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct VerifySummary {
    /// Samples checked (for a graph: 1, the whole graph's equilibrium).
    pub samples: usize,
    /// Samples whose measured error exceeds the reported bound.
    pub exceeded: usize,
    /// Largest measured error over reported bound.
    pub worst_ratio: f64,
    /// Largest measured relative error.
    pub max_true_error: f64,
    /// Largest reported bound.
    pub max_reported: f64,
    /// The reference's largest own proven bound (how exact the measurement is).
    pub max_reference_bound: f64,
}

impl VerifySummary {
    /// Summarizes a check; checking nothing is an error.
    pub fn of(check: &BoundCheck) -> Result<Self> {
        if check.samples() == 0 {
            bail!("--verify checked 0 samples: nothing was verified");
        }
        let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        Ok(VerifySummary {
            samples: check.samples(),
            exceeded: check.exceeded(),
            worst_ratio: check.worst_ratio(),
            max_true_error: max(&check.true_error),
            max_reported: max(&check.reported),
            max_reference_bound: check.max_reference_bound(),
        })
    }

    /// The report's line.
    pub fn text(&self) -> String {
        format!(
            "verify             {} samples solved again in f64 (reference tolerance {REFERENCE_TOL:e}, its proven bound <= {:.2e}): {} exceeded the reported bound; true error <= {:.3e}, reported bound <= {:.3e}, worst true / reported {:.3}",
            self.samples,
            self.max_reference_bound,
            self.exceeded,
            self.max_true_error,
            self.max_reported,
            self.worst_ratio
        )
    }

    /// An error when any sample exceeded its bound.
    pub fn failure(&self) -> Option<String> {
        (self.exceeded > 0 || self.worst_ratio.is_nan()).then(|| {
            format!(
                "{} of {} samples' true error exceeds the reported bound",
                self.exceeded, self.samples
            )
        })
    }
}

/// Checks every sample of `batcher` (image checkpoints).
pub fn verify_images(
    model: &ImplicitClassifier,
    batcher: &Batcher,
    device: &Device,
) -> Result<VerifySummary> {
    let mut all = BoundCheck::default();
    for batch in batcher.epoch(0, 0, device) {
        let batch = batch?;
        let u = model.features(&batch.images, Mode::Eval)?;
        all.extend(&model.deq().check_bounds(&u, REFERENCE_TOL)?);
    }
    VerifySummary::of(&all)
}
