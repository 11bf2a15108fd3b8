//! `cdeq certify`: the S-contraction LMI of every test sample's W(u), checked in f64.

use anyhow::Result;
use candle_core::Device;
use contractive_deq::certificates::{best_rate, certify_sample};
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq_datasets::Batcher;
use faer::MatRef;
use serde::Serialize;

/// Min, median and max of a quantity.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Summary {
    /// Smallest value.
    pub min: f64,
    /// Median.
    pub median: f64,
    /// Largest value.
    pub max: f64,
}

fn summary(mut v: Vec<f64>) -> Summary {
    if v.is_empty() {
        return Summary {
            min: f64::NAN,
            median: f64::NAN,
            max: f64::NAN,
        };
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Summary {
        min: v[0],
        median: v[v.len() / 2],
        max: v[v.len() - 1],
    }
}

/// What `cdeq certify` reports.
#[derive(Debug, Clone, Serialize)]
pub struct CertifyReport {
    /// Samples checked.
    pub samples: usize,
    /// Samples whose LMI's relative largest eigenvalue exceeds the tolerance.
    pub failures: usize,
    /// Largest eigenvalue of the LMI relative to its norm, over all samples.
    pub max_eigenvalue: f64,
    /// Relative largest eigenvalue per sample: summary.
    pub eigenvalue: Summary,
    /// The rate c of the parameterization.
    pub configured_rate: f64,
    /// Largest certified rate with the certificate's own P and Q, per sample (bisection).
    pub certified_rate: Summary,
    /// Forward solver iterations per sample.
    pub solver_steps: Summary,
    /// The tolerance on the relative eigenvalue.
    pub tolerance: f64,
}

/// Checks up to `limit` test samples.
pub fn certify(
    model: &ImplicitClassifier,
    batcher: &Batcher,
    device: &Device,
    limit: usize,
    tol: f64,
) -> Result<CertifyReport> {
    let c = model.deq().config().param.c;
    let (mut eig, mut rates, mut steps) = (Vec::new(), Vec::new(), Vec::new());
    let mut failures = 0;
    'outer: for batch in batcher.epoch(0, 0, device) {
        let batch = batch?;
        let out = model.forward_with_stats(&batch.images, Mode::Eval)?;
        let (syn, _) = model.deq().synaptic(&out.features)?;
        for i in 0..batch.indices.len() {
            if eig.len() >= limit {
                break 'outer;
            }
            let rep = certify_sample(&syn, i, c)?;
            if !rep.certified(tol) {
                failures += 1;
            }
            eig.push(rep.relative());
            let (w, p, q) = contractive_deq::parameterization::certificate_matrices(&syn, i)?;
            let n = q.len();
            let r = best_rate(
                MatRef::from_row_major_slice(&w, n, n),
                MatRef::from_row_major_slice(&p, n, n),
                &q,
                tol,
            )?;
            rates.push(r.unwrap_or(f64::NAN));
            steps.push(out.stats.steps[i] as f64);
        }
    }
    let max = eig.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    Ok(CertifyReport {
        samples: eig.len(),
        failures,
        max_eigenvalue: max,
        eigenvalue: summary(eig),
        configured_rate: c,
        certified_rate: summary(rates),
        solver_steps: summary(steps),
        tolerance: tol,
    })
}
