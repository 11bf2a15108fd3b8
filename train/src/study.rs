//! `cdeq solvers`: the forward solvers and the backward modes compared on a trained model.
//! Over several MPI ranks each rank takes every N-th test batch and the sums are merged:
//! the report is one process's (timings aside).

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, D};
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq::{CertificateSource, Fallback, GradientMode, SolverConfig, SolverKind};
use contractive_deq_datasets::Batcher;
use serde::Serialize;

/// One forward solver on the test set.
#[derive(Debug, Clone, Serialize)]
pub struct ForwardRow {
    /// Label of the configuration.
    pub solver: String,
    /// Mean iterations per sample.
    pub mean_steps: f64,
    /// Largest iterations.
    pub max_steps: usize,
    /// Fraction of samples that reached the tolerance.
    pub converged: f64,
    /// Seconds of the equilibrium solves alone.
    pub solve_seconds: f64,
    /// Test accuracy with this solver.
    pub accuracy: f64,
    /// Certified solver only: the largest certified relative error bound ||x - x*||_P /
    /// ||x||_P over the samples (null for the other solvers, which prove nothing).
    pub max_error_bound: Option<f64>,
    /// Certified solver only: fraction of the samples that converged within their a-priori
    /// iteration bound.
    pub within_apriori: Option<f64>,
    /// Certified solver only: the largest a-priori iteration bound.
    pub max_apriori_steps: Option<f64>,
}

/// One backward mode on training batches.
#[derive(Debug, Clone, Serialize)]
pub struct BackwardRow {
    /// The gradient mode.
    pub mode: String,
    /// Seconds of the backward pass per batch.
    pub backward_seconds: f64,
    /// Relative L2 difference of all parameter gradients from the direct solve's.
    pub relative_difference: f64,
    /// The largest proven bound on a sample's relative adjoint error that the mode reported
    /// (certified adjoint, Jacobian-free, phantom; in the certificate's dual norm).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_error_bound: Option<f64>,
    /// The largest a-priori bound theta^k of the Jacobian-free and phantom gradients.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_apriori_bound: Option<f64>,
}

/// The solver study.
#[derive(Debug, Clone, Serialize)]
pub struct Study {
    /// Forward solvers.
    pub forward: Vec<ForwardRow>,
    /// Backward modes.
    pub backward: Vec<BackwardRow>,
    /// Backward modes the model's config refuses, with the reason.
    pub skipped: Vec<String>,
    /// Tolerance used.
    pub tol: f64,
}

fn variants(base: &SolverConfig, max_iter: usize, searched: bool) -> Vec<(String, SolverConfig)> {
    let mut v = Vec::new();
    for a in [1.0, 0.5, 0.2] {
        v.push((
            format!("forward_iteration (damping {a})"),
            SolverConfig {
                method: SolverKind::ForwardIteration,
                damping: a,
                max_iter,
                // Each solver on its own: no second try by another method.
                fallback: Fallback::None,
                ..*base
            },
        ));
    }
    for alpha in [0.1, 0.5, 1.0] {
        v.push((
            format!("peaceman_rachford (alpha {alpha})"),
            SolverConfig {
                method: SolverKind::PeacemanRachford,
                alpha,
                max_iter,
                // Each solver on its own: no second try by another method.
                fallback: Fallback::None,
                ..*base
            },
        ));
    }
    v.push((
        "certified forward iteration".to_string(),
        SolverConfig {
            method: SolverKind::Certified,
            max_iter,
            fallback: Fallback::None,
            ..*base
        },
    ));
    if searched {
        v.push((
            "certified forward iteration (searched certificate)".to_string(),
            SolverConfig {
                method: SolverKind::Certified,
                certificate: CertificateSource::Search,
                max_iter,
                fallback: Fallback::None,
                ..*base
            },
        ));
    }
    for m in [3usize, 6] {
        v.push((
            format!("anderson (m {m})"),
            SolverConfig {
                method: SolverKind::Anderson,
                anderson_m: m,
                damping: 1.0,
                max_iter,
                // Each solver on its own: no second try by another method.
                fallback: Fallback::None,
                ..*base
            },
        ));
    }
    // Broyden starts from the damped step (H0 = -a I): where undamped iteration diverges (a
    // continuous-time model), a small a is its safe start.
    for a in [1.0, 0.2] {
        v.push((
            format!("broyden (m 8, damping {a})"),
            SolverConfig {
                method: SolverKind::Broyden,
                broyden_m: 8,
                damping: a,
                max_iter,
                // Each solver on its own: no second try by another method.
                fallback: Fallback::None,
                ..*base
            },
        ));
    }
    v
}

/// What [`study`] runs.
#[derive(Debug, Clone, Copy)]
pub struct StudyOptions {
    /// Iteration budget of every forward solver.
    pub max_iter: usize,
    /// Test images used.
    pub limit: usize,
    /// Batches on which the backward modes are compared.
    pub grad_batches: usize,
    /// Also certified forward iteration with a certificate searched per sample.
    pub searched: bool,
}

/// One iteration budget of the anytime-inference curve (`cdeq solvers --budget-curve`).
#[derive(Debug, Clone, Serialize)]
pub struct BudgetRow {
    /// The largest number of iterations each sample may take.
    pub budget: usize,
    /// Test accuracy of the iterates at that budget.
    pub accuracy: f64,
    /// The largest certified relative error bound over the samples (NaN for a solver that
    /// proves none; infinite where a sample's cannot be bounded).
    pub max_error_bound: f64,
    /// The share of samples whose solve met its tolerance within the budget.
    pub converged: f64,
    /// Mean iterations taken.
    pub mean_steps: f64,
}

/// The budgets of a curve up to `max_iter`: 1, 2, 3, 4, 6, 8, 12, 16, ... (about sqrt(2)
/// apart), and `max_iter` itself.
pub fn budgets(max_iter: usize) -> Vec<usize> {
    let mut v = vec![];
    let mut k = 1usize;
    while k < max_iter {
        v.push(k);
        let half = if k.is_power_of_two() { k / 2 } else { k / 3 };
        k += half.max(1);
    }
    v.push(max_iter);
    v
}

/// The eval solver of the model (`model.deq.eval_solver`, else its solver) stopped at each
/// budget, on up to `limit` test images: accuracy, the largest certified error bound, the
/// share converged. No fallback runs (the curve is of the solver itself).
pub fn budget_curve(
    model: &mut ImplicitClassifier,
    test: &Batcher,
    device: &Device,
    budgets: &[usize],
    limit: usize,
) -> Result<Vec<BudgetRow>> {
    let base = model.deq().config().clone();
    let eval = base.eval_solver.unwrap_or(base.solver);
    // This rank's batches of the first `limit` images (all of them for one process).
    let mut feats = Vec::new();
    let mut seen = 0;
    for (index, batch) in crate::dist::my_batches(test, device) {
        let before = index * test.batch_size();
        if before >= limit {
            break;
        }
        let batch = batch?;
        let take = batch.indices.len().min(limit - before);
        let features = model
            .features(&batch.images, Mode::Eval)?
            .narrow(0, 0, take)?;
        feats.push((features, batch.labels.narrow(0, 0, take)?));
        seen += take;
    }
    let mut all = [seen as f64];
    crate::dist::sum_f64(&mut all);
    let seen = all[0] as usize;
    if seen == 0 {
        anyhow::bail!("no test image to run the budget curve on");
    }
    let mut rows = Vec::new();
    for &budget in budgets {
        let cfg = SolverConfig {
            max_iter: budget,
            fallback: Fallback::None,
            ..eval
        };
        model
            .deq_mut()
            .set_solvers(cfg, Some(cfg), base.gradient, base.adjoint)?;
        // [correct, converged, steps] summed, the largest bound (-inf: none) over the ranks.
        let (mut sums, mut bound) = ([0.0f64; 3], [f64::NEG_INFINITY]);
        for (u, labels) in &feats {
            let out = model.deq().forward_t(u, false)?;
            let logits = model.head_forward(&out.x)?;
            sums[0] += correct(&logits, labels)?;
            sums[1] += converged(&out.stats);
            sums[2] += out.stats.steps.iter().sum::<usize>() as f64;
            let b = out.stats.max_error_bound();
            if !b.is_nan() {
                bound[0] = bound[0].max(b);
            }
        }
        crate::dist::sum_f64(&mut sums);
        crate::dist::max_f64(&mut bound);
        rows.push(BudgetRow {
            budget,
            accuracy: sums[0] / seen as f64,
            max_error_bound: if bound[0] == f64::NEG_INFINITY {
                f64::NAN
            } else {
                bound[0]
            },
            converged: sums[1] / seen as f64,
            mean_steps: sums[2] / seen as f64,
        });
    }
    model
        .deq_mut()
        .set_solvers(base.solver, base.eval_solver, base.gradient, base.adjoint)?;
    Ok(rows)
}

/// Correct predictions of `logits` for `labels`, as f64.
fn correct(logits: &candle_core::Tensor, labels: &candle_core::Tensor) -> Result<f64> {
    Ok(logits
        .argmax(D::Minus1)?
        .eq(labels)?
        .to_dtype(DType::F64)?
        .sum_all()?
        .to_scalar::<f64>()?)
}

/// Samples of a solve that met their tolerance.
fn converged(stats: &contractive_deq::SolveStats) -> f64 {
    stats
        .status
        .iter()
        .filter(|s| **s == contractive_deq::solver::SampleStatus::Converged)
        .count() as f64
}

/// Runs the study on up to `limit` test images and, for the backward modes, on `grad_batches`
/// of those batches with the training loss (gradients of `vars`).
pub fn study(
    model: &mut ImplicitClassifier,
    vars: &[candle_core::Var],
    test: &Batcher,
    device: &Device,
    options: StudyOptions,
) -> Result<Study> {
    let StudyOptions {
        max_iter,
        limit,
        grad_batches,
        searched,
    } = options;
    let base = model.deq().config().clone();
    // Features once (the trunk does not depend on the solver), of this rank's batches (every
    // N-th over N ranks) among those that start within `limit` images, with their index.
    let mut feats = Vec::new();
    for (index, batch) in crate::dist::my_batches(test, device) {
        if index * test.batch_size() >= limit {
            break;
        }
        let batch = batch?;
        feats.push((
            index,
            model.features(&batch.images, Mode::Eval)?,
            batch.labels.clone(),
            batch.images.clone(),
        ));
    }
    let mut forward = Vec::new();
    for (label, cfg) in variants(&base.solver, max_iter, searched) {
        model
            .deq_mut()
            .set_solvers(cfg, Some(cfg), base.gradient, base.adjoint)?;
        // Summed over the ranks: [steps, converged, samples, correct, seconds, within the
        // a-priori bound] (counts: exact in any order); their maxima: [steps, error bound,
        // a-priori bound].
        let (mut sums, mut maxima) = ([0.0f64; 6], [0.0f64; 3]);
        let certified = cfg.method == SolverKind::Certified;
        for (_, u, labels, _) in &feats {
            let t = Instant::now();
            let out = model.deq().forward_t(u, false)?;
            sums[4] += t.elapsed().as_secs_f64();
            let logits = model.head_forward(&out.x)?;
            let st = &out.stats;
            sums[0] += st.steps.iter().sum::<usize>() as f64;
            sums[1] += converged(st);
            sums[2] += labels.dims()[0] as f64;
            sums[3] += correct(&logits, labels)?;
            maxima[0] = maxima[0].max(st.max_steps() as f64);
            if certified {
                maxima[1] = maxima[1].max(st.max_error_bound());
                sums[5] += (0..st.len())
                    .filter(|&i| {
                        st.status[i] == contractive_deq::solver::SampleStatus::Converged
                            && st.steps[i] as f64 <= st.apriori_steps[i]
                    })
                    .count() as f64;
                maxima[2] = st.apriori_steps.iter().copied().fold(maxima[2], f64::max);
            }
        }
        crate::dist::sum_f64(&mut sums);
        crate::dist::max_f64(&mut maxima);
        let n = sums[2];
        if n == 0.0 {
            anyhow::bail!("no test image to compare the solvers on");
        }
        forward.push(ForwardRow {
            solver: label,
            mean_steps: sums[0] / n,
            max_steps: maxima[0] as usize,
            converged: sums[1] / n,
            solve_seconds: sums[4],
            accuracy: sums[3] / n,
            max_error_bound: certified.then_some(maxima[1]),
            within_apriori: certified.then_some(sums[5] / n),
            max_apriori_steps: certified.then_some(maxima[2]),
        });
    }
    // Backward modes: the gradient of the training loss with each mode, from a tight forward solve.
    let tight = SolverConfig {
        method: SolverKind::Anderson,
        tol: 1e-6,
        max_iter: 500,
        stall_patience: 0,
        ..base.solver
    };
    let adjoint = SolverConfig {
        tol: 1e-8,
        max_iter: 500,
        stall_patience: 0,
        ..base.adjoint
    };
    // The iterative mode runs a generic solver on the adjoint problem (no certificate there).
    let generic_adjoint = SolverConfig {
        method: SolverKind::Anderson,
        fallback: Fallback::None,
        ..adjoint
    };
    // Each mode's row (its difference filled in below) and its flat gradient.
    let mut grads: Vec<(BackwardRow, Vec<f64>)> = Vec::new();
    let phantom = contractive_deq::phantom::PhantomConfig::default();
    let mut skipped = Vec::new();
    let broyden_adjoint = SolverConfig {
        method: SolverKind::Broyden,
        fallback: Fallback::None,
        ..adjoint
    };
    for (name, mode, broyden) in [
        ("implicit_direct", GradientMode::ImplicitDirect, false),
        ("implicit_iterative", GradientMode::ImplicitIterative, false),
        (
            "implicit_iterative (broyden adjoint)",
            GradientMode::ImplicitIterative,
            true,
        ),
        ("implicit_certified", GradientMode::ImplicitCertified, false),
        ("jacobian_free", GradientMode::JacobianFree, false),
        (
            &format!("phantom (k {}, damping {})", phantom.steps, phantom.damping),
            GradientMode::Phantom,
            false,
        ),
    ] {
        let adj = if broyden {
            broyden_adjoint
        } else if mode == GradientMode::ImplicitIterative && adjoint.method == SolverKind::Certified
        {
            generic_adjoint
        } else {
            adjoint
        };
        match model.deq_mut().set_solvers(tight, Some(tight), mode, adj) {
            // The continuous-time certificate does not cover the certified adjoint.
            Err(e) if mode == GradientMode::ImplicitCertified => {
                skipped.push(format!("{name}: {e}"));
                continue;
            }
            r => r?,
        }
        model.deq_mut().set_phantom(phantom)?;
        let mut secs = [0.0];
        // Each of this rank's first `grad_batches` batches: (its index, its gradients).
        let mut mine: Vec<(usize, Vec<f64>)> = Vec::new();
        // The largest proven and a-priori bounds (-inf: none).
        let mut bounds = [f64::NEG_INFINITY; 2];
        for (index, _, labels, images) in feats.iter().filter(|f| f.0 < grad_batches) {
            let out = model.forward_mode(images, Mode::Eval)?;
            let loss = candle_nn::loss::cross_entropy(&out.logits, labels)?;
            let t = Instant::now();
            let g = loss.backward()?;
            secs[0] += t.elapsed().as_secs_f64();
            if let Some(b) = out
                .adjoint
                .stats()
                .as_ref()
                .and_then(crate::step::proven_bound)
            {
                bounds[0] = bounds[0].max(b);
            }
            if let Some(b) = out.adjoint.apriori_bound() {
                bounds[1] = bounds[1].max(b);
            }
            let mut flat = Vec::new();
            for v in vars {
                if let Some(gv) = g.get(v.as_tensor()) {
                    flat.extend(gv.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?);
                }
            }
            mine.push((*index, flat));
        }
        // Every rank's batches, in batch order: one process's gradients.
        let mut all = crate::dist::all_gather(mine)?;
        all.sort_by_key(|(i, _)| *i);
        let batches = all.len();
        let flat: Vec<f64> = all.into_iter().flat_map(|(_, g)| g).collect();
        crate::dist::sum_f64(&mut secs);
        crate::dist::max_f64(&mut bounds);
        let some = |b: f64| (b > f64::NEG_INFINITY).then_some(b);
        let row = BackwardRow {
            mode: name.to_string(),
            backward_seconds: secs[0] / batches.max(1) as f64,
            relative_difference: f64::NAN,
            max_error_bound: some(bounds[0]),
            max_apriori_bound: some(bounds[1]),
        };
        grads.push((row, flat));
    }
    let reference = grads[0].1.clone();
    let norm = reference
        .iter()
        .map(|v| v * v)
        .sum::<f64>()
        .sqrt()
        .max(1e-300);
    let backward = grads
        .into_iter()
        .map(|(row, g)| BackwardRow {
            relative_difference: g
                .iter()
                .zip(&reference)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt()
                / norm,
            ..row
        })
        .collect();
    model
        .deq_mut()
        .set_solvers(base.solver, base.eval_solver, base.gradient, base.adjoint)?;
    Ok(Study {
        forward,
        backward,
        skipped,
        tol: base.solver.tol,
    })
}
