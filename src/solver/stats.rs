//! Per-sample outcomes of a solve and their summaries.

use serde::{Deserialize, Serialize};

/// How a sample's solve ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SampleStatus {
    /// Relative residual reached the tolerance.
    Converged,
    /// Iteration budget spent above the tolerance.
    MaxIter,
    /// No 0.1% improvement of the residual within the stall patience.
    Stalled,
    /// The residual became NaN or infinite, or grew a million times past its first value.
    Diverged,
}

/// Per-sample solver statistics, in the batch's order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct SolveStats {
    /// Iterations taken by each sample.
    pub steps: Vec<usize>,
    /// Final relative residual of each sample.
    pub residual: Vec<f64>,
    /// How each sample ended.
    pub status: Vec<SampleStatus>,
    /// Whether the sample was solved again by the fallback method.
    #[serde(default)]
    pub fell_back: Vec<bool>,
    /// The certified bound on ||x - x*||_P / ||x||_P ([`super::SolverKind::Certified`]):
    /// NaN for the methods that prove none; infinity for a certified solve that could not
    /// bound its iterate (no finite step, or a norm that cannot be proven positive).
    #[serde(default)]
    pub error_bound: Vec<f64>,
    /// The a-priori iteration bound of a certified solve (NaN for the other methods;
    /// infinity where the first step gives none).
    #[serde(default)]
    pub apriori_steps: Vec<f64>,
}

impl SolveStats {
    /// The statistics every solve of `bs` samples starts from (the one place they are
    /// built): no step taken, an infinite residual, `MaxIter`, no fallback; no error bound
    /// (NaN), or, for a `certified` solve, an infinite one until its rule bounds the sample.
    pub(crate) fn start(bs: usize, certified: bool) -> Self {
        let none = if certified { f64::INFINITY } else { f64::NAN };
        SolveStats {
            steps: vec![0; bs],
            residual: vec![f64::INFINITY; bs],
            status: vec![SampleStatus::MaxIter; bs],
            fell_back: vec![false; bs],
            error_bound: vec![none; bs],
            apriori_steps: vec![none; bs],
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// True for an empty batch.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Fraction of samples that converged.
    pub fn converged_fraction(&self) -> f64 {
        if self.status.is_empty() {
            return 1.0;
        }
        self.status
            .iter()
            .filter(|s| **s == SampleStatus::Converged)
            .count() as f64
            / self.status.len() as f64
    }

    /// Mean number of iterations.
    pub fn mean_steps(&self) -> f64 {
        if self.steps.is_empty() {
            return 0.0;
        }
        self.steps.iter().sum::<usize>() as f64 / self.steps.len() as f64
    }

    /// Largest number of iterations.
    pub fn max_steps(&self) -> usize {
        self.steps.iter().copied().max().unwrap_or(0)
    }

    /// Largest final residual (NaN if any sample diverged).
    pub fn max_residual(&self) -> f64 {
        max_or_nan(&self.residual)
    }

    /// Number of samples that diverged.
    pub fn diverged(&self) -> usize {
        self.status
            .iter()
            .filter(|s| **s == SampleStatus::Diverged)
            .count()
    }

    /// Number of samples solved again by the fallback method.
    pub fn fallbacks(&self) -> usize {
        self.fell_back.iter().filter(|f| **f).count()
    }

    /// Appends another batch's statistics.
    pub fn extend(&mut self, other: &SolveStats) {
        self.steps.extend_from_slice(&other.steps);
        self.residual.extend_from_slice(&other.residual);
        self.status.extend_from_slice(&other.status);
        self.fell_back.extend_from_slice(&other.fell_back);
        self.error_bound.extend_from_slice(&other.error_bound);
        self.apriori_steps.extend_from_slice(&other.apriori_steps);
    }

    /// Largest certified error bound (NaN when a sample has none).
    pub fn max_error_bound(&self) -> f64 {
        max_or_nan(&self.error_bound)
    }

    /// Samples that took more iterations than their a-priori bound (0 for a correct
    /// certificate; samples without a bound are not counted).
    pub fn over_apriori(&self) -> usize {
        self.steps
            .iter()
            .zip(&self.apriori_steps)
            .filter(|(s, a)| a.is_finite() && **s as f64 > **a)
            .count()
    }
}

/// The largest value, 0 for none, NaN as soon as one is NaN.
fn max_or_nan(v: &[f64]) -> f64 {
    v.iter().copied().fold(0.0, |a, b| {
        if a.is_nan() || b.is_nan() {
            f64::NAN
        } else {
            a.max(b)
        }
    })
}
