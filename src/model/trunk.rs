//! The classifier's CNN trunk: on the CPU one fused op for its blocks, elsewhere candle's ops.

use candle_core::{Module, ModuleT, Tensor};
use candle_nn::{Linear, VarBuilder};

use super::{ClassifierConfig, Mode};
use crate::backend::Backend;
use crate::cpu::feature::feature_layer;
use crate::error::Result;
use crate::layers::dropout::{seeded_dropout_on, SeededDropout};
use crate::replica::ReplicaSum;
use std::sync::Arc;

/// A convolution's parameters (candle-nn's names: `weight` [Co, Ci / groups, k, k], `bias`).
#[derive(Debug, Clone)]
struct Conv {
    w: Tensor,
    b: Tensor,
    k: usize,
    groups: usize,
}

impl Conv {
    fn new(
        ci: usize,
        co: usize,
        k: usize,
        groups: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let bound = 1.0 / ((ci / groups * k * k) as f64).sqrt();
        let init = candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        };
        Ok(Conv {
            w: vb.get_with_hints((co, ci / groups, k, k), "weight", init)?,
            b: vb.get_with_hints(co, "bias", init)?,
            k,
            groups,
        })
    }

    /// The generic path (candle ops); the fast path is the fused block.
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let co = self.w.dims()[0];
        x.conv2d(&self.w, self.k / 2, 1, 1, self.groups)?
            .broadcast_add(&self.b.reshape((1, co, 1, 1))?)
    }
}

/// Batch norm (followed by ReLU) with running statistics (candle-nn's names), momentum 0.1 and
/// the unbiased variance in the running average, as PyTorch.
#[derive(Debug, Clone)]
struct BatchNorm {
    gamma: Tensor,
    beta: Tensor,
    running_mean: candle_core::Var,
    running_var: candle_core::Var,
}

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

impl BatchNorm {
    fn new(c: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        use candle_nn::Init;
        Ok(BatchNorm {
            gamma: vb.get_with_hints(c, "weight", Init::Const(1.0))?,
            beta: vb.get_with_hints(c, "bias", Init::Const(0.0))?,
            running_mean: candle_core::Var::from_tensor(&vb.get_with_hints(
                c,
                "running_mean",
                Init::Const(0.0),
            )?)?,
            running_var: candle_core::Var::from_tensor(&vb.get_with_hints(
                c,
                "running_var",
                Init::Const(1.0),
            )?)?,
        })
    }

    fn update_running(&self, mean: &[f64], var: &[f64], count: usize) -> candle_core::Result<()> {
        let unbias = count as f64 / (count.max(2) - 1) as f64;
        let rm = self
            .running_mean
            .as_tensor()
            .to_dtype(candle_core::DType::F64)?
            .to_vec1::<f64>()?;
        let rv = self
            .running_var
            .as_tensor()
            .to_dtype(candle_core::DType::F64)?
            .to_vec1::<f64>()?;
        let nm: Vec<f64> = rm
            .iter()
            .zip(mean)
            .map(|(r, m)| (1.0 - BN_MOMENTUM) * r + BN_MOMENTUM * m)
            .collect();
        let nv: Vec<f64> = rv
            .iter()
            .zip(var)
            .map(|(r, v)| (1.0 - BN_MOMENTUM) * r + BN_MOMENTUM * v * unbias)
            .collect();
        let dev = self.running_mean.device().clone();
        let dt = self.running_mean.dtype();
        self.running_mean
            .set(&Tensor::new(nm.as_slice(), &dev)?.to_dtype(dt)?)?;
        self.running_var
            .set(&Tensor::new(nv.as_slice(), &dev)?.to_dtype(dt)?)?;
        Ok(())
    }

    /// relu(batch_norm(x)), updating the running statistics in training.
    fn forward_relu(&self, x: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let shape = (1, c, 1, 1);
        let (mean, var) = if train {
            let m = x.mean_keepdim(0)?.mean_keepdim(2)?.mean_keepdim(3)?;
            let v = x
                .broadcast_sub(&m)?
                .sqr()?
                .mean_keepdim(0)?
                .mean_keepdim(2)?
                .mean_keepdim(3)?;
            let (mh, vh) = (
                m.flatten_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_vec1()?,
                v.flatten_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_vec1()?,
            );
            self.update_running(&mh, &vh, b * h * w)?;
            (m, v)
        } else {
            (
                self.running_mean.as_tensor().reshape(shape)?,
                self.running_var.as_tensor().reshape(shape)?,
            )
        };
        let xhat = x
            .broadcast_sub(&mean)?
            .broadcast_div(&(var + BN_EPS)?.sqrt()?)?;
        xhat.broadcast_mul(&self.gamma.reshape(shape)?)?
            .broadcast_add(&self.beta.reshape(shape)?)?
            .relu()
    }
}

/// 2x2 max-pooling on the generic path: the max over reshaped windows (candle 0.11's
/// `max_pool2d` backward scales gradients by 1/4).
fn max_pool2(x: &Tensor) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = (h / 2, w / 2);
    let x = x.narrow(2, 0, 2 * oh)?.narrow(3, 0, 2 * ow)?.contiguous()?;
    x.reshape((b, c, oh, 2, ow, 2))?.max(5)?.max(3)
}

/// One block on the generic path: [depthwise ->] conv -> batch norm -> ReLU -> max-pool,
/// composed of candle's ops.
fn block(
    x: &Tensor,
    dw: Option<&Conv>,
    conv: &Conv,
    bn: &BatchNorm,
    train: bool,
) -> candle_core::Result<Tensor> {
    let h = match dw {
        Some(dw) => dw.forward(x)?,
        None => x.clone(),
    };
    max_pool2(&bn.forward_relu(&conv.forward(&h)?, train)?)
}

/// The blocks on the CPU fast path: one fused op for all of them
/// ([`crate::cpu::FusedTrunk`]), their parameters packed in block order, and the running
/// statistics updated from the batch statistics the op reports.
fn fused_blocks(
    x: &Tensor,
    blocks: &[(Option<&Conv>, &Conv, &BatchNorm)],
    train: bool,
    replicas: Option<&Arc<dyn ReplicaSum>>,
) -> candle_core::Result<Tensor> {
    let host = |v: &candle_core::Var| {
        v.as_tensor()
            .to_dtype(candle_core::DType::F64)?
            .to_vec1::<f64>()
    };
    let (b, mut ci, mut h, mut w) = x.dims4()?;
    let mut parts = Vec::with_capacity(6 * blocks.len());
    let mut ops = Vec::with_capacity(blocks.len());
    // (the statistics a block reports, its batch norm, the values each statistic is over)
    let mut reports = Vec::with_capacity(blocks.len());
    for &(dw, conv, bn) in blocks {
        if let Some(dw) = dw {
            parts.push(dw.w.flatten_all()?);
            parts.push(dw.b.clone());
        }
        parts.extend([
            conv.w.flatten_all()?,
            conv.b.clone(),
            bn.gamma.clone(),
            bn.beta.clone(),
        ]);
        let stats: crate::cpu::BatchStats = Default::default();
        let running = if train {
            None
        } else {
            Some((host(&bn.running_mean)?, host(&bn.running_var)?))
        };
        let co = conv.w.dims()[0];
        ops.push(crate::cpu::FusedBlock {
            ci,
            co,
            k: conv.k,
            depthwise: dw.is_some(),
            bn: crate::cpu::BatchNormRelu {
                eps: BN_EPS,
                running,
                batch_stats: stats.clone(),
                replicas: replicas.cloned(),
            },
            saved: Default::default(),
        });
        reports.push((stats, bn, b * h * w));
        (ci, h, w) = (co, h / 2, w / 2);
    }
    let params = Tensor::cat(&parts, 0)?;
    let y = crate::cpu::fused_trunk(x, &params, crate::cpu::FusedTrunk::new(ops))?;
    if train {
        // The running averages take the whole batch's count (its unbiased variance).
        let share = match replicas {
            Some(r) => {
                let mut rows = [b as f64];
                r.sum(&mut rows);
                rows[0] / b.max(1) as f64
            }
            None => 1.0,
        };
        for (stats, bn, count) in reports {
            let count = (count as f64 * share).round() as usize;
            let st = stats.lock().ok().and_then(|g| g.clone());
            if let Some((m, v)) = st {
                bn.update_running(&m, &v, count)?;
            }
        }
    }
    Ok(y)
}

/// Conv 3x3 -> BN -> ReLU -> pool, then twice depthwise 3x3 -> pointwise 1x1 -> BN -> ReLU ->
/// pool, flatten, dropout, linear -> ReLU: the features u of the DEQ.
///
/// On the CPU (f32 or f64) it runs on the fused CPU kernels; elsewhere, or with
/// [`Backend::TensorOps`], on candle's tensor ops.
#[derive(Debug, Clone)]
pub struct Trunk {
    conv1: Conv,
    bn1: BatchNorm,
    dw2: Conv,
    pw2: Conv,
    bn2: BatchNorm,
    dw3: Conv,
    pw3: Conv,
    bn3: BatchNorm,
    fc: Linear,
    dropout: f32,
    backend: Backend,
    /// The replicas sharing each training batch (synchronized batch norm), if any.
    replicas: Option<Arc<dyn ReplicaSum>>,
}

impl Trunk {
    /// The trunk of `cfg`, parameters under `vb`.
    pub fn new(cfg: &ClassifierConfig, vb: VarBuilder) -> Result<Self> {
        let flat = 64 * (cfg.image_size / 8) * (cfg.image_size / 8);
        Ok(Trunk {
            conv1: Conv::new(cfg.in_channels, 32, 3, 1, vb.pp("conv1"))?,
            bn1: BatchNorm::new(32, vb.pp("bn1"))?,
            dw2: Conv::new(32, 32, 3, 32, vb.pp("dw2"))?,
            pw2: Conv::new(32, 64, 1, 1, vb.pp("pw2"))?,
            bn2: BatchNorm::new(64, vb.pp("bn2"))?,
            dw3: Conv::new(64, 64, 3, 64, vb.pp("dw3"))?,
            pw3: Conv::new(64, 64, 1, 1, vb.pp("pw3"))?,
            bn3: BatchNorm::new(64, vb.pp("bn3"))?,
            fc: candle_nn::linear(flat, cfg.features, vb.pp("fc"))?,
            dropout: cfg.dropout,
            backend: cfg.backend,
            replicas: None,
        })
    }
}

impl Trunk {
    /// Runs the trunk on `backend` from now on.
    pub fn set_backend(&mut self, backend: Backend) {
        self.backend = backend;
    }

    /// Normalizes training batches with the statistics of the whole batch shared by
    /// `replicas` (each holding a shard of its rows; [`crate::replica`]); None: each batch
    /// its own. Runs on the CPU kernels only.
    pub fn set_replicas(&mut self, replicas: Option<Arc<dyn ReplicaSum>>) {
        self.replicas = replicas;
    }

    /// The features u for `xs` in `mode`.
    pub fn forward_mode(&self, xs: &Tensor, mode: Mode) -> candle_core::Result<Tensor> {
        let train = mode.is_train();
        let fast = self.backend.cpu_kernels(xs);
        let h = if fast {
            fused_blocks(
                xs,
                &[
                    (None, &self.conv1, &self.bn1),
                    (Some(&self.dw2), &self.pw2, &self.bn2),
                    (Some(&self.dw3), &self.pw3, &self.bn3),
                ],
                train,
                self.replicas.as_ref(),
            )?
        } else {
            if train && self.replicas.is_some() {
                candle_core::bail!(
                    "batch norm synchronized over replicas runs on the CPU kernels only (this batch is on {:?} with the {:?} backend)",
                    xs.device(),
                    self.backend
                )
            }
            let h = block(xs, None, &self.conv1, &self.bn1, train)?;
            let h = block(&h, Some(&self.dw2), &self.pw2, &self.bn2, train)?;
            block(&h, Some(&self.dw3), &self.pw3, &self.bn3, train)?
        };
        let h = h.flatten_from(1)?;
        let dropout = match mode {
            Mode::Train {
                dropout_seed,
                first_row,
            } if self.dropout > 0.0 => Some(SeededDropout {
                p: self.dropout,
                seed: dropout_seed,
                offset: (first_row * h.dims()[1]) as u64,
            }),
            _ => None,
        };
        match (fast, self.fc.bias()) {
            (true, Some(bias)) => feature_layer(&h, self.fc.weight(), bias, dropout),
            _ => {
                let h = match dropout {
                    Some(d) => seeded_dropout_on(&h, d, self.backend)?,
                    None => h,
                };
                self.fc.forward(&h)?.relu()
            }
        }
    }
}

impl ModuleT for Trunk {
    fn forward_t(&self, xs: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mode = if train {
            Mode::train(rand::random())
        } else {
            Mode::Eval
        };
        self.forward_mode(xs, mode)
    }
}
