//! The reference image classifier: a depthwise-separable CNN trunk, a contracting DEQ with
//! input-dependent weights, and a linear head (see `shared/spec/reference.md`).

use candle_core::{Module, ModuleT, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::backend::Backend;
use crate::cpu::feature::feature_layer;
use crate::error::{check_shape, Error, Result};
use crate::layers::deq::{ContractiveDeq, DeqConfig};
use crate::layers::dropout::{seeded_dropout_on, SeededDropout};
use crate::solver::SolveStats;

/// Architecture of [`ImplicitClassifier`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClassifierConfig {
    /// Input channels (1 for MNIST, 3 for CIFAR-10).
    pub in_channels: usize,
    /// Input side length (the trunk needs a multiple of 8; 32 in the reference).
    pub image_size: usize,
    /// Feature size h after the trunk (24 for MNIST, 64 for CIFAR-10).
    pub features: usize,
    /// Dropout before the feature layer.
    pub dropout: f32,
    /// Number of classes.
    pub classes: usize,
    /// The implicit layer.
    pub deq: DeqConfig,
    /// The CPU kernels where they apply, or candle's tensor ops everywhere, for the whole
    /// model (its DEQ layer included); a run-time choice, not part of the saved config.
    #[serde(skip)]
    pub backend: Backend,
}

impl Default for ClassifierConfig {
    fn default() -> Self {
        ClassifierConfig {
            in_channels: 1,
            image_size: 32,
            features: 24,
            dropout: 0.3,
            classes: 10,
            deq: DeqConfig::default(),
            backend: Backend::Auto,
        }
    }
}

impl ClassifierConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(Error::Config { field, reason });
        if self.in_channels == 0 {
            return bad("in_channels", "must be at least 1".into());
        }
        if self.image_size == 0 || !self.image_size.is_multiple_of(8) {
            return bad(
                "image_size",
                format!("{} must be a positive multiple of 8", self.image_size),
            );
        }
        if self.features == 0 {
            return bad("features", "must be at least 1".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad("dropout", format!("{} is outside [0, 1)", self.dropout));
        }
        if self.classes < 2 {
            return bad("classes", format!("{} must be at least 2", self.classes));
        }
        // The largest tensors, in u128 so that no product wraps: an image, the feature layer
        // (64 (s / 8)^2 x features), a hypernetwork's last layer (hidden x n^2).
        let (s, n) = (self.image_size as u128, self.deq.n as u128);
        let hidden = *self.deq.hidden.last().unwrap_or(&self.features) as u128;
        const LIMIT: u128 = 1 << 30;
        for (field, elems) in [
            ("image_size", self.in_channels as u128 * s * s),
            ("features", 64 * (s / 8) * (s / 8) * self.features as u128),
            ("deq.n", (hidden + 1) * n * n),
        ] {
            if elems > LIMIT {
                return bad(
                    field,
                    format!(
                        "a tensor of {elems} elements ({} GB in f32): at most {LIMIT}",
                        elems * 4 / 1_000_000_000
                    ),
                );
            }
        }
        self.deq.validate()
    }
}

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
            },
            saved: Default::default(),
        });
        reports.push((stats, bn, b * h * w));
        (ci, h, w) = (co, h / 2, w / 2);
    }
    let params = Tensor::cat(&parts, 0)?;
    let y = crate::cpu::fused_trunk(x, &params, crate::cpu::FusedTrunk::new(ops))?;
    if train {
        for (stats, bn, count) in reports {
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
        })
    }
}

/// Train or eval mode. Training carries the seed of its dropout mask, so that a run is a
/// function of its seed alone (candle's CPU RNG cannot be seeded).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Evaluation: batch-norm running statistics, no dropout.
    Eval,
    /// Training: batch statistics, dropout drawn from this seed.
    Train {
        /// Seed of the dropout mask.
        dropout_seed: u64,
    },
}

impl Mode {
    /// True in training mode.
    pub fn is_train(&self) -> bool {
        matches!(self, Mode::Train { .. })
    }
}

impl Trunk {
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
            )?
        } else {
            let h = block(xs, None, &self.conv1, &self.bn1, train)?;
            let h = block(&h, Some(&self.dw2), &self.pw2, &self.bn2, train)?;
            block(&h, Some(&self.dw3), &self.pw3, &self.bn3, train)?
        };
        let h = h.flatten_from(1)?;
        let dropout = match mode {
            Mode::Train { dropout_seed } if self.dropout > 0.0 => Some(SeededDropout {
                p: self.dropout,
                seed: dropout_seed,
            }),
            _ => None,
        };
        match (fast, self.fc.bias()) {
            (true, Some(bias)) => feature_layer(&h, self.fc.weight(), bias, dropout),
            _ => {
                let h = match dropout {
                    Some(d) => seeded_dropout_on(&h, d.p, d.seed, self.backend)?,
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
            Mode::Train {
                dropout_seed: rand::random(),
            }
        } else {
            Mode::Eval
        };
        self.forward_mode(xs, mode)
    }
}

/// The reference classifier: trunk -> contracting DEQ with input-dependent W(u), B(u) -> linear.
#[derive(Debug, Clone)]
pub struct ImplicitClassifier {
    trunk: Trunk,
    deq: ContractiveDeq,
    head: Linear,
    cfg: ClassifierConfig,
}

/// Logits with the equilibrium and its statistics.
#[derive(Debug, Clone)]
pub struct ClassifierOutput {
    /// Logits [B, classes].
    pub logits: Tensor,
    /// Trunk features u [B, features].
    pub features: Tensor,
    /// The equilibrium x* [B, n].
    pub equilibrium: Tensor,
    /// Per-sample solver statistics.
    pub stats: SolveStats,
}

impl ImplicitClassifier {
    /// Builds the model; parameters under "trunk", "deq" and "head".
    pub fn new(cfg: ClassifierConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        Ok(ImplicitClassifier {
            trunk: Trunk::new(&cfg, vb.pp("trunk"))?,
            // One switch for the whole model: the layer runs on the classifier's backend.
            deq: ContractiveDeq::new(
                cfg.features,
                DeqConfig {
                    backend: cfg.backend,
                    ..cfg.deq.clone()
                },
                vb.pp("deq"),
            )?,
            head: candle_nn::linear(cfg.deq.n, cfg.classes, vb.pp("head"))?,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ClassifierConfig {
        &self.cfg
    }

    /// The implicit layer (for certificates and solver studies).
    pub fn deq(&self) -> &ContractiveDeq {
        &self.deq
    }

    /// The linear head on equilibria x* [B, n].
    pub fn head_forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.head.forward(x)?)
    }

    /// The implicit layer, to change its solvers.
    pub fn deq_mut(&mut self) -> &mut ContractiveDeq {
        &mut self.deq
    }

    /// The trunk's features.
    pub fn features(&self, images: &Tensor, mode: Mode) -> Result<Tensor> {
        let (c, s) = (self.cfg.in_channels, self.cfg.image_size);
        check_shape(
            "classifier input",
            images,
            &[None, Some(c), Some(s), Some(s)],
            || format!("[batch, {c}, {s}, {s}]"),
        )?;
        Ok(crate::profile::time(
            crate::profile::Span::TrunkForward,
            || self.trunk.forward_mode(images, mode),
        )?)
    }

    /// Full forward pass with the equilibrium's statistics.
    pub fn forward_with_stats(&self, images: &Tensor, mode: Mode) -> Result<ClassifierOutput> {
        let features = self.features(images, mode)?;
        let out = self.deq.forward_t(&features, mode.is_train())?;
        let logits = self.head.forward(&out.x)?;
        Ok(ClassifierOutput {
            logits,
            features,
            equilibrium: out.x,
            stats: out.stats,
        })
    }
}

impl ModuleT for ImplicitClassifier {
    fn forward_t(&self, xs: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mode = if train {
            Mode::Train {
                dropout_seed: rand::random(),
            }
        } else {
            Mode::Eval
        };
        Ok(self.forward_with_stats(xs, mode)?.logits)
    }
}

/// Re-initializes every variable of `varmap` from `seed` with PyTorch's default rules, so
/// that a run is reproducible (candle's CPU RNG cannot be seeded):
/// weights and biases of linear and conv layers uniform in +-1/sqrt(fan_in), batch norm
/// (1, 0) with running statistics (0, 1), and the hypernetworks' last layers uniform in
/// +-`init_scale` with zero bias. Variables are visited in name order.
pub fn seeded_init(varmap: &candle_nn::VarMap, seed: u64, cfg: &ClassifierConfig) -> Result<()> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let data = varmap
        .data()
        .lock()
        .map_err(|_| Error::LinAlg("poisoned VarMap lock".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let last = cfg.deq.hidden.len().to_string();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let parts: Vec<&str> = name.split('.').collect();
        let leaf = *parts.last().unwrap_or(&"");
        let layer = parts
            .get(parts.len().wrapping_sub(2))
            .copied()
            .unwrap_or("");
        let is_bn = parts.iter().any(|p| p.starts_with("bn"));
        let is_hyper_last = parts.first() == Some(&"deq") && layer == last;
        let values: Vec<f64> = if leaf == "running_mean"
            || (is_bn && leaf == "bias")
            || (is_hyper_last && leaf == "bias")
        {
            vec![0.0; n]
        } else if leaf == "running_var" || (is_bn && leaf == "weight") {
            vec![1.0; n]
        } else if is_hyper_last {
            (0..n)
                .map(|_| rng.random_range(-cfg.deq.init_scale..=cfg.deq.init_scale))
                .collect()
        } else {
            let prefix = &name[..name.len() - leaf.len()];
            let fan_in: usize = match data.get(&format!("{prefix}weight")) {
                Some(w) => w.dims()[1..].iter().product(),
                None => 1,
            };
            let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
            (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
        };
        let t = Tensor::from_vec(values, dims, &candle_core::Device::Cpu)?
            .to_dtype(var.dtype())?
            .to_device(var.device())?;
        var.set(&t)?;
    }
    Ok(())
}

/// Number of trainable parameters in a VarMap (batch-norm running statistics excluded).
pub fn parameter_count(varmap: &candle_nn::VarMap) -> usize {
    let data = varmap.data().lock().map(|d| {
        d.iter()
            .filter(|(name, _)| !name.contains("running_"))
            .map(|(_, v)| v.elem_count())
            .sum()
    });
    data.unwrap_or(0)
}
