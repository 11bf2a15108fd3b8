//! The graph layer's numerics against independent references: the sparse product against a
//! dense one (CPU kernel and tensor ops), the proven spectrum interval against the
//! eigenvalues, the certified graph iteration against a dense solve of the vectorized FRNN
//! (A^T (x) W) at 1e-12, its gradient against central differences (f64), and the layer's
//! refusal of an adjacency its certificate does not cover.

mod common;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor, Var};
use common::{check_gradient, max_abs_diff, randn, rng};
use contractive_deq::graph::{
    solve, Adjacency, GraphEquilibrium, GraphImplicitGrad, GraphSolverConfig, Normalization,
};
use contractive_deq::layers::deq::contraction;
use contractive_deq::layers::graph::{GraphContractiveDeq, GraphDeqConfig};
use contractive_deq::parameterization::{
    discrete_synaptic, graph_synaptic, DiscreteFreeVariables, GraphFreeVariables, ParamConfig,
    Synaptic, TimeDomain,
};
use contractive_deq::solver::{Equilibrium, SolverConfig, SolverKind};
use contractive_deq::{Activation, Backend};
use rand::Rng;

/// A random undirected graph: `nodes` nodes, each pair an edge with probability `density`.
fn random_edges(seed: u64, nodes: usize, density: f64) -> Vec<(u32, u32)> {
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

fn dense_matmul(a: &[f64], n: usize, h: &[f64], m: usize) -> Vec<f64> {
    let mut out = vec![0.0; n * m];
    for i in 0..n {
        for k in 0..n {
            for j in 0..m {
                out[i * m + j] += a[i * n + k] * h[k * m + j];
            }
        }
    }
    out
}

#[test]
fn the_sparse_product_matches_a_dense_one_on_both_paths_and_dtypes() {
    for (seed, nodes, density, norm) in [
        (1, 7, 0.4, Normalization::Gcn),
        (2, 300, 0.02, Normalization::Shifted),
        (3, 1100, 0.004, Normalization::Gcn),
    ] {
        let adj = Arc::new(
            Adjacency::from_edges(nodes, &random_edges(seed, nodes, density), norm).unwrap(),
        );
        assert!(adj.is_symmetric());
        let m = 5;
        let h = randn(&mut rng(seed + 10), &[nodes, m], 1.0);
        let want = dense_matmul(
            &adj.to_dense(),
            nodes,
            &h.flatten_all().unwrap().to_vec1().unwrap(),
            m,
        );
        let want = Tensor::from_vec(want, (nodes, m), &Device::Cpu).unwrap();
        for backend in [Backend::Auto, Backend::TensorOps] {
            let got = adj.apply(&h, backend).unwrap();
            assert!(max_abs_diff(&got, &want) < 1e-12, "{backend:?} f64");
            let got32 = adj
                .apply(&h.to_dtype(DType::F32).unwrap(), backend)
                .unwrap();
            assert!(max_abs_diff(&got32, &want) < 1e-5, "{backend:?} f32");
        }
    }
}

#[test]
fn the_proven_spectrum_interval_holds_the_eigenvalues_and_is_the_normalizations() {
    for (seed, nodes, density) in [(4, 9, 0.3), (5, 40, 0.1), (6, 60, 0.5)] {
        let edges = random_edges(seed, nodes, density);
        for (norm, lo_want, hi_want) in [
            (Normalization::Gcn, -1.0, 1.0),
            (Normalization::Shifted, 0.0, 1.0),
        ] {
            let adj = Adjacency::from_edges(nodes, &edges, norm).unwrap();
            let (lo, hi) = adj.spectrum_bounds();
            assert!(
                lo >= lo_want - 1e-12 && hi <= hi_want + 1e-12,
                "{norm:?}: [{lo}, {hi}]"
            );
            let a = adj.to_dense();
            let eig = faer::MatRef::from_row_major_slice(&a, nodes, nodes)
                .self_adjoint_eigenvalues(faer::Side::Lower)
                .unwrap();
            for &e in &eig {
                assert!(
                    e >= lo - 1e-12 && e <= hi + 1e-12,
                    "{norm:?}: eigenvalue {e} outside [{lo}, {hi}]"
                );
            }
            // The top eigenvalue of both normalizations is 1 (degree-weighted vector).
            assert!((eig.iter().cloned().fold(f64::MIN, f64::max) - 1.0).abs() < 1e-10);
        }
    }
}

#[test]
fn bad_edges_are_named() {
    let e = Adjacency::from_edges(3, &[(0, 1), (2, 3)], Normalization::Gcn).unwrap_err();
    assert!(e.to_string().contains("edge (2, 3)"), "{e}");
    assert!(Adjacency::from_edges(0, &[], Normalization::Gcn).is_err());
}

fn discrete_w(seed: u64, m: usize, rho: f64, scale: f64) -> Synaptic {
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

fn continuous_w(seed: u64, m: usize, c: f64, scale: f64) -> Synaptic {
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

/// The vectorized problem: x = relu((A^T (x) W) x + vec(F^T)), node states stacked.
fn kron_problem(a: &[f64], nodes: usize, w: &[f64], m: usize, f: &Tensor) -> Equilibrium {
    let d = nodes * m;
    let mut wk = vec![0.0; d * d];
    for bi in 0..nodes {
        for bj in 0..nodes {
            let at = a[bj * nodes + bi];
            for i in 0..m {
                for j in 0..m {
                    wk[(bi * m + i) * d + bj * m + j] = at * w[i * m + j];
                }
            }
        }
    }
    Equilibrium::new(
        Tensor::from_vec(wk, (1, d, d), &Device::Cpu).unwrap(),
        f.reshape((1, d)).unwrap(),
        Activation::Relu,
    )
    .unwrap()
}

/// H* [nodes, m] of the vectorized problem, by Anderson to 1e-13 on the dense A^T (x) W.
fn dense_reference(adj: &Adjacency, w: &Tensor, f: &Tensor) -> Tensor {
    let (nodes, m) = f.dims2().unwrap();
    let w: Vec<f64> = w.flatten_all().unwrap().to_vec1().unwrap();
    let (x, stats) = contractive_deq::solver::solve(
        &kron_problem(&adj.to_dense(), nodes, &w, m, f),
        &SolverConfig {
            method: SolverKind::Anderson,
            tol: 1e-13,
            max_iter: 500,
            stall_patience: 0,
            ..Default::default()
        },
        None,
    )
    .unwrap();
    assert_eq!(stats.converged_fraction(), 1.0);
    x.reshape((nodes, m)).unwrap()
}

#[test]
fn the_certified_graph_iteration_meets_its_bounds_against_a_dense_solve() {
    let (nodes, m) = (12, 4);
    let cases: Vec<(Synaptic, ParamConfig, Normalization)> = vec![
        (
            discrete_w(7, m, 0.9, 1.5),
            ParamConfig {
                time: TimeDomain::Discrete,
                rho: 0.9,
                ..Default::default()
            },
            Normalization::Gcn,
        ),
        (
            discrete_w(8, m, 0.5, 3.0),
            ParamConfig {
                time: TimeDomain::Discrete,
                rho: 0.5,
                ..Default::default()
            },
            Normalization::Shifted,
        ),
        (
            continuous_w(9, m, 0.2, 1.0),
            ParamConfig {
                c: 0.2,
                ..Default::default()
            },
            Normalization::Shifted,
        ),
    ];
    for (case, (syn, param, norm)) in cases.into_iter().enumerate() {
        let adj = Arc::new(
            Adjacency::from_edges(nodes, &random_edges(20 + case as u64, nodes, 0.3), norm)
                .unwrap(),
        );
        let f = randn(&mut rng(30 + case as u64), &[nodes, m], 1.0);
        let w = syn.w.get(0).unwrap();
        let cfg = GraphSolverConfig {
            tol: 1e-6,
            max_iter: 2000,
        };
        for backend in [Backend::Auto, Backend::TensorOps] {
            let problem = GraphEquilibrium::new(
                adj.clone(),
                w.clone(),
                f.clone(),
                Activation::Relu,
                contraction(&syn, &param).unwrap(),
            )
            .unwrap()
            .with_backend(backend);
            let (h, stats) = solve(&problem, &cfg, None).unwrap();
            assert_eq!(stats.converged_fraction(), 1.0, "case {case}");
            assert!(
                stats.steps[0] as f64 <= stats.apriori_steps[0],
                "case {case}: {stats:?}"
            );
            let xstar = dense_reference(&adj, &w, &f);
            // ||H - H*||_{I (x) P} <= bound * ||H||_{I (x) P}.
            let err = problem.norm(&(&h - &xstar).unwrap()).unwrap();
            let size = problem.norm(&h).unwrap();
            assert!(
                err <= stats.error_bound[0] * size * (1.0 + 1e-6) + 1e-12,
                "case {case}: {err} > {} * {size}",
                stats.error_bound[0]
            );
            assert!(stats.error_bound[0] <= 1e-6);
        }
    }
}

#[test]
fn a_false_factor_is_caught_by_the_dense_reference() {
    // The same check with a factor the certificate does not give (rho 0.9 claimed as 0.05)
    // stops early with a bound that the true error exceeds: the check can fail.
    let (nodes, m) = (12, 4);
    let syn = discrete_w(7, m, 0.9, 1.5);
    let adj = Arc::new(
        Adjacency::from_edges(nodes, &random_edges(20, nodes, 0.3), Normalization::Gcn).unwrap(),
    );
    let f = randn(&mut rng(30), &[nodes, m], 1.0);
    let w = syn.w.get(0).unwrap();
    let false_cert = contractive_deq::solver::Contraction::discrete(&syn, 0.05).unwrap();
    let problem = GraphEquilibrium::new(
        adj.clone(),
        w.clone(),
        f.clone(),
        Activation::Relu,
        false_cert,
    )
    .unwrap();
    let (h, stats) = solve(
        &problem,
        &GraphSolverConfig {
            tol: 1e-6,
            max_iter: 2000,
        },
        None,
    )
    .unwrap();
    let x = dense_reference(&adj, &w, &f);
    let err = problem.norm(&(&h - &x).unwrap()).unwrap();
    assert!(
        err > stats.error_bound[0] * problem.norm(&h).unwrap(),
        "a false factor went unnoticed"
    );
}

/// sum(G . H*) + 0.5 sum(H*^2) through the implicit op, for free variables `ts`
/// (d, k, l for discrete; d, z, y, k for continuous) and the bias as the last tensor. The
/// adjoint is solved at the equilibrium's own problem, or, with `adjoint_bias` != 1, at the
/// bias scaled by it (a wrong adjoint, which the check must catch).
fn graph_loss(
    ts: &[Tensor],
    adj: &Arc<Adjacency>,
    param: &ParamConfig,
    g: &Tensor,
    adjoint_bias: f64,
) -> Tensor {
    let syn = match param.time {
        TimeDomain::Discrete => discrete_synaptic(
            &DiscreteFreeVariables {
                d: ts[0].clone(),
                k: ts[1].clone(),
                l: ts[2].clone(),
            },
            param,
        ),
        TimeDomain::Continuous | TimeDomain::Unconstrained => graph_synaptic(
            &GraphFreeVariables {
                d: ts[0].clone(),
                z: ts[1].clone(),
                y: ts[2].clone(),
                k: ts[3].clone(),
            },
            param,
        ),
    }
    .unwrap();
    let bias = ts.last().unwrap();
    let w = syn.w.get(0).unwrap();
    let tight = GraphSolverConfig {
        tol: 1e-13,
        max_iter: 20_000,
    };
    let problem_at = |b: Tensor| {
        GraphEquilibrium::new(
            adj.clone(),
            w.detach(),
            b,
            Activation::Relu,
            contraction(&syn, param).unwrap(),
        )
        .unwrap()
    };
    let (hstar, stats) = solve(&problem_at(bias.detach()), &tight, None).unwrap();
    assert_eq!(stats.converged_fraction(), 1.0);
    let adjoint = problem_at((bias.detach() * adjoint_bias).unwrap());
    let h = GraphImplicitGrad::new(adjoint, tight)
        .attach(&w, bias, &hstar)
        .unwrap();
    ((&h * g).unwrap().sum_all().unwrap() + (h.sqr().unwrap().sum_all().unwrap() * 0.5).unwrap())
        .unwrap()
}

/// The relative error of the graph gradient against central differences, on a random
/// graph of 10 nodes with m = 3 (`matrices` free matrices: 2 discrete, 3 continuous).
fn graph_gradient_error(
    case: u64,
    param: &ParamConfig,
    norm: Normalization,
    matrices: usize,
    adjoint_bias: f64,
) -> f64 {
    let (nodes, m) = (10, 3);
    let adj = Arc::new(
        Adjacency::from_edges(nodes, &random_edges(40 + case, nodes, 0.35), norm).unwrap(),
    );
    let mut r = rng(50 + case);
    let mut vars: Vec<Var> = vec![Var::from_tensor(&randn(&mut r, &[1, m], 0.3)).unwrap()];
    for _ in 0..matrices {
        vars.push(Var::from_tensor(&randn(&mut r, &[1, m, m], 0.8)).unwrap());
    }
    vars.push(Var::from_tensor(&(randn(&mut r, &[nodes, m], 1.0) + 0.3).unwrap()).unwrap());
    let g = randn(&mut r, &[nodes, m], 1.0);
    check_gradient(
        &vars,
        |ts| graph_loss(ts, &adj, param, &g, adjoint_bias),
        8,
        60 + case,
    )
}

fn discrete_param() -> ParamConfig {
    ParamConfig {
        time: TimeDomain::Discrete,
        rho: 0.8,
        ..Default::default()
    }
}

#[test]
fn graph_gradients_match_finite_differences_in_both_time_domains() {
    let err = graph_gradient_error(0, &discrete_param(), Normalization::Gcn, 2, 1.0);
    assert!(err < 1e-5, "discrete: relative error {err}");
    let cts = ParamConfig {
        c: 0.3,
        ..Default::default()
    };
    let err = graph_gradient_error(1, &cts, Normalization::Shifted, 3, 1.0);
    assert!(err < 1e-5, "continuous: relative error {err}");
}

#[test]
fn a_wrong_adjoint_fails_the_finite_difference_check() {
    // The check is not vacuous: the gradient of a loss whose adjoint was solved at another
    // bias is off by far more than the tolerance.
    let err = graph_gradient_error(0, &discrete_param(), Normalization::Gcn, 2, 0.5);
    assert!(err > 1e-3, "a wrong adjoint passed: {err}");
}

#[test]
fn the_layer_refuses_an_adjacency_its_certificate_does_not_cover() {
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let cfg = GraphDeqConfig {
        m: 3,
        param: ParamConfig {
            c: 0.1,
            ..Default::default()
        },
        ..Default::default()
    };
    let deq = GraphContractiveDeq::new(cfg, vb).unwrap();
    let edges = random_edges(70, 8, 0.5);
    let gcn = Arc::new(Adjacency::from_edges(8, &edges, Normalization::Gcn).unwrap());
    let f = randn(&mut rng(71), &[8, 3], 1.0);
    let e = deq.forward(&gcn, &f, None).unwrap_err();
    assert!(e.to_string().contains("shifted"), "{e}");
    let shifted = Arc::new(Adjacency::from_edges(8, &edges, Normalization::Shifted).unwrap());
    let out = deq.forward(&shifted, &f, None).unwrap();
    assert_eq!(out.stats.converged_fraction(), 1.0);
}
