//! Node-classification graphs: the [`Graph`] every reader and generator returns, graphs from
//! edge-list folders, IGNN's synthetic "chains" benchmark and seeded random graphs for scale
//! tests. (The Planetoid citation graphs are in [`crate::planetoid`].)

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{DataError, Result};

/// A node-classification graph with its split.
#[derive(Debug, Clone, PartialEq)]
pub struct Graph {
    /// Node features, `nodes x num_features`, row-major.
    pub features: Vec<f32>,
    /// Features per node.
    pub num_features: usize,
    /// One label per node, `< classes`.
    pub labels: Vec<u32>,
    /// Number of classes.
    pub classes: usize,
    /// The edges (u, v), sorted, no self loops: with `directed`, u sends to v; without, both
    /// directions of each undirected edge are listed.
    pub edges: Vec<(u32, u32)>,
    /// Whether the edges are directed (messages flow from u to v only).
    pub directed: bool,
    /// Training nodes, ascending.
    pub train: Vec<u32>,
    /// Validation nodes, ascending.
    pub validation: Vec<u32>,
    /// Test nodes, ascending.
    pub test: Vec<u32>,
}

impl Graph {
    /// Number of nodes.
    pub fn nodes(&self) -> usize {
        self.labels.len()
    }
}

/// Both directions of every undirected pair, sorted, without self loops or duplicates.
pub fn symmetric_edges(pairs: impl IntoIterator<Item = (u32, u32)>) -> Vec<(u32, u32)> {
    let mut e: Vec<(u32, u32)> = pairs
        .into_iter()
        .filter(|(u, v)| u != v)
        .flat_map(|(u, v)| [(u, v), (v, u)])
        .collect();
    e.sort_unstable();
    e.dedup();
    e
}

/// Settings of IGNN's "chains" benchmark (SwiftieH/IGNN, `load_citation_chain`): `classes`
/// x `chains_per_class` chains of `length` nodes; the first node of each chain carries its
/// class as a one-hot in its first `classes` features, every other feature of every node is
/// 0 (IGNN's noise is 0); every node is labelled with its chain's class, so a node far from
/// its chain's head must get the class over up to `length - 1` hops. `train`, `validation`,
/// `test` nodes are drawn at random. With `directed` (IGNN's), each chain's edges point away
/// from its head (node i sends to node i + 1); without, they are undirected. The draw is
/// ChaCha8 with `seed`, not numpy's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChainsConfig {
    /// Classes (IGNN: 2).
    pub classes: usize,
    /// Chains per class (IGNN: 20).
    pub chains_per_class: usize,
    /// Nodes per chain (IGNN: 10; its paper varies it).
    pub length: usize,
    /// Features per node (IGNN: 100).
    pub features: usize,
    /// Training nodes (IGNN: 20).
    pub train: usize,
    /// Validation nodes (IGNN: 100).
    pub validation: usize,
    /// Test nodes (IGNN: 200).
    pub test: usize,
    /// Seed of the split.
    pub seed: u64,
    /// Edges from each node to the next only (IGNN's), or in both directions.
    pub directed: bool,
}

impl Default for ChainsConfig {
    fn default() -> Self {
        ChainsConfig {
            classes: 2,
            chains_per_class: 20,
            length: 10,
            features: 100,
            train: 20,
            validation: 100,
            test: 200,
            seed: 42,
            directed: true,
        }
    }
}

/// The chains graph ([`ChainsConfig`]).
pub fn chains(cfg: &ChainsConfig) -> Result<Graph> {
    let bad = |field: &'static str, reason: String| Err(DataError::Config { field, reason });
    if cfg.classes < 2 || cfg.chains_per_class == 0 || cfg.length == 0 {
        return bad(
            "chains",
            "needs at least 2 classes, 1 chain per class and chains of 1 node".into(),
        );
    }
    if cfg.features < cfg.classes {
        return bad(
            "features",
            format!(
                "{} features cannot hold a one-hot of {} classes",
                cfg.features, cfg.classes
            ),
        );
    }
    let nodes = cfg.classes * cfg.chains_per_class * cfg.length;
    if cfg.train + cfg.validation + cfg.test > nodes || cfg.train == 0 || cfg.test == 0 {
        return bad(
            "train",
            format!(
                "train {} + validation {} + test {} must be positive and fit {nodes} nodes",
                cfg.train, cfg.validation, cfg.test
            ),
        );
    }
    let mut features = vec![0f32; nodes * cfg.features];
    let mut labels = vec![0u32; nodes];
    let mut pairs = Vec::new();
    for c in 0..cfg.classes {
        for k in 0..cfg.chains_per_class {
            let head = (c * cfg.chains_per_class + k) * cfg.length;
            features[head * cfg.features + c] = 1.0;
            for i in 0..cfg.length {
                labels[head + i] = c as u32;
                if i + 1 < cfg.length {
                    pairs.push(((head + i) as u32, (head + i + 1) as u32));
                }
            }
        }
    }
    let mut order: Vec<u32> = (0..nodes as u32).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    for i in (1..nodes).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let take = |a: usize, b: usize| {
        let mut v = order[a..b].to_vec();
        v.sort_unstable();
        v
    };
    Ok(Graph {
        features,
        num_features: cfg.features,
        labels,
        classes: cfg.classes,
        edges: if cfg.directed {
            pairs.sort_unstable();
            pairs
        } else {
            symmetric_edges(pairs)
        },
        directed: cfg.directed,
        train: take(0, cfg.train),
        validation: take(cfg.train, cfg.train + cfg.validation),
        test: take(
            cfg.train + cfg.validation,
            cfg.train + cfg.validation + cfg.test,
        ),
    })
}

/// A seeded random graph for scale tests: `nodes` nodes, about `degree` edges per node
/// (nodes x degree / 2 uniform random pairs), standard normal features and uniform random
/// labels, a random split of 10% / 10% / 10%.
pub fn random(
    nodes: usize,
    degree: usize,
    features: usize,
    classes: usize,
    seed: u64,
) -> Result<Graph> {
    if nodes < 10 || classes < 2 || features == 0 {
        return Err(DataError::Config {
            field: "random",
            reason: format!("needs at least 10 nodes, 2 classes and 1 feature (got {nodes}, {classes}, {features})"),
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pairs: Vec<(u32, u32)> = (0..nodes * degree / 2)
        .map(|_| {
            (
                rng.random_range(0..nodes as u32),
                rng.random_range(0..nodes as u32),
            )
        })
        .collect();
    let f: Vec<f32> = (0..nodes * features)
        .map(|_| {
            let (u1, u2): (f32, f32) = (rng.random::<f32>().max(1e-30), rng.random());
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
        })
        .collect();
    let labels = (0..nodes)
        .map(|_| rng.random_range(0..classes as u32))
        .collect();
    let tenth = nodes / 10;
    Ok(Graph {
        features: f,
        num_features: features,
        labels,
        classes,
        edges: symmetric_edges(pairs),
        directed: false,
        train: (0..tenth as u32).collect(),
        validation: (tenth as u32..2 * tenth as u32).collect(),
        test: (2 * tenth as u32..3 * tenth as u32).collect(),
    })
}

/// Reads an edge list: one edge `u v` per line (whitespace, comma or tab separated; lines
/// starting with `#` or `%` and blank lines skipped), node indices from 0. Errors name the
/// file and the line.
pub fn read_edge_list(path: &Path) -> Result<Vec<(u32, u32)>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let mut edges = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with('%') {
            continue;
        }
        let mut it = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty());
        let mut node = || -> Result<u32> {
            let s = it
                .next()
                .ok_or_else(|| format_err(path, i, line, "expected two node indices"))?;
            s.parse()
                .map_err(|_| format_err(path, i, line, &format!("{s:?} is not a node index")))
        };
        edges.push((node()?, node()?));
    }
    Ok(edges)
}

fn format_err(path: &Path, i: usize, line: &str, what: &str) -> DataError {
    DataError::Format {
        path: path.to_path_buf(),
        problem: format!("line {}: {what} (in {line:?})", i + 1),
    }
}

/// One value per line of a node file (labels or node indices).
fn read_column(path: &Path) -> Result<Vec<u32>> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim().starts_with('#'))
        .map(|(i, l)| {
            l.trim()
                .parse()
                .map_err(|_| format_err(path, i, l, "not a non-negative integer"))
        })
        .collect()
}

/// A graph folder: `edges.txt` (an edge list, [`read_edge_list`]), `labels.txt` (one class
/// index per node, the node count), `train.txt`, `validation.txt`, `test.txt` (node indices)
/// and optionally `features.txt` (one row of numbers per node; without it every node has the
/// single feature 1). With `directed`, each line `u v` of the edge list is an edge from u to
/// v; without, an undirected edge. Splits that share a node are refused.
pub fn load_folder(dir: &Path, directed: bool) -> Result<Graph> {
    let labels = read_column(&dir.join("labels.txt"))?;
    let nodes = labels.len();
    if nodes == 0 {
        return Err(DataError::Format {
            path: dir.join("labels.txt"),
            problem: "no nodes".into(),
        });
    }
    let classes = *labels.iter().max().unwrap_or(&0) as usize + 1;
    if classes > nodes {
        return Err(DataError::Format {
            path: dir.join("labels.txt"),
            problem: format!(
                "label {} implies {classes} classes for {nodes} nodes (labels are 0, 1, ... up to the class count)",
                classes - 1
            ),
        });
    }
    let edges_path = dir.join("edges.txt");
    let raw = read_edge_list(&edges_path)?;
    if let Some(&(u, v)) = raw
        .iter()
        .find(|&&(u, v)| u as usize >= nodes || v as usize >= nodes)
    {
        return Err(DataError::Format {
            path: edges_path,
            problem: format!("edge ({u}, {v}) names a node outside the {nodes} of labels.txt"),
        });
    }
    let fpath = dir.join("features.txt");
    let (features, num_features) = if fpath.exists() {
        let text = std::fs::read_to_string(&fpath).map_err(|e| DataError::io(&fpath, e))?;
        let rows: Vec<Vec<f32>> = text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
            .map(|(i, l)| {
                l.split(|c: char| c.is_whitespace() || c == ',')
                    .filter(|s| !s.is_empty())
                    .map(|s| match s.parse::<f32>() {
                        Ok(v) if v.is_finite() => Ok(v),
                        Ok(_) => Err(format_err(
                            &fpath,
                            i,
                            l,
                            &format!("{s:?} is not a finite number"),
                        )),
                        Err(_) => Err(format_err(&fpath, i, l, &format!("{s:?} is not a number"))),
                    })
                    .collect()
            })
            .collect::<Result<_>>()?;
        let f = rows.first().map_or(0, |r| r.len());
        if rows.len() != nodes || f == 0 || rows.iter().any(|r| r.len() != f) {
            return Err(DataError::Format {
                path: fpath,
                problem: format!("expected {nodes} rows of the same positive length"),
            });
        }
        (rows.concat(), f)
    } else {
        (vec![1.0; nodes], 1)
    };
    let split = |name: &str| -> Result<Vec<u32>> {
        let p = dir.join(name);
        let mut v = read_column(&p)?;
        if let Some(&i) = v.iter().find(|&&i| i as usize >= nodes) {
            return Err(DataError::Format {
                path: p,
                problem: format!("node {i} is outside the {nodes} nodes"),
            });
        }
        v.sort_unstable();
        v.dedup();
        Ok(v)
    };
    let (train, validation, test) = (
        split("train.txt")?,
        split("validation.txt")?,
        split("test.txt")?,
    );
    // Overlapping splits would score a node the model trained on: refused, naming it.
    for (a, an, b, bn) in [
        (&train, "train.txt", &validation, "validation.txt"),
        (&train, "train.txt", &test, "test.txt"),
        (&validation, "validation.txt", &test, "test.txt"),
    ] {
        if let Some(node) = a.iter().find(|i| b.binary_search(i).is_ok()) {
            return Err(DataError::Format {
                path: dir.join(bn),
                problem: format!("node {node} is also in {an}: the splits must not overlap"),
            });
        }
    }
    Ok(Graph {
        features,
        num_features,
        labels,
        classes,
        edges: if directed {
            let mut e: Vec<_> = raw.into_iter().filter(|(u, v)| u != v).collect();
            e.sort_unstable();
            e.dedup();
            e
        } else {
            symmetric_edges(raw)
        },
        directed,
        train,
        validation,
        test,
    })
}
