//! Batch norm fused with ReLU: batch statistics in training, running ones in evaluation.

use super::*;

/// Mean and biased variance per channel from the batch's [sums (C), sums of squares (C)]
/// over `n` values each.
pub(super) fn finish_stats(tot: &[f64], c: usize, n: f64) -> (Vec<f64>, Vec<f64>) {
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
    /// The replicas that share the batch (data-parallel training): the statistics are then
    /// the whole batch's ([`crate::replica`]).
    pub replicas: Option<Arc<dyn crate::replica::ReplicaSum>>,
}

impl BatchNormRelu {
    /// The whole batch's sums and count from this shard's (`sums` over `n` values each):
    /// summed over the replicas in training when there are some, else these.
    pub(super) fn whole_batch(&self, sums: &[f64], n: f64) -> (Vec<f64>, f64) {
        match &self.replicas {
            Some(r) if self.running.is_none() => {
                let mut all = Vec::with_capacity(sums.len() + 1);
                all.extend_from_slice(sums);
                all.push(n);
                r.sum(&mut all);
                let n = all.pop().unwrap_or(n);
                (all, n)
            }
            _ => (sums.to_vec(), n),
        }
    }

    /// [`bn_backward`] for a shard: the input-gradient coefficients from the whole batch's
    /// sums ([`Self::whole_batch`]), dgamma and dbeta from this shard's `sums` [sum g',
    /// sum g' x] alone (the caller sums the parameter gradients over the replicas).
    #[allow(clippy::type_complexity)]
    pub(super) fn shard_backward<T: Elem>(
        &self,
        gamma: &[T],
        mean: &[f64],
        invstd: &[f64],
        sums: &[f64],
        n: f64,
    ) -> (Vec<(T, T, T)>, Vec<f64>, Vec<f64>) {
        let train = self.running.is_none();
        let c = gamma.len();
        let local = bn_backward(gamma, mean, invstd, &sums[..c], &sums[c..], n, train);
        if !train || self.replicas.is_none() {
            return local;
        }
        let (all, n_all) = self.whole_batch(sums, n);
        let (coef, _, _) = bn_backward(gamma, mean, invstd, &all[..c], &all[c..], n_all, train);
        (coef, local.1, local.2)
    }
}
