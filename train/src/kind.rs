//! Whether a config or checkpoint is an image run or a graph run: decided here, from the
//! file, for every command (a run is a graph one when its `data.dataset` is a graph source).

use std::path::Path;

use anyhow::Result;

/// The two kinds of run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunKind {
    /// An image classifier trained on mini-batches (MNIST, CIFAR-10, image folders).
    Image,
    /// A node classifier trained on its whole graph (Planetoid, chains, random graphs).
    Graph,
}

impl RunKind {
    /// The kind of the config file at `path` (an error when it cannot be read).
    pub fn of_config(path: &Path) -> Result<Self> {
        Ok(Self::graph_if(crate::graph::config::is_graph_config(path)?))
    }

    /// The kind of the checkpoint (or run folder) at `path`: `Image` where it holds no
    /// readable config, whose loader then names what is missing.
    pub fn of_checkpoint(path: &Path) -> Self {
        Self::graph_if(crate::graph::is_graph_checkpoint(path))
    }

    /// The kind of a command's inputs: its config when it names one, else its checkpoint,
    /// else `Image` (the command then says what it needs).
    pub fn of(config: Option<&Path>, checkpoint: Option<&Path>) -> Result<Self> {
        match (config, checkpoint) {
            (Some(c), _) => Self::of_config(c),
            (None, Some(ck)) => Ok(Self::of_checkpoint(ck)),
            (None, None) => Ok(RunKind::Image),
        }
    }

    fn graph_if(graph: bool) -> Self {
        if graph {
            RunKind::Graph
        } else {
            RunKind::Image
        }
    }
}
