//! A node classifier around the contracting graph layer: an encoder f(U) of the node
//! features (dropout, linear layers with ReLU between them), the equilibrium
//! H* = Psi(A H* W^T + f(U)) ([`GraphContractiveDeq`]), dropout and a linear readout.
//! The encoder only makes the bias, which does not touch the contraction: any Lipschitz
//! network serves.

use std::sync::Arc;

use candle_core::{Module, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::backend::Backend;
use crate::error::{check_shape, Error, Result};
use crate::graph::Adjacency;
use crate::layers::dropout::{seeded_dropout_on, SeededDropout};
use crate::layers::graph::{GraphContractiveDeq, GraphDeqConfig};
use crate::solver::SolveStats;

/// Architecture of [`GraphClassifier`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GraphClassifierConfig {
    /// Node feature size (the data's; filled in from it when 0).
    pub features: usize,
    /// Hidden sizes of the encoder (empty: f(U) = B U + b, one linear map).
    pub hidden: Vec<usize>,
    /// Whether the encoder's linear maps have biases. Without (IGNN's f(U) = B U), a node
    /// whose features are 0 starts at rest, so that only what reaches it over the graph
    /// sets its state (the chains benchmark).
    pub encoder_bias: bool,
    /// Dropout rate on the node features and on the equilibrium before the readout.
    pub dropout: f32,
    /// Number of classes (the data's; filled in from it when 0).
    pub classes: usize,
    /// The implicit graph layer.
    pub deq: GraphDeqConfig,
    /// The CPU kernels or candle's tensor ops (a run-time choice, not saved).
    #[serde(skip)]
    pub backend: Backend,
}

impl Default for GraphClassifierConfig {
    fn default() -> Self {
        GraphClassifierConfig {
            features: 0,
            hidden: vec![],
            encoder_bias: true,
            dropout: 0.5,
            classes: 0,
            deq: GraphDeqConfig::default(),
            backend: Backend::Auto,
        }
    }
}

impl GraphClassifierConfig {
    /// Validates every field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, reason: String| Err(Error::Config { field, reason });
        if self.features == 0 {
            return bad("features", "must be at least 1".into());
        }
        if self.classes < 2 {
            return bad("classes", format!("{} must be at least 2", self.classes));
        }
        if self.hidden.contains(&0) {
            return bad("hidden", "hidden sizes must be at least 1".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad("dropout", format!("{} is outside [0, 1)", self.dropout));
        }
        // The largest weights, in u128 so that no product wraps: W (m x m) and each layer
        // of the encoder and readout.
        let m = self.deq.m as u128;
        let mut widths = vec![self.features as u128];
        widths.extend(self.hidden.iter().map(|&h| h as u128));
        widths.push(m);
        let mut largest = ("deq.m", m * m);
        for w in widths.windows(2) {
            if w[0] * w[1] > largest.1 {
                largest = ("hidden", w[0] * w[1]);
            }
        }
        if m * self.classes as u128 > largest.1 {
            largest = ("classes", m * self.classes as u128);
        }
        if largest.1 > GRAPH_TENSOR_LIMIT {
            return bad(
                largest.0,
                format!(
                    "a weight of {} elements ({} GB in f32): at most {GRAPH_TENSOR_LIMIT}",
                    largest.1,
                    largest.1 * 4 / 1_000_000_000
                ),
            );
        }
        self.deq.validate()
    }
}

/// The largest tensor a graph model's config may ask for, in elements (as images: 2^30).
pub const GRAPH_TENSOR_LIMIT: u128 = 1 << 30;

/// What [`GraphClassifier::forward_t`] returns.
#[derive(Debug, Clone)]
pub struct GraphOutput {
    /// Class scores of every node, [nodes, classes].
    pub logits: Tensor,
    /// The equilibrium (detached), to warm-start the next solve.
    pub state: Tensor,
    /// The forward solve's statistics (one problem: the whole graph).
    pub stats: SolveStats,
    /// The adjoint solve's statistics, filled by the backward pass.
    pub adjoint: crate::AdjointReport,
}

/// Encoder, contracting graph layer, readout. Parameters under `vb`: "encoder.0", ...,
/// "deq.*", "readout".
///
/// ```
/// use std::sync::Arc;
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use contractive_deq::graph::{Adjacency, Normalization};
/// use contractive_deq::model::graph::{GraphClassifier, GraphClassifierConfig};
/// let vm = VarMap::new();
/// let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
/// let cfg = GraphClassifierConfig { features: 6, classes: 3, ..Default::default() };
/// let model = GraphClassifier::new(cfg, vb)?;
/// let adj = Arc::new(Adjacency::from_edges(4, &[(0, 1), (2, 3)], Normalization::Gcn)?);
/// let u = Tensor::randn(0f32, 1.0, (4, 6), &Device::Cpu)?;
/// let out = model.forward_t(&u, &adj, Some(7), None)?;
/// assert_eq!(out.logits.dims(), &[4, 3]);
/// # Ok::<(), contractive_deq::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct GraphClassifier {
    encoder: Vec<Linear>,
    deq: GraphContractiveDeq,
    readout: Linear,
    cfg: GraphClassifierConfig,
}

impl GraphClassifier {
    /// The model with its parameters under `vb`.
    pub fn new(cfg: GraphClassifierConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let mut encoder = Vec::with_capacity(cfg.hidden.len() + 1);
        let mut fan_in = cfg.features;
        for (i, &h) in cfg
            .hidden
            .iter()
            .chain(std::iter::once(&cfg.deq.m))
            .enumerate()
        {
            let vb = vb.pp("encoder").pp(i.to_string());
            encoder.push(if cfg.encoder_bias {
                candle_nn::linear(fan_in, h, vb)?
            } else {
                candle_nn::linear_no_bias(fan_in, h, vb)?
            });
            fan_in = h;
        }
        let mut deq_cfg = cfg.deq.clone();
        deq_cfg.backend = cfg.backend;
        Ok(GraphClassifier {
            encoder,
            deq: GraphContractiveDeq::new(deq_cfg, vb.pp("deq"))?,
            readout: candle_nn::linear(cfg.deq.m, cfg.classes, vb.pp("readout"))?,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &GraphClassifierConfig {
        &self.cfg
    }

    /// The graph layer.
    pub fn deq(&self) -> &GraphContractiveDeq {
        &self.deq
    }

    /// Runs on `backend` from now on.
    pub fn set_backend(&mut self, backend: Backend) {
        self.cfg.backend = backend;
        self.deq.set_backend(backend);
    }

    /// Replaces the forward solve's settings (tolerance, iteration budget).
    pub fn set_solver(&mut self, solver: crate::graph::GraphSolverConfig) -> Result<()> {
        self.deq.set_solver(solver)
    }

    /// f(U) [nodes, m]: the bias of the equilibrium.
    pub fn encode(&self, u: &Tensor, dropout_seed: Option<u64>) -> Result<Tensor> {
        check_shape("node features", u, &[None, Some(self.cfg.features)], || {
            format!("[nodes, {}]", self.cfg.features)
        })?;
        let mut x = self.dropout(u, dropout_seed)?;
        for (i, layer) in self.encoder.iter().enumerate() {
            if i > 0 {
                x = x.relu()?;
            }
            x = layer.forward(&x)?;
        }
        Ok(x)
    }

    fn dropout(&self, x: &Tensor, seed: Option<u64>) -> Result<Tensor> {
        match seed {
            Some(s) if self.cfg.dropout > 0.0 => {
                let mask = SeededDropout {
                    p: self.cfg.dropout,
                    seed: s,
                    offset: 0,
                };
                Ok(seeded_dropout_on(x, mask, self.cfg.backend)?)
            }
            _ => Ok(x.clone()),
        }
    }

    /// Checks the evaluation solve's reported error bound: solved again in f64 to
    /// `reference_tol` ([`crate::graph::check_bound`]).
    pub fn check_bound(
        &self,
        u: &Tensor,
        adjacency: &Arc<Adjacency>,
        reference_tol: f64,
    ) -> Result<crate::solver::BoundCheck> {
        let f = self.encode(u, None)?;
        self.deq.check_bound(adjacency, &f, reference_tol)
    }

    /// Logits of every node. `dropout_seed`: training (dropout with masks of that seed);
    /// None: evaluation. `x0` warm-starts the solve (any start converges).
    pub fn forward_t(
        &self,
        u: &Tensor,
        adjacency: &Arc<Adjacency>,
        dropout_seed: Option<u64>,
        x0: Option<&Tensor>,
    ) -> Result<GraphOutput> {
        let f = self.encode(u, dropout_seed)?;
        let out = self.deq.forward_from(adjacency, &f, x0)?;
        let state = out.x.detach();
        let h = self.dropout(&out.x, dropout_seed.map(|s| s ^ 0x9e37_79b9_7f4a_7c15))?;
        Ok(GraphOutput {
            logits: self.readout.forward(&h)?,
            state,
            stats: out.stats,
            adjoint: out.adjoint,
        })
    }
}

/// Re-initializes every variable of a [`GraphClassifier`]'s `varmap` from `seed`, with the
/// distributions candle's constructors draw from, so that a run is reproducible (candle's
/// CPU RNG cannot be seeded): linear weights normal with standard deviation
/// sqrt(2 / fan_in) (candle's Kaiming default), biases uniform in +-1/sqrt(fan_in), the
/// graph layer's "d" 0 and its matrix free variables uniform in +-`init_scale`. Variables
/// are visited in name order.
pub fn seeded_init(
    varmap: &candle_nn::VarMap,
    seed: u64,
    cfg: &GraphClassifierConfig,
) -> Result<()> {
    use rand::Rng;
    use rand_distr::{Distribution, Normal};
    super::reinit_in_name_order(varmap, seed, |name, n, fan_in, rng| {
        let leaf = name.rsplit('.').next().unwrap_or("");
        Ok(if name.starts_with("deq.") {
            let s = cfg.deq.init_scale;
            if leaf == "d" || s == 0.0 {
                vec![0.0; n]
            } else {
                (0..n).map(|_| rng.random_range(-s..=s)).collect()
            }
        } else if leaf == "weight" {
            let normal = Normal::new(0.0, (2.0 / fan_in).sqrt())
                .map_err(|e| Error::LinAlg(format!("initializing {name}: {e}")))?;
            (0..n).map(|_| normal.sample(rng)).collect()
        } else {
            let bound = 1.0 / fan_in.sqrt();
            (0..n).map(|_| rng.random_range(-bound..=bound)).collect()
        })
    })
}
