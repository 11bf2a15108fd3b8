//! Batch norm fused with ReLU: batch statistics in training, running ones in evaluation.

use super::*;

/// Mean and biased variance per channel from per-sample [sums (C), sums of squares (C)].
pub(super) fn finish_stats(partial: &[f64], c: usize, n: f64) -> (Vec<f64>, Vec<f64>) {
    let tot = reduce_chunks(partial, 2 * c);
    let mean: Vec<f64> = tot[..c].iter().map(|s| s / n).collect();
    let var = (0..c)
        .map(|ch| (tot[c + ch] / n - mean[ch] * mean[ch]).max(0.0))
        .collect();
    (mean, var)
}

/// Batch norm as y = scale x + shift per channel; also 1 / sqrt(var + eps).
pub(super) fn bn_scale_shift<T: Elem>(
    gamma: &[T],
    beta: &[T],
    mean: &[f64],
    var: &[f64],
    eps: f64,
) -> (Vec<T>, Vec<T>, Vec<f64>) {
    let invstd: Vec<f64> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
    let scale = (0..gamma.len())
        .map(|c| T::from_f64(gamma[c].to_f64() * invstd[c]))
        .collect();
    let shift = (0..gamma.len())
        .map(|c| T::from_f64(beta[c].to_f64() - mean[c] * gamma[c].to_f64() * invstd[c]))
        .collect();
    (scale, shift, invstd)
}

/// The batch-norm + ReLU backward per channel, from the sums of g' = g [y > 0] and of g' x
/// over the batch: the input gradient is k g' + alpha x + beta, with (k, alpha, beta) returned
/// with dgamma and dbeta. In eval mode (running statistics) alpha = beta = 0.
#[allow(clippy::type_complexity)]
pub(super) fn bn_backward<T: Elem>(
    gamma: &[T],
    mean: &[f64],
    invstd: &[f64],
    sum_g: &[f64],
    sum_gx: &[f64],
    n: f64,
    train: bool,
) -> (Vec<(T, T, T)>, Vec<f64>, Vec<f64>) {
    let dbeta = sum_g.to_vec();
    let dgamma: Vec<f64> = (0..gamma.len())
        .map(|c| (sum_gx[c] - mean[c] * sum_g[c]) * invstd[c])
        .collect();
    let coef = (0..gamma.len())
        .map(|c| {
            let k = gamma[c].to_f64() * invstd[c];
            if train {
                let alpha = -k * invstd[c] * dgamma[c] / n;
                let beta = k * (-dbeta[c] / n + mean[c] * invstd[c] * dgamma[c] / n);
                (T::from_f64(k), T::from_f64(alpha), T::from_f64(beta))
            } else {
                (T::from_f64(k), T::ZERO, T::ZERO)
            }
        })
        .collect();
    (coef, dgamma, dbeta)
}

/// Batch statistics of the last training forward of a [`BatchNormRelu`] op: per-channel
/// mean and biased variance.
pub type BatchStats = Arc<Mutex<Option<(Vec<f64>, Vec<f64>)>>>;

/// Batch norm followed by ReLU: relu(gamma (x - mean) / sqrt(var + eps) + beta), per channel of
/// x [B, C, H, W]. With `running` given, those statistics are used (evaluation); otherwise the
/// batch's (training), which are also written to `batch_stats` for the running averages.
#[derive(Debug, Clone)]
pub struct BatchNormRelu {
    /// Variance epsilon.
    pub eps: f64,
    /// (mean, var) to use instead of the batch's.
    pub running: Option<(Vec<f64>, Vec<f64>)>,
    /// Where the batch statistics of a training forward go.
    pub batch_stats: BatchStats,
}
