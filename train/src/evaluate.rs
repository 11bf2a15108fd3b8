//! Evaluation of a model on a data set: accuracy, loss, confusion matrix, solver statistics.

use anyhow::Result;
use candle_core::{DType, Device, D};
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq::SolveStats;
use contractive_deq_datasets::Batcher;
use serde::Serialize;

/// The fields every `cdeq eval --json` carries at its top level, for image and graph
/// checkpoints alike (docs/json.md): the test set's accuracy and loss, and how its
/// equilibria were solved (a graph has one equilibrium, the whole graph's).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct EvalSummary {
    /// Test accuracy, a fraction.
    pub accuracy: f64,
    /// Mean test cross-entropy.
    pub loss: f64,
    /// Test samples (images, or a graph's test nodes).
    pub samples: usize,
    /// Fraction of the equilibria that met the solver tolerance within its budget.
    pub converged: f64,
    /// Mean solver iterations.
    pub mean_steps: f64,
    /// Largest solver iterations.
    pub max_steps: usize,
    /// Equilibria that diverged.
    pub diverged: usize,
    /// Certified solver: the largest proven bound on ||x - x*|| / ||x|| in the certificate's
    /// norm (null for solvers that prove none).
    pub max_error_bound: Option<f64>,
}

/// What `cdeq eval` reports.
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Test accuracy, a fraction.
    pub accuracy: f64,
    /// Mean cross-entropy.
    pub loss: f64,
    /// Number of samples.
    pub samples: usize,
    /// Fraction of samples whose equilibrium met the solver tolerance within its budget.
    pub converged: f64,
    /// Mean solver iterations.
    pub mean_steps: f64,
    /// Largest solver iterations.
    pub max_steps: usize,
    /// Mean final relative residual.
    pub mean_residual: f64,
    /// Largest final relative residual.
    pub max_residual: f64,
    /// Samples that diverged.
    pub diverged: usize,
    /// Samples solved again by the fallback method.
    pub fallbacks: usize,
    /// Certified solver: the largest certified bound on ||x - x*||_P / ||x||_P (null for the
    /// other solvers, which prove no error).
    pub max_error_bound: Option<f64>,
    /// Certified solver: samples whose iterations exceeded their a-priori bound (a broken
    /// certificate if ever above 0).
    pub over_apriori: Option<usize>,
    /// Certified solver: the largest a-priori iteration bound.
    pub max_apriori_steps: Option<f64>,
    /// `confusion[true][predicted]`.
    pub confusion: Vec<Vec<usize>>,
    /// Accuracy of each class.
    pub per_class_accuracy: Vec<f64>,
    /// Class names.
    pub classes: Vec<String>,
    /// Images per second.
    pub images_per_s: f64,
    /// Per-sample statistics (not printed).
    #[serde(skip)]
    pub stats: SolveStats,
}

/// One evaluated batch: what the report folds, in batch order.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct BatchResult {
    index: usize,
    loss: f64,
    pred: Vec<u32>,
    labels: Vec<u32>,
    stats: SolveStats,
}

/// Runs the model in eval mode over every batch of `batcher`. Over several MPI ranks each
/// evaluates its share of the batches (every N-th) and every rank folds all of them in batch
/// order: the report is the one process's, its timing aside.
pub fn evaluate(
    model: &ImplicitClassifier,
    batcher: &Batcher,
    device: &Device,
) -> Result<EvalReport> {
    let k = batcher.set().classes.len();
    crate::dist::check_agree("the test set", &crate::dist::fingerprint(batcher.set()))?;
    let t = std::time::Instant::now();
    let mut mine = Vec::new();
    for (index, batch) in crate::dist::my_batches(batcher, device) {
        let batch = batch?;
        let out = model.forward_mode(&batch.images, Mode::Eval)?;
        let loss = candle_nn::loss::cross_entropy(&out.logits, &batch.labels)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?;
        mine.push(BatchResult {
            index,
            loss,
            pred: out.logits.argmax(D::Minus1)?.to_vec1::<u32>()?,
            labels: batch.labels.to_vec1::<u32>()?,
            stats: out.stats,
        });
    }
    let mut all = crate::dist::all_gather(mine)?;
    all.sort_by_key(|b| b.index);
    let mut confusion = vec![vec![0usize; k]; k];
    let (mut loss_sum, mut n) = (0.0f64, 0usize);
    let mut stats = SolveStats::default();
    for b in &all {
        for (p, l) in b.pred.iter().zip(&b.labels) {
            if (*l as usize) < k && (*p as usize) < k {
                confusion[*l as usize][*p as usize] += 1;
            }
        }
        loss_sum += b.loss * b.labels.len() as f64;
        n += b.labels.len();
        stats.extend(&b.stats);
    }
    let secs = t.elapsed().as_secs_f64();
    if n == 0 {
        anyhow::bail!(
            "evaluation on 0 samples (an empty test set?): an accuracy of nothing is not a result"
        );
    }
    let correct: usize = (0..k).map(|i| confusion[i][i]).sum();
    let per_class = (0..k)
        .map(|i| {
            let tot: usize = confusion[i].iter().sum();
            if tot == 0 {
                0.0
            } else {
                confusion[i][i] as f64 / tot as f64
            }
        })
        .collect();
    let certified = !stats.is_empty() && stats.error_bound.iter().all(|e| !e.is_nan());
    let mean_residual = if stats.is_empty() {
        0.0
    } else {
        stats.residual.iter().sum::<f64>() / stats.len() as f64
    };
    Ok(EvalReport {
        accuracy: correct as f64 / n.max(1) as f64,
        loss: loss_sum / n.max(1) as f64,
        samples: n,
        converged: stats.converged_fraction(),
        mean_steps: stats.mean_steps(),
        max_steps: stats.max_steps(),
        mean_residual,
        max_residual: stats.max_residual(),
        diverged: stats.diverged(),
        fallbacks: stats.fallbacks(),
        max_error_bound: certified.then(|| stats.max_error_bound()),
        over_apriori: certified.then(|| stats.over_apriori()),
        max_apriori_steps: certified
            .then(|| stats.apriori_steps.iter().copied().fold(0.0, f64::max)),
        confusion,
        per_class_accuracy: per_class,
        classes: batcher.set().classes.clone(),
        images_per_s: n as f64 / secs.max(1e-9),
        stats,
    })
}

impl EvalReport {
    /// A human-readable report.
    pub fn text(&self) -> String {
        use std::fmt::Write;
        let mut t = String::new();
        let _ = writeln!(t, "samples        {}", self.samples);
        let _ = writeln!(t, "accuracy       {:.2}%", 100.0 * self.accuracy);
        let _ = writeln!(t, "loss           {:.4}", self.loss);
        let _ = writeln!(t,
            "solver         converged {:.2}%, steps mean {:.1} max {}, residual mean {:.1e} max {:.1e}, diverged {}, fallbacks {}",
            100.0 * self.converged,
            self.mean_steps,
            self.max_steps,
            self.mean_residual,
            self.max_residual,
            self.diverged,
            self.fallbacks
        );
        if let (Some(e), Some(o), Some(a)) = (
            self.max_error_bound,
            self.over_apriori,
            self.max_apriori_steps,
        ) {
            let _ = writeln!(t,
                "certified      error <= {e:.1e} (relative, P-norm) on every sample; {o} above the a-priori iteration bound (largest bound {a})"
            );
        }
        let _ = writeln!(t, "speed          {:.0} images/s", self.images_per_s);
        let _ = writeln!(t, "per class:");
        for (c, a) in self.classes.iter().zip(&self.per_class_accuracy) {
            let _ = writeln!(t, "  {c:>12} {:.2}%", 100.0 * a);
        }
        let _ = writeln!(t, "confusion (rows: true, columns: predicted):");
        for row in &self.confusion {
            let _ = writeln!(
                t,
                "  {}",
                row.iter()
                    .map(|v| format!("{v:5}"))
                    .collect::<Vec<_>>()
                    .join("")
            );
        }
        t
    }
}
