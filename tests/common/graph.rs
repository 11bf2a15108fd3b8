//! Graph fixtures shared by the graph tests: random graphs, W from each time domain's
//! parameterization.

use std::sync::Arc;

use contractive_deq::graph::{Adjacency, Normalization};
use contractive_deq::parameterization::{
    discrete_synaptic, graph_synaptic, DiscreteFreeVariables, GraphFreeVariables, ParamConfig,
    Synaptic, TimeDomain,
};
use rand::Rng;

use super::{randn, rng};

/// A random undirected graph: `nodes` nodes, each pair an edge with probability `density`.
pub fn random_edges(seed: u64, nodes: usize, density: f64) -> Vec<(u32, u32)> {
    let mut r = rng(seed);
    let mut e = Vec::new();
    for i in 0..nodes {
        for j in i + 1..nodes {
            if r.random::<f64>() < density {
                e.push((i as u32, j as u32));
            }
        }
    }
    e
}

/// A random directed graph: each ordered pair (i, j), i != j, an edge with probability
/// `density`.
pub fn random_directed_edges(seed: u64, nodes: usize, density: f64) -> Vec<(u32, u32)> {
    let mut r = rng(seed);
    let mut e = Vec::new();
    for i in 0..nodes {
        for j in 0..nodes {
            if i != j && r.random::<f64>() < density {
                e.push((i as u32, j as u32));
            }
        }
    }
    e
}

/// The normalized adjacency of a random graph (directed or undirected) of `nodes` nodes.
pub fn random_adjacency(
    seed: u64,
    nodes: usize,
    density: f64,
    directed: bool,
    norm: Normalization,
) -> Arc<Adjacency> {
    Arc::new(if directed {
        Adjacency::from_directed_edges(nodes, &random_directed_edges(seed, nodes, density), norm)
            .unwrap()
    } else {
        Adjacency::from_edges(nodes, &random_edges(seed, nodes, density), norm).unwrap()
    })
}

/// A discrete-time W [1, m, m] of free variables of scale `scale`, at rate `rho`.
pub fn discrete_w(seed: u64, m: usize, rho: f64, scale: f64) -> Synaptic {
    let mut r = rng(seed);
    let free = DiscreteFreeVariables {
        d: randn(&mut r, &[1, m], 0.5),
        k: randn(&mut r, &[1, m, m], scale),
        l: randn(&mut r, &[1, m, m], scale),
    };
    discrete_synaptic(
        &free,
        &ParamConfig {
            time: TimeDomain::Discrete,
            rho,
            ..Default::default()
        },
    )
    .unwrap()
}

/// A continuous-time graph W [1, m, m] at rate `c`.
pub fn continuous_w(seed: u64, m: usize, c: f64, scale: f64) -> Synaptic {
    let mut r = rng(seed);
    let free = GraphFreeVariables {
        d: randn(&mut r, &[1, m], 0.5),
        z: randn(&mut r, &[1, m, m], scale),
        y: randn(&mut r, &[1, m, m], scale),
        k: randn(&mut r, &[1, m, m], scale),
    };
    graph_synaptic(
        &free,
        &ParamConfig {
            c,
            ..Default::default()
        },
    )
    .unwrap()
}

/// The discrete-time configuration at rho = 0.8.
pub fn discrete_param() -> ParamConfig {
    ParamConfig {
        time: TimeDomain::Discrete,
        rho: 0.8,
        ..Default::default()
    }
}
