//! The reference image classifier: a depthwise-separable CNN trunk, a contracting DEQ with
//! input-dependent weights, and a linear head (see `shared/spec/reference.md`).

use candle_core::{Module, ModuleT, Tensor};
use candle_nn::{BatchNorm, Conv2d, Conv2dConfig, Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::deq::{ContractiveDeq, DeqConfig};
use crate::error::{check_shape, Error, Result};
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
        if self.image_size == 0 || self.image_size % 8 != 0 {
            return bad("image_size", format!("{} must be a positive multiple of 8", self.image_size));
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
        self.deq.validate()
    }
}

/// Conv 3x3 -> BN -> ReLU -> pool, then twice depthwise 3x3 -> pointwise 1x1 -> BN -> ReLU ->
/// pool, flatten, dropout, linear -> ReLU: the features u of the DEQ.
#[derive(Debug, Clone)]
pub struct Trunk {
    conv1: Conv2d,
    bn1: BatchNorm,
    dw2: Conv2d,
    pw2: Conv2d,
    bn2: BatchNorm,
    dw3: Conv2d,
    pw3: Conv2d,
    bn3: BatchNorm,
    fc: Linear,
    dropout: f32,
}

impl Trunk {
    /// The trunk of `cfg`, parameters under `vb`.
    pub fn new(cfg: &ClassifierConfig, vb: VarBuilder) -> Result<Self> {
        let pad = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let dw = |c: usize| Conv2dConfig {
            padding: 1,
            groups: c,
            ..Default::default()
        };
        let flat = 64 * (cfg.image_size / 8) * (cfg.image_size / 8);
        Ok(Trunk {
            conv1: candle_nn::conv2d(cfg.in_channels, 32, 3, pad, vb.pp("conv1"))?,
            bn1: candle_nn::batch_norm(32, 1e-5, vb.pp("bn1"))?,
            dw2: candle_nn::conv2d(32, 32, 3, dw(32), vb.pp("dw2"))?,
            pw2: candle_nn::conv2d(32, 64, 1, Default::default(), vb.pp("pw2"))?,
            bn2: candle_nn::batch_norm(64, 1e-5, vb.pp("bn2"))?,
            dw3: candle_nn::conv2d(64, 64, 3, dw(64), vb.pp("dw3"))?,
            pw3: candle_nn::conv2d(64, 64, 1, Default::default(), vb.pp("pw3"))?,
            bn3: candle_nn::batch_norm(64, 1e-5, vb.pp("bn3"))?,
            fc: candle_nn::linear(flat, cfg.features, vb.pp("fc"))?,
            dropout: cfg.dropout,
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

/// Inverted dropout with a mask drawn from `seed` (ChaCha8), on the host.
fn seeded_dropout(xs: &Tensor, p: f32, seed: u64) -> candle_core::Result<Tensor> {
    use rand::{Rng, SeedableRng};
    if p == 0.0 {
        return Ok(xs.clone());
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let keep = 1.0 / (1.0 - p);
    let mask: Vec<f32> = (0..xs.elem_count()).map(|_| if rng.random::<f32>() < p { 0.0 } else { keep }).collect();
    let mask = Tensor::from_vec(mask, xs.shape(), &candle_core::Device::Cpu)?
        .to_dtype(xs.dtype())?
        .to_device(xs.device())?;
    xs * mask
}

impl Trunk {
    /// The features u for `xs` in `mode`.
    pub fn forward_mode(&self, xs: &Tensor, mode: Mode) -> candle_core::Result<Tensor> {
        let train = mode.is_train();
        let h = self.bn1.forward_t(&self.conv1.forward(xs)?, train)?.relu()?.max_pool2d(2)?;
        let h = self.pw2.forward(&self.dw2.forward(&h)?)?;
        let h = self.bn2.forward_t(&h, train)?.relu()?.max_pool2d(2)?;
        let h = self.pw3.forward(&self.dw3.forward(&h)?)?;
        let h = self.bn3.forward_t(&h, train)?.relu()?.max_pool2d(2)?;
        let h = h.flatten_from(1)?;
        let h = match mode {
            Mode::Train { dropout_seed } => seeded_dropout(&h, self.dropout, dropout_seed)?,
            Mode::Eval => h,
        };
        self.fc.forward(&h)?.relu()
    }
}

impl ModuleT for Trunk {
    fn forward_t(&self, xs: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mode = if train { Mode::Train { dropout_seed: rand::random() } } else { Mode::Eval };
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
            deq: ContractiveDeq::new(cfg.features, cfg.deq.clone(), vb.pp("deq"))?,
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

    /// The trunk's features.
    pub fn features(&self, images: &Tensor, mode: Mode) -> Result<Tensor> {
        let (c, s) = (self.cfg.in_channels, self.cfg.image_size);
        check_shape("classifier input", images, &[None, Some(c), Some(s), Some(s)], || format!("[batch, {c}, {s}, {s}]"))?;
        Ok(crate::profile::time(crate::profile::Span::TrunkForward, || self.trunk.forward_mode(images, mode))?)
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
        let mode = if train { Mode::Train { dropout_seed: rand::random() } } else { Mode::Eval };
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
    let data = varmap.data().lock().map_err(|_| Error::LinAlg("poisoned VarMap lock".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let last = cfg.deq.hidden.len().to_string();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let parts: Vec<&str> = name.split('.').collect();
        let leaf = *parts.last().unwrap_or(&"");
        let layer = parts.get(parts.len().wrapping_sub(2)).copied().unwrap_or("");
        let is_bn = parts.iter().any(|p| p.starts_with("bn"));
        let is_hyper_last = parts.first() == Some(&"deq") && layer == last;
        let values: Vec<f64> = if leaf == "running_mean" || (is_bn && leaf == "bias") || (is_hyper_last && leaf == "bias") {
            vec![0.0; n]
        } else if leaf == "running_var" || (is_bn && leaf == "weight") {
            vec![1.0; n]
        } else if is_hyper_last {
            (0..n).map(|_| rng.random_range(-cfg.deq.init_scale..=cfg.deq.init_scale)).collect()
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
