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
///
/// A batch that is one rank's shard of a whole batch (`batch.whole_rows` above its rows: a
/// sharded batcher, `cdeq train` over MPI ranks) takes the whole batch's step: its loss is
/// its share of the whole batch's mean (its rows' sum over the whole batch's rows), its
/// dropout masks are its rows' in the whole batch, the gradients are summed over the ranks
/// in one flat buffer, and the checks above judge the whole batch, on every rank alike, so
/// that every rank takes the same update or stops with the same error. Each rank must call
/// it for its shard of the same batch (the sums are collectives).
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
    let rows = batch.indices.len();
    let sharded = batch.whole_rows > rows;
    let t0 = Instant::now();
    let mode = Mode::Train {
        dropout_seed,
        first_row: batch.first_row,
    };
    let out = model.forward_from(&batch.images, mode, x0)?;
    let mut loss = candle_nn::loss::cross_entropy(&out.logits, &batch.labels)?;
    let loss_v = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    let mut whole_loss = [loss_v * rows as f64 / batch.whole_rows as f64];
    if sharded {
        crate::dist::sum_f64(&mut whole_loss);
        loss = (loss * (rows as f64 / batch.whole_rows as f64))?;
    }
    if !whole_loss[0].is_finite() {
        bail!("the loss is {}", whole_loss[0]);
    }
    let t_fwd = t0.elapsed().as_secs_f64();
    let mut grads = loss.backward()?;
    let t_bwd = t0.elapsed().as_secs_f64() - t_fwd;
    let adjoint = out.adjoint.stats();
    check_adjoint(adjoint.as_ref(), max_unconverged_adjoint, sharded)?;
    let t1 = Instant::now();
    if sharded {
        sum_gradients(opt, &mut grads)?;
    }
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

/// Sums every trainable variable's gradient over the ranks, in one flat f32 buffer in the
/// optimizer's (name) order. A variable without a gradient counts as zeros (every rank runs
/// the same graph, so it has none on any rank, and stays without).
fn sum_gradients(opt: &Optimizer, grads: &mut candle_core::backprop::GradStore) -> Result<()> {
    let mut flat: Vec<f32> = Vec::new();
    let mut shapes = Vec::with_capacity(opt.vars().len());
    for (_, v) in opt.vars() {
        let n = v.elem_count();
        match grads.get(v.as_tensor()) {
            Some(g) => flat.extend(g.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            None => flat.extend(std::iter::repeat_n(0.0, n)),
        }
        shapes.push(n);
    }
    crate::dist::sum_f32(&mut flat);
    let mut at = 0;
    for ((_, v), n) in opt.vars().iter().zip(shapes) {
        let part = &flat[at..at + n];
        at += n;
        if let Some(g) = grads.get(v.as_tensor()) {
            let summed = Tensor::from_slice(part, v.shape(), g.device())?.to_dtype(g.dtype())?;
            grads.insert(v.as_tensor(), summed);
        }
    }
    Ok(())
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
/// share `limit` of the samples (`train.max_unconverged_adjoint`); `sharded`: of the whole
/// batch's samples, counted over the ranks (every rank reaches the same verdict).
pub fn check_adjoint(stats: Option<&SolveStats>, limit: f64, sharded: bool) -> Result<()> {
    let Some(stats) = stats else { return Ok(()) };
    // [unconverged, samples, largest residual, most iterations]
    let mut counts = [unconverged(stats) as f64, stats.len() as f64];
    let mut worst = [stats.max_residual(), stats.max_steps() as f64];
    if sharded {
        crate::dist::sum_f64(&mut counts);
        crate::dist::max_f64(&mut worst);
    }
    let [bad, len] = counts;
    if bad > limit * len {
        bail!(
            "the adjoint solve stopped above its tolerance for {bad} of {len} samples (more than train.max_unconverged_adjoint = {limit}; largest residual {:.3e} after {} iterations): the gradient would be wrong. Raise model.deq.adjoint.max_iter, loosen model.deq.adjoint.tol, or use gradient = \"implicit_direct\"",
            worst[0],
            worst[1]
        );
    }
    Ok(())
}
