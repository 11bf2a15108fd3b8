//! One training step (forward, loss, backward, clipped optimizer update): the step that
//! `cdeq train` runs and `cdeq bench` times.

use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{DType, Tensor, D};
use contractive_deq::model::{ImplicitClassifier, Mode};
use contractive_deq::optim::{clip_scale, Optimizer};
use contractive_deq::solver::SampleStatus;
use contractive_deq::SolveStats;
use contractive_deq_datasets::Batch;

/// What one step measured.
pub struct StepOutcome {
    /// Mean cross-entropy of the batch.
    pub loss: f64,
    /// Correct predictions in the batch.
    pub correct: usize,
    /// Forward-solve statistics of the batch.
    pub stats: SolveStats,
    /// The adjoint solve's statistics (none for the direct and unrolled gradients).
    pub adjoint: Option<SolveStats>,
    /// The largest a-priori bound on the relative adjoint error of a Jacobian-free or
    /// phantom gradient (`contractive_deq::phantom`); none for the other gradients.
    pub adjoint_apriori: Option<f64>,
    /// Samples that kept the parameterization's weaker certificate.
    pub weaker_certificates: usize,
    /// The batch's equilibria (detached), for warm starts.
    pub equilibrium: Tensor,
    /// Seconds of the forward pass and loss, of the backward pass, of clipping and update.
    pub seconds: [f64; 3],
}

/// Runs one step on `batch` at learning rate `lr`, gradients clipped to `grad_clip` (global
/// L2 norm), dropout masks drawn from `dropout_seed`. A non-finite loss or gradient norm, or
/// more than `max_unconverged_adjoint` of the batch's adjoint solves stopping above their
/// tolerance, is an error, before any update. The equilibrium solve starts from `x0` (warm
/// starts) or zero.
#[allow(clippy::too_many_arguments)]
pub fn train_step(
    model: &ImplicitClassifier,
    opt: &mut Optimizer,
    batch: &Batch,
    lr: f64,
    grad_clip: Option<f64>,
    dropout_seed: u64,
    max_unconverged_adjoint: f64,
    x0: Option<&Tensor>,
) -> Result<StepOutcome> {
    let t0 = Instant::now();
    let out = model.forward_from(&batch.images, Mode::Train { dropout_seed }, x0)?;
    let loss = candle_nn::loss::cross_entropy(&out.logits, &batch.labels)?;
    let loss_v = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    if !loss_v.is_finite() {
        bail!("the loss is {loss_v}");
    }
    let t_fwd = t0.elapsed().as_secs_f64();
    let grads = loss.backward()?;
    let t_bwd = t0.elapsed().as_secs_f64() - t_fwd;
    let adjoint = out.adjoint.stats();
    check_adjoint(adjoint.as_ref(), max_unconverged_adjoint)?;
    let t1 = Instant::now();
    let norm = opt.grad_norm(&grads)?;
    if !norm.is_finite() {
        bail!("the gradient norm is {norm}");
    }
    opt.step(&grads, lr, clip_scale(norm, grad_clip))?;
    let t_opt = t1.elapsed().as_secs_f64();
    let correct = out
        .logits
        .argmax(D::Minus1)?
        .eq(&batch.labels)?
        .to_dtype(DType::F64)?
        .sum_all()?
        .to_scalar::<f64>()? as usize;
    Ok(StepOutcome {
        loss: loss_v,
        correct,
        stats: out.stats,
        adjoint,
        adjoint_apriori: out.adjoint.apriori_bound(),
        equilibrium: out.equilibrium.detach(),
        weaker_certificates: out.weaker_certificates,
        seconds: [t_fwd, t_bwd, t_opt],
    })
}

/// Samples of an adjoint solve that stopped above their tolerance.
pub fn unconverged(stats: &SolveStats) -> usize {
    stats
        .status
        .iter()
        .filter(|s| **s != SampleStatus::Converged)
        .count()
}

/// The largest proven error bound of a certified adjoint solve (None for the other
/// adjoints, whose bounds are NaN).
pub fn proven_bound(stats: &SolveStats) -> Option<f64> {
    let b = stats.max_error_bound();
    (!stats.is_empty() && !b.is_nan()).then_some(b)
}

/// Refuses a gradient whose adjoint solves stopped above their tolerance in more than the
/// share `limit` of the samples (`train.max_unconverged_adjoint`).
pub fn check_adjoint(stats: Option<&SolveStats>, limit: f64) -> Result<()> {
    let Some(stats) = stats else { return Ok(()) };
    let bad = unconverged(stats);
    if bad as f64 > limit * stats.len() as f64 {
        bail!(
            "the adjoint solve stopped above its tolerance for {bad} of {} samples (more than train.max_unconverged_adjoint = {limit}; largest residual {:.3e} after {} iterations): the gradient would be wrong. Raise model.deq.adjoint.max_iter, loosen model.deq.adjoint.tol, or use gradient = \"implicit_direct\"",
            stats.len(),
            stats.max_residual(),
            stats.max_steps()
        );
    }
    Ok(())
}
