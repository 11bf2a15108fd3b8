//! Typed configs of graph runs (TOML), checked like the image configs: unknown keys and bad
//! values are refused with the key's name. A config is a graph config when its
//! `data.dataset` is one of the graph sources ([`is_graph_config`]).

use std::path::Path;

use anyhow::{bail, Context, Result};
use contractive_deq::graph::Normalization;
use contractive_deq::model::graph::GraphClassifierConfig;
use contractive_deq::optim::schedule::Schedule;
use contractive_deq::optim::OptimizerConfig;
use serde::{Deserialize, Serialize};

/// Where the graph comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraphDataset {
    /// A Planetoid citation graph in its raw format (`ind.NAME.*` in the data folder or its
    /// `raw/`), the standard public split.
    Planetoid,
    /// IGNN's synthetic chains ([`contractive_deq_datasets::graph::chains`]), generated.
    Chains,
    /// A seeded random graph for scale tests, generated.
    Random,
    /// A graph folder: edges.txt, labels.txt, train.txt, validation.txt, test.txt,
    /// features.txt.
    Folder,
}

/// The names `data.dataset` takes for graphs.
pub const GRAPH_DATASETS: [&str; 4] = ["planetoid", "chains", "random", "folder"];

/// The data section of a graph run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphDataConfig {
    /// The source.
    pub dataset: GraphDataset,
    /// The Planetoid graph's name (cora, citeseer, pubmed).
    #[serde(default)]
    pub name: Option<String>,
    /// The adjacency's normalization: "gcn" (||A||_2 <= 1; discrete-time models) or
    /// "shifted" (the paper's, spectrum in [0, 1]; undirected graphs, needed by
    /// continuous-time models).
    #[serde(default)]
    pub normalization: Normalization,
    /// Divide each node's features by their sum (Kipf & Welling's preprocessing).
    #[serde(default)]
    pub row_normalize: bool,
    /// Chains and folder graphs: directed edges (chains: from each node to the next, IGNN's,
    /// the default; folders: each listed edge from its first node to its second; off by
    /// default). Directed graphs need the discrete-time certificate and "gcn".
    #[serde(default)]
    pub directed: Option<bool>,
    /// Chains: nodes per chain.
    #[serde(default)]
    pub length: Option<usize>,
    /// Random graphs: nodes.
    #[serde(default)]
    pub nodes: Option<usize>,
    /// Random graphs: edges per node.
    #[serde(default)]
    pub degree: Option<usize>,
    /// Random graphs: features per node.
    #[serde(default)]
    pub features: Option<usize>,
    /// Random graphs: classes.
    #[serde(default)]
    pub classes: Option<usize>,
}

/// The loop of a graph run: full-batch, one optimizer step per epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphLoopConfig {
    /// Epochs (= optimizer steps).
    pub epochs: usize,
    /// Clip gradients to this global L2 norm; none disables clipping.
    #[serde(default)]
    pub grad_clip: Option<f64>,
    /// Start each solve from the previous equilibrium (any start converges; this saves
    /// iterations).
    #[serde(default = "yes")]
    pub warm_start: bool,
    /// Refuse a step whose adjoint solve stopped above its tolerance (a graph is one
    /// sample: any share below 1 refuses it; 1 accepts and reports it).
    #[serde(default = "crate::config::default_max_unconverged_adjoint")]
    pub max_unconverged_adjoint: f64,
}

fn yes() -> bool {
    true
}

/// A whole graph run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphTrainConfig {
    /// The one seed of the run: initialization, dropout, generated graphs.
    pub seed: u64,
    /// Data.
    pub data: GraphDataConfig,
    /// The model (features and classes are filled in from the data when 0).
    pub model: GraphClassifierConfig,
    /// The loop.
    pub train: GraphLoopConfig,
    /// The optimizer.
    pub optimizer: OptimizerConfig,
    /// The learning-rate schedule.
    #[serde(default)]
    pub schedule: Schedule,
}

/// True when the TOML file at `path` is a graph config (its `data.dataset` is a graph source).
pub fn is_graph_config(path: &Path) -> Result<bool> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read config {}", path.display()))?;
    Ok(is_graph_toml(&text))
}

/// [`is_graph_config`] on TOML text (false for text that does not parse: the image loader
/// then names the error).
pub fn is_graph_toml(text: &str) -> bool {
    let Ok(t) = toml::from_str::<toml::Table>(text) else {
        return false;
    };
    t.get("data")
        .and_then(|d| d.get("dataset"))
        .and_then(|v| v.as_str())
        .is_some_and(|s| GRAPH_DATASETS.contains(&s))
}

impl GraphTrainConfig {
    /// Parses and validates TOML text; `origin` names the file in messages.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let cfg: GraphTrainConfig =
            toml::from_str(text).map_err(|e| crate::config::toml_error(origin, text, &e))?;
        cfg.validate()
            .map_err(|e| crate::config::invalid(origin, e))?;
        Ok(cfg)
    }

    /// Reads a config file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config {}", path.display()))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The config with `key=value` overrides (as `cdeq train --set`), checked like the file.
    pub fn with_overrides(&self, sets: &[String]) -> Result<Self> {
        crate::config::with_overrides(self, sets, Self::from_toml)
    }

    /// Checks every field that does not depend on the data.
    pub fn validate(&self) -> Result<()> {
        if self.train.epochs == 0 {
            bail!("invalid value for `train.epochs`: must be at least 1");
        }
        crate::config::check_max_unconverged_adjoint(self.train.max_unconverged_adjoint)?;
        self.optimizer.validate()?;
        self.schedule.validate()?;
        let d = &self.data;
        match d.dataset {
            GraphDataset::Planetoid if d.name.is_none() => {
                bail!("`data.name` is required for planetoid graphs (for example \"cora\")")
            }
            GraphDataset::Chains if d.length.unwrap_or(0) == 0 => {
                bail!("`data.length` (nodes per chain, at least 1) is required for chains")
            }
            GraphDataset::Random => {
                for (k, v) in [
                    ("nodes", d.nodes),
                    ("degree", d.degree),
                    ("features", d.features),
                    ("classes", d.classes),
                ] {
                    if v.unwrap_or(0) == 0 {
                        bail!("`data.{k}` (at least 1) is required for random graphs");
                    }
                }
                // Before generating: the features, the edge list and the states.
                let n = d.nodes.unwrap_or(0) as u128;
                let limit = contractive_deq::model::graph::GRAPH_TENSOR_LIMIT;
                for (what, elems) in [
                    ("data.features", n * d.features.unwrap_or(0) as u128),
                    ("data.degree", n * d.degree.unwrap_or(0) as u128),
                    ("model.deq.m", n * self.model.deq.m as u128),
                ] {
                    if elems > limit {
                        bail!(
                            "invalid value for `data.nodes`: {n} nodes with this `{what}` make a tensor of {elems} elements ({} GB in f32), at most {limit}",
                            elems * 4 / 1_000_000_000
                        );
                    }
                }
            }
            _ => {}
        }
        if d.directed == Some(true)
            && matches!(d.dataset, GraphDataset::Planetoid | GraphDataset::Random)
        {
            bail!(
                "invalid value for `data.directed`: {:?} graphs are undirected (directed edges: chains or folder)",
                d.dataset
            );
        }
        // The model's sizes may still be 0 (filled from the data); check the rest.
        let mut m = self.model.clone();
        m.features = m.features.max(1);
        m.classes = m.classes.max(2);
        m.validate().context("invalid value in [model]")?;
        Ok(())
    }

    /// The TOML text (as saved in checkpoints).
    pub fn to_toml(&self) -> Result<String> {
        Ok(toml::to_string_pretty(self)?)
    }
}
