//! Graph runs: node classification with the contracting graph layer, full-batch. The same
//! run folder, checkpoints (`last/`, `best/`, chosen on validation accuracy), `metrics.jsonl`
//! records and reports as the image models; the commands detect a graph config or
//! checkpoint by its `data.dataset` ([`config::is_graph_config`]).

pub mod config;
pub mod run;

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor, D};
use contractive_deq::graph::Adjacency;
use contractive_deq::model::graph::GraphClassifier;
use contractive_deq::SolveStats;
use contractive_deq_datasets::graph::{chains, load_folder, random, ChainsConfig, Graph};
use serde::Serialize;

use config::{GraphDataset, GraphTrainConfig};

/// A graph with its tensors.
pub struct GraphData {
    /// The graph as read.
    pub graph: Graph,
    /// Its normalized adjacency.
    pub adjacency: Arc<Adjacency>,
    /// Node features [nodes, features], f32.
    pub features: Tensor,
    /// Labels, `[nodes]`, u32.
    pub labels: Tensor,
    /// Training, validation and test node indices (u32).
    pub train: Tensor,
    /// Validation nodes.
    pub validation: Tensor,
    /// Test nodes.
    pub test: Tensor,
}

/// Loads or generates the graph of `cfg` (`data_dir` for Planetoid and folder graphs).
pub fn load_data(
    cfg: &GraphTrainConfig,
    data_dir: Option<&Path>,
    device: &Device,
) -> Result<GraphData> {
    let d = &cfg.data;
    let need_dir = || -> Result<&Path> {
        data_dir.ok_or_else(|| {
            anyhow::anyhow!(
                "--data-dir is required for {:?} graphs (the folder that holds them)",
                d.dataset
            )
        })
    };
    let graph = match d.dataset {
        GraphDataset::Planetoid => {
            let dir = need_dir()?;
            let name = d.name.as_deref().unwrap_or("cora");
            let file = format!("ind.{name}.graph");
            let found = [dir.to_path_buf(), dir.join("raw")]
                .into_iter()
                .find(|p| p.join(&file).is_file());
            match found {
                Some(p) => contractive_deq_datasets::planetoid::load(&p, name)?,
                None => bail!(
                    "{}: no {file} here or in raw/ (the Planetoid raw files ind.{name}.*)",
                    dir.display()
                ),
            }
        }
        GraphDataset::Chains => chains(&ChainsConfig {
            length: d.length.unwrap_or(10),
            seed: cfg.seed,
            directed: d.directed.unwrap_or(true),
            ..Default::default()
        })?,
        GraphDataset::Random => random(
            d.nodes.unwrap_or(0),
            d.degree.unwrap_or(0),
            d.features.unwrap_or(0),
            d.classes.unwrap_or(0),
            cfg.seed,
        )?,
        GraphDataset::Folder => load_folder(need_dir()?, d.directed.unwrap_or(false))?,
    };
    if graph.train.is_empty() || graph.test.is_empty() {
        bail!(
            "the graph has {} training and {} test nodes: both must be at least 1",
            graph.train.len(),
            graph.test.len()
        );
    }
    let n = graph.nodes();
    let states = n as u128 * cfg.model.deq.m.max(graph.num_features) as u128;
    let limit = contractive_deq::model::graph::GRAPH_TENSOR_LIMIT;
    if states > limit {
        bail!(
            "the graph's {n} nodes with model.deq.m = {} and {} features make a tensor of {states} elements ({} GB in f32), at most {limit}",
            cfg.model.deq.m,
            graph.num_features,
            states * 4 / 1_000_000_000
        );
    }
    let adjacency = Arc::new(if graph.directed {
        Adjacency::from_directed_edges(n, &graph.edges, d.normalization)?
    } else {
        Adjacency::from_edges(n, &graph.edges, d.normalization)?
    });
    if let Some(k) = graph.features.iter().position(|v| !v.is_finite()) {
        let f = graph.num_features.max(1);
        bail!(
            "node {}, feature {}: {} (node features must be finite numbers)",
            k / f,
            k % f,
            graph.features[k]
        );
    }
    let mut feats = graph.features.clone();
    if d.row_normalize {
        // In f64: a row of large f32 values would overflow an f32 sum (and become zeros).
        for row in feats.chunks_mut(graph.num_features) {
            let s: f64 = row.iter().map(|&x| x as f64).sum();
            if s != 0.0 {
                row.iter_mut().for_each(|x| *x = (*x as f64 / s) as f32);
            }
        }
    }
    let idx = |v: &[u32]| Tensor::from_slice(v, v.len(), device);
    Ok(GraphData {
        features: Tensor::from_vec(feats, (n, graph.num_features), device)?,
        labels: idx(&graph.labels)?,
        train: idx(&graph.train)?,
        validation: idx(&graph.validation)?,
        test: idx(&graph.test)?,
        adjacency,
        graph,
    })
}

/// Loss and accuracy of one set of nodes.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct NodeScore {
    /// Nodes.
    pub nodes: usize,
    /// Mean cross-entropy.
    pub loss: f64,
    /// Accuracy (fraction).
    pub accuracy: f64,
}

/// Cross-entropy (on the graph) and correct count of `logits` at the nodes `idx`.
pub fn score(logits: &Tensor, labels: &Tensor, idx: &Tensor) -> Result<(Tensor, NodeScore)> {
    let n = idx.dims1()?;
    if n == 0 {
        bail!("a score over zero nodes");
    }
    let l = logits.index_select(idx, 0)?;
    let y = labels.index_select(idx, 0)?;
    let loss = candle_nn::loss::cross_entropy(&l, &y)?;
    let correct = l
        .argmax(D::Minus1)?
        .eq(&y)?
        .to_dtype(DType::F64)?
        .sum_all()?
        .to_scalar::<f64>()?;
    let v = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    Ok((
        loss,
        NodeScore {
            nodes: n,
            loss: v,
            accuracy: correct / n as f64,
        },
    ))
}

/// An evaluation of a graph model (no dropout).
#[derive(Debug, Clone, Serialize)]
pub struct GraphEval {
    /// The test nodes' accuracy and loss and the solve, under the names every `cdeq eval`
    /// uses at its top level.
    #[serde(flatten)]
    pub summary: crate::evaluate::EvalSummary,
    /// Training nodes.
    pub train: NodeScore,
    /// Validation nodes (None when the split has none).
    pub validation: Option<NodeScore>,
    /// Test nodes.
    pub test: NodeScore,
    /// The solve: iterations, certified error bound, a-priori bound, status.
    pub solve: SolveStats,
}

/// Evaluates `model` on `data`, warm-started from `x0`; returns the equilibrium too.
pub fn evaluate(
    model: &GraphClassifier,
    data: &GraphData,
    x0: Option<&Tensor>,
) -> Result<(GraphEval, Tensor)> {
    let out = model.forward_t(&data.features, &data.adjacency, None, x0)?;
    let logits = out.logits.detach();
    let (_, train) = score(&logits, &data.labels, &data.train)?;
    let validation = if data.validation.dims1()? > 0 {
        Some(score(&logits, &data.labels, &data.validation)?.1)
    } else {
        None
    };
    let (_, test) = score(&logits, &data.labels, &data.test)?;
    let stats = &out.stats;
    let summary = crate::evaluate::EvalSummary {
        accuracy: test.accuracy,
        loss: test.loss,
        samples: test.nodes,
        converged: stats.converged_fraction(),
        mean_steps: stats.mean_steps(),
        max_steps: stats.max_steps(),
        diverged: stats.diverged(),
        // The graph solve is always certified.
        max_error_bound: Some(stats.max_error_bound()),
    };
    Ok((
        GraphEval {
            summary,
            train,
            validation,
            test,
            solve: out.stats,
        },
        out.state,
    ))
}

/// The anytime-inference curve of a graph model (`cdeq solvers --budget-curve`): its
/// certified solve stopped at each budget, with the test accuracy and the certified bound.
pub fn budget_curve(
    model: &mut GraphClassifier,
    data: &GraphData,
    budgets: &[usize],
) -> Result<Vec<crate::study::BudgetRow>> {
    let base = model.deq().config().solver;
    let mut rows = Vec::new();
    for &budget in budgets {
        model.set_solver(contractive_deq::graph::GraphSolverConfig {
            max_iter: budget,
            ..base
        })?;
        let (ev, _) = evaluate(model, data, None)?;
        rows.push(crate::study::BudgetRow {
            budget,
            accuracy: ev.test.accuracy,
            max_error_bound: ev.solve.max_error_bound(),
            converged: ev.solve.converged_fraction(),
            mean_steps: ev.solve.mean_steps(),
        });
    }
    model.set_solver(base)?;
    Ok(rows)
}

impl GraphEval {
    /// The report of `cdeq eval`.
    pub fn text(&self) -> String {
        let s = &self.solve;
        let mut t = format!(
            "test accuracy      {:.2}% ({} nodes)\ntest loss          {:.4}\n",
            100.0 * self.test.accuracy,
            self.test.nodes,
            self.test.loss
        );
        if let Some(v) = &self.validation {
            t += &format!(
                "validation         {:.2}% ({} nodes)\n",
                100.0 * v.accuracy,
                v.nodes
            );
        }
        t += &format!(
            "train              {:.2}% ({} nodes)\nconverged          {:.0}% of the equilibria (one solve for the whole graph; {} iterations, a-priori bound {}, certified relative error {:.2e})\n",
            100.0 * self.train.accuracy,
            self.train.nodes,
            100.0 * s.converged_fraction(),
            s.max_steps(),
            s.apriori_steps.first().copied().unwrap_or(f64::NAN),
            s.error_bound.first().copied().unwrap_or(f64::NAN),
        );
        t
    }
}

/// A graph checkpoint: its model, config and run state.
pub struct LoadedGraph {
    /// The variables.
    pub varmap: candle_nn::VarMap,
    /// The model.
    pub model: GraphClassifier,
    /// Its config.
    pub config: GraphTrainConfig,
    /// Its run state.
    pub state: crate::checkpoint::RunState,
}

/// Builds the model of `cfg` (sizes filled in) in `dtype`, initialized from `cfg.seed`.
pub fn build(
    cfg: &GraphTrainConfig,
    device: &Device,
    dtype: DType,
) -> Result<(candle_nn::VarMap, GraphClassifier)> {
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, dtype, device);
    let model = GraphClassifier::new(cfg.model.clone(), vb)?;
    contractive_deq::model::graph::seeded_init(&varmap, cfg.seed, &cfg.model)?;
    Ok((varmap, model))
}

/// Loads a graph checkpoint folder (or a run folder's best/) in `dtype`.
pub fn load(path: &Path, device: &Device, dtype: DType) -> Result<LoadedGraph> {
    use crate::checkpoint::{copy_vars, load_weights_from, parse_state, snapshot};
    let snap = snapshot(path)?;
    let dir = &snap.dir;
    let config =
        GraphTrainConfig::from_toml(&snap.config, &dir.join("config.toml").display().to_string())?;
    let (mut varmap, model) = build(&config, device, DType::F32)?;
    load_weights_from(&mut varmap, &snap.weights, dir)?;
    let state = parse_state(&snap.state, &snap.config, dir)?;
    if dtype == DType::F32 {
        return Ok(LoadedGraph {
            varmap,
            model,
            config,
            state,
        });
    }
    let (vm, model) = build(&config, device, dtype)?;
    copy_vars(&varmap, &vm)?;
    Ok(LoadedGraph {
        varmap: vm,
        model,
        config,
        state,
    })
}

/// True when `path` (a checkpoint or run folder) holds a graph checkpoint.
pub fn is_graph_checkpoint(path: &Path) -> bool {
    // Its config alone, read whole beside a writer that may be replacing the folder
    // (`checkpoint::snapshot` reads the weights too).
    for attempt in 1..=10u64 {
        let cfg = crate::checkpoint::resolve(path).join("config.toml");
        match std::fs::read_to_string(&cfg) {
            Ok(text) => return config::is_graph_toml(&text),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound && path.exists() => {
                std::thread::sleep(std::time::Duration::from_millis(5 * attempt))
            }
            Err(_) => return false,
        }
    }
    false
}
