//! The graph layer's CPU pass (`cpu::graph_step`: the certified iteration and the adjoint,
//! one pass over the nodes a step) against candle's tensor ops, on graphs past one parallel
//! task.

mod common;

use candle_core::DType;
use common::graph::{continuous_w, discrete_param, discrete_w, random_adjacency};
use common::{max_abs, max_abs_diff, randn, rng};
use contractive_deq::graph::{
    solve, GraphEquilibrium, GraphImplicitGrad, GraphSolverConfig, Normalization,
};
use contractive_deq::layers::deq::contraction;
use contractive_deq::parameterization::{ParamConfig, TimeDomain};
use contractive_deq::{Activation, Backend};

#[test]
fn the_fused_host_iteration_takes_the_tensor_ops_steps() {
    // The CPU path (one fused pass a step, `cpu::graph_step`) against candle's tensor ops on
    // graphs past one parallel task (256 nodes), undirected and directed, relu and tanh,
    // damped (continuous time) and undamped, m = 32 (the fixed-width loops) and m = 5, f64 and
    // f32: the same number of steps, the same states up to the order of the sums, proven bounds
    // below the tolerance on both.
    let nodes = 700;
    for (case, (m, time, act, directed)) in [
        (32, TimeDomain::Discrete, Activation::Relu, false),
        (32, TimeDomain::Continuous, Activation::Tanh, false),
        (5, TimeDomain::Discrete, Activation::Tanh, true),
        (5, TimeDomain::Continuous, Activation::Relu, false),
    ]
    .into_iter()
    .enumerate()
    {
        // Continuous time holds on undirected graphs with the shifted normalization.
        let (syn, param, norm) = match time {
            TimeDomain::Discrete => (
                discrete_w(40 + case as u64, m, 0.8, 1.0),
                discrete_param(),
                Normalization::Gcn,
            ),
            _ => (
                continuous_w(40 + case as u64, m, 0.5, 1.0),
                ParamConfig {
                    c: 0.5,
                    ..Default::default()
                },
                Normalization::Shifted,
            ),
        };
        let adj = random_adjacency(if directed { 50 } else { 51 }, nodes, 0.01, directed, norm);
        let f = randn(&mut rng(60 + case as u64), &[nodes, m], 1.0);
        for dtype in [DType::F64, DType::F32] {
            let tol = if dtype == DType::F64 { 1e-8 } else { 1e-4 };
            let cfg = GraphSolverConfig {
                tol,
                max_iter: 5000,
            };
            let solved: Vec<_> = [Backend::Auto, Backend::TensorOps]
                .into_iter()
                .map(|backend| {
                    let problem = GraphEquilibrium::new(
                        adj.clone(),
                        syn.w.get(0).unwrap().to_dtype(dtype).unwrap(),
                        f.to_dtype(dtype).unwrap(),
                        act,
                        contraction(&syn, &param).unwrap(),
                    )
                    .unwrap()
                    .with_backend(backend);
                    let (h, stats) = solve(&problem, &cfg, None).unwrap();
                    assert_eq!(
                        stats.converged_fraction(),
                        1.0,
                        "case {case} {backend:?} {dtype:?} {stats:?}"
                    );
                    assert!(stats.error_bound[0] <= tol, "case {case}: {stats:?}");
                    (h.to_dtype(DType::F64).unwrap(), stats)
                })
                .collect();
            let ((host, hs), (ops, os)) = (&solved[0], &solved[1]);
            assert!(
                hs.steps[0].abs_diff(os.steps[0]) <= 1,
                "case {case} {dtype:?}: {} against {} steps",
                hs.steps[0],
                os.steps[0]
            );
            let scale = max_abs(ops);
            let diff = max_abs_diff(host, ops);
            let limit = if dtype == DType::F64 { 1e-12 } else { 1e-4 } * scale;
            assert!(diff <= limit, "case {case} {dtype:?}: {diff} > {limit}");
        }
    }
}

#[test]
fn the_host_adjoint_takes_the_tensor_ops_steps() {
    // The certified adjoint U = G + A^T (J . U) W on host slices against the tensor ops, past
    // one parallel task, on a directed graph (A^T != A) and an undirected one.
    let (nodes, m) = (600, 32);
    for (case, directed) in [false, true].into_iter().enumerate() {
        let syn = discrete_w(70 + case as u64, m, 0.8, 1.0);
        let adj = random_adjacency(72 - case as u64, nodes, 0.01, directed, Normalization::Gcn);
        let f = randn(&mut rng(73 + case as u64), &[nodes, m], 1.0);
        let g = randn(&mut rng(74 + case as u64), &[nodes, m], 1.0);
        let cfg = GraphSolverConfig {
            tol: 1e-8,
            max_iter: 2000,
        };
        let solved: Vec<_> = [Backend::Auto, Backend::TensorOps]
            .into_iter()
            .map(|backend| {
                let problem = GraphEquilibrium::new(
                    adj.clone(),
                    syn.w.get(0).unwrap(),
                    f.clone(),
                    Activation::Tanh,
                    contraction(&syn, &discrete_param()).unwrap(),
                )
                .unwrap()
                .with_backend(backend);
                let (h, _) = solve(&problem, &cfg, None).unwrap();
                let (u, _, stats, _) = GraphImplicitGrad::new(problem, cfg)
                    .adjoint(&h, &g)
                    .unwrap();
                assert_eq!(stats.converged_fraction(), 1.0, "case {case} {backend:?}");
                assert!(stats.error_bound[0] <= cfg.tol, "case {case}: {stats:?}");
                (u, stats)
            })
            .collect();
        let ((host, hs), (ops, os)) = (&solved[0], &solved[1]);
        assert!(
            hs.steps[0].abs_diff(os.steps[0]) <= 1,
            "case {case}: {hs:?} {os:?}"
        );
        let scale = max_abs(ops);
        let diff = max_abs_diff(host, ops);
        assert!(diff <= 1e-10 * scale, "case {case}: {diff}");
    }
}
