//! The reference image classifier: a depthwise-separable CNN trunk, a contracting DEQ with
//! input-dependent weights, and a linear head (see `shared/spec/reference.md`).

use candle_core::{Module, ModuleT, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::backend::Backend;
use crate::error::{check_shape, Error, Result};
use crate::layers::deq::{ContractiveDeq, DeqConfig};
use crate::solver::SolveStats;

pub mod graph;
mod trunk;

pub use trunk::Trunk;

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
        /// The batch's first row in the whole batch: 0, unless the batch is a replica's
        /// shard (data-parallel training), whose dropout masks are then the rows' masks in
        /// the whole batch.
        first_row: usize,
    },
}

impl Mode {
    /// Training of a whole batch with dropout masks from `dropout_seed`.
    pub fn train(dropout_seed: u64) -> Self {
        Mode::Train {
            dropout_seed,
            first_row: 0,
        }
    }

    /// True in training mode.
    pub fn is_train(&self) -> bool {
        matches!(self, Mode::Train { .. })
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
    /// The adjoint solve's statistics, filled by the backward pass.
    pub adjoint: crate::AdjointReport,
    /// Samples that kept the parameterization's weaker certificate (searched certificates).
    pub weaker_certificates: usize,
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

    /// Runs the whole model on `backend` from now on (its trunk and its DEQ layer).
    pub fn set_backend(&mut self, backend: Backend) {
        self.cfg.backend = backend;
        self.trunk.set_backend(backend);
        self.deq.set_backend(backend);
    }

    /// Synchronizes the trunk's batch norm over the `replicas` that share each training
    /// batch (data-parallel training; [`crate::replica`]); None: each batch its own. Runs on
    /// the CPU kernels only.
    pub fn set_replicas(
        &mut self,
        replicas: Option<std::sync::Arc<dyn crate::replica::ReplicaSum>>,
    ) {
        self.trunk.set_replicas(replicas);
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

    /// Full forward pass in `mode` (evaluation, or training with seeded dropout), with the
    /// equilibrium's statistics.
    pub fn forward_mode(&self, images: &Tensor, mode: Mode) -> Result<ClassifierOutput> {
        self.forward_from(images, mode, None)
    }

    /// [`Self::forward_mode`] with the equilibrium solve started from `x0` [B, n] (a warm
    /// start, e.g. each sample's equilibrium from the previous epoch): the solution and the
    /// certified rule do not depend on the start (the iteration contracts from anywhere),
    /// the iterations and the a-priori bound, computed from the first step taken from `x0`, do.
    pub fn forward_from(
        &self,
        images: &Tensor,
        mode: Mode,
        x0: Option<&Tensor>,
    ) -> Result<ClassifierOutput> {
        let features = self.features(images, mode)?;
        let out = self.deq.forward_from(&features, x0, mode.is_train())?;
        let logits = self.head.forward(&out.x)?;
        Ok(ClassifierOutput {
            logits,
            features,
            equilibrium: out.x,
            stats: out.stats,
            adjoint: out.adjoint,
            weaker_certificates: out.weaker_certificates,
        })
    }
}

impl ModuleT for ImplicitClassifier {
    fn forward_t(&self, xs: &Tensor, train: bool) -> candle_core::Result<Tensor> {
        let mode = if train {
            Mode::train(rand::random())
        } else {
            Mode::Eval
        };
        Ok(self.forward_mode(xs, mode)?.logits)
    }
}

/// Re-initializes every variable of `varmap` from `seed` with PyTorch's default rules, so
/// that a run is reproducible (candle's CPU RNG cannot be seeded):
/// weights and biases of linear and conv layers uniform in +-1/sqrt(fan_in), batch norm
/// (1, 0) with running statistics (0, 1), and the hypernetworks' last layers uniform in
/// +-`init_scale` with zero bias. Variables are visited in name order.
pub fn seeded_init(varmap: &candle_nn::VarMap, seed: u64, cfg: &ClassifierConfig) -> Result<()> {
    use rand::Rng;
    let last = cfg.deq.hidden.len().to_string();
    reinit_in_name_order(varmap, seed, |name, n, fan_in, rng| {
        let parts: Vec<&str> = name.split('.').collect();
        let leaf = *parts.last().unwrap_or(&"");
        let layer = parts
            .get(parts.len().wrapping_sub(2))
            .copied()
            .unwrap_or("");
        let is_bn = parts.iter().any(|p| p.starts_with("bn"));
        let is_hyper_last = parts.first() == Some(&"deq") && layer == last;
        Ok(
            if leaf == "running_mean"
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
                let bound = 1.0 / fan_in.sqrt();
                (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
            },
        )
    })
}

/// Sets every variable of `varmap`, visited in name order, to the values `draw` returns
/// for it from its name, its element count, its layer's fan-in (the trailing dimensions of
/// the sibling "weight", at least 1) and one RNG seeded with `seed`: the shared walk of the
/// seeded initializations.
pub(crate) fn reinit_in_name_order(
    varmap: &candle_nn::VarMap,
    seed: u64,
    mut draw: impl FnMut(&str, usize, f64, &mut rand_chacha::ChaCha8Rng) -> Result<Vec<f64>>,
) -> Result<()> {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let data = varmap
        .data()
        .lock()
        .map_err(|_| Error::LinAlg("poisoned VarMap lock".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let leaf = name.rsplit('.').next().unwrap_or("");
        let prefix = &name[..name.len() - leaf.len()];
        let fan_in = data
            .get(&format!("{prefix}weight"))
            .map_or(1, |w| w.dims()[1..].iter().product::<usize>())
            .max(1) as f64;
        let values = draw(name, dims.iter().product(), fan_in, &mut rng)?;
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
