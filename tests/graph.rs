//! The graph layer's numerics against independent references, on undirected and directed
//! graphs: the sparse products A H and A^T H against dense ones (CPU kernel and tensor ops),
//! the proven spectrum interval against the eigenvalues and the proven norm bound against the
//! singular values, the certified graph iteration against a dense solve of the vectorized
//! FRNN (A^T (x) W) at 1e-12, its gradient against central differences (f64), and the
//! layer's refusal of an adjacency its certificate does not cover.

mod common;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor, Var};
use common::graph::{
    continuous_w, discrete_param, discrete_w, random_directed_edges, random_edges,
};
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

fn dense_transpose(a: &[f64], n: usize) -> Vec<f64> {
    (0..n * n).map(|t| a[(t % n) * n + t / n]).collect()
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
            let (lo, hi) = adj.spectrum_bounds().unwrap();
            let norm_bound = adj.norm_bound();
            assert!(norm_bound <= 1.0 + 1e-12, "{norm:?}: ||A|| <= {norm_bound}");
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
            // The top eigenvalue of both normalizations is 1 (degree-weighted vector), so
            // the norm bound 1 is tight.
            assert!((eig.iter().cloned().fold(f64::MIN, f64::max) - 1.0).abs() < 1e-10);
            assert!(norm_bound >= 1.0 - 1e-12);
        }
    }
}

#[test]
fn directed_graphs_have_a_proven_norm_bound_and_their_transpose_products_match() {
    for (seed, nodes, density) in [(11, 9, 0.3), (12, 40, 0.08), (13, 300, 0.01)] {
        let edges = random_directed_edges(seed, nodes, density);
        let adj =
            Arc::new(Adjacency::from_directed_edges(nodes, &edges, Normalization::Gcn).unwrap());
        assert!(!adj.is_symmetric() && adj.spectrum_bounds().is_none());
        let a = adj.to_dense();
        // Messages flow along the edges: a_vu != 0 for the edge (u, v).
        let (u, v) = edges[0];
        assert!(a[v as usize * nodes + u as usize] > 0.0);
        assert!(edges.contains(&(v, u)) || a[u as usize * nodes + v as usize] == 0.0);
        // The Schur-test bound is an upper bound on the largest singular value, and <= 1.
        let sigma = faer::MatRef::from_row_major_slice(&a, nodes, nodes)
            .singular_values()
            .unwrap()[0];
        let bound = adj.norm_bound();
        assert!(
            sigma <= bound + 1e-12 && bound <= 1.0 + 1e-12,
            "sigma {sigma}, bound {bound}"
        );
        assert!(sigma > 0.5, "a degenerate test graph: sigma {sigma}");
        let m = 4;
        let h = randn(&mut rng(seed + 10), &[nodes, m], 1.0);
        let hv: Vec<f64> = h.flatten_all().unwrap().to_vec1().unwrap();
        let want =
            Tensor::from_vec(dense_matmul(&a, nodes, &hv, m), (nodes, m), &Device::Cpu).unwrap();
        let want_t = Tensor::from_vec(
            dense_matmul(&dense_transpose(&a, nodes), nodes, &hv, m),
            (nodes, m),
            &Device::Cpu,
        )
        .unwrap();
        assert!(
            max_abs_diff(&want, &want_t) > 1e-3,
            "A H = A^T H: not a directed test"
        );
        for backend in [Backend::Auto, Backend::TensorOps] {
            assert!(max_abs_diff(&adj.apply(&h, backend).unwrap(), &want) < 1e-12);
            assert!(max_abs_diff(&adj.apply_transpose(&h, backend).unwrap(), &want_t) < 1e-12);
            // The backward of A H is A^T times the gradient (d/dH sum(G . A H) = A^T G).
            let hv = Var::from_tensor(&h).unwrap();
            let g = randn(&mut rng(seed + 20), &[nodes, m], 1.0);
            let loss = (adj.apply(hv.as_tensor(), backend).unwrap() * &g)
                .unwrap()
                .sum_all()
                .unwrap();
            let grad = loss
                .backward()
                .unwrap()
                .get(hv.as_tensor())
                .unwrap()
                .clone();
            let gv: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
            let want_grad = Tensor::from_vec(
                dense_matmul(&dense_transpose(&a, nodes), nodes, &gv, m),
                (nodes, m),
                &Device::Cpu,
            )
            .unwrap();
            assert!(
                max_abs_diff(&grad, &want_grad) < 1e-12,
                "{backend:?} backward"
            );
        }
    }
    // Edges in both directions make the same matrix as the undirected graph.
    let und = random_edges(14, 12, 0.3);
    let both: Vec<(u32, u32)> = und.iter().flat_map(|&(u, v)| [(u, v), (v, u)]).collect();
    let d = Adjacency::from_directed_edges(12, &both, Normalization::Gcn).unwrap();
    assert!(d.is_symmetric());
    assert_eq!(
        d.to_dense(),
        Adjacency::from_edges(12, &und, Normalization::Gcn)
            .unwrap()
            .to_dense()
    );
    // The shifted normalization is for undirected graphs.
    let e = Adjacency::from_directed_edges(3, &[(0, 1)], Normalization::Shifted).unwrap_err();
    assert!(e.to_string().contains("undirected"), "{e}");
}

#[test]
fn bad_edges_are_named() {
    let e = Adjacency::from_edges(3, &[(0, 1), (2, 3)], Normalization::Gcn).unwrap_err();
    assert!(e.to_string().contains("edge (2, 3)"), "{e}");
    assert!(Adjacency::from_edges(0, &[], Normalization::Gcn).is_err());
}

/// The vectorized problem, node states stacked: x = relu((A (x) W) x + vec(F^T)), block
/// (i, j) = a_ij W since (A H W^T)_i = sum_j a_ij W H_j (the paper's A^T (x) W with its A
/// the transpose of ours: X = H^T, X A_paper = (A H)^T).
fn kron_problem(a: &[f64], nodes: usize, w: &[f64], m: usize, f: &Tensor) -> Equilibrium {
    let d = nodes * m;
    let mut wk = vec![0.0; d * d];
    for bi in 0..nodes {
        for bj in 0..nodes {
            let aij = a[bi * nodes + bj];
            for i in 0..m {
                for j in 0..m {
                    wk[(bi * m + i) * d + bj * m + j] = aij * w[i * m + j];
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
        // Case 1: the same on a directed graph (built below).
        (
            discrete_w(10, m, 0.95, 1.5),
            ParamConfig {
                time: TimeDomain::Discrete,
                rho: 0.95,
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
        let adj = Arc::new(if case == 1 {
            Adjacency::from_directed_edges(nodes, &random_directed_edges(20, nodes, 0.2), norm)
                .unwrap()
        } else {
            Adjacency::from_edges(nodes, &random_edges(20 + case as u64, nodes, 0.3), norm).unwrap()
        });
        assert_eq!(adj.is_symmetric(), case != 1);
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
        tol: 1e-11,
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
    directed: bool,
    matrices: usize,
    adjoint_bias: f64,
) -> f64 {
    let (nodes, m) = (10, 3);
    let adj = Arc::new(if directed {
        Adjacency::from_directed_edges(nodes, &random_directed_edges(40 + case, nodes, 0.25), norm)
            .unwrap()
    } else {
        Adjacency::from_edges(nodes, &random_edges(40 + case, nodes, 0.35), norm).unwrap()
    });
    assert_eq!(adj.is_symmetric(), !directed);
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

#[test]
fn graph_gradients_match_finite_differences_in_both_time_domains_and_on_directed_graphs() {
    let err = graph_gradient_error(0, &discrete_param(), Normalization::Gcn, false, 2, 1.0);
    assert!(err < 1e-5, "discrete: relative error {err}");
    // A directed graph: the adjoint runs on A^T (with A in its place this fails).
    let err = graph_gradient_error(2, &discrete_param(), Normalization::Gcn, true, 2, 1.0);
    assert!(err < 1e-5, "discrete, directed: relative error {err}");
    let cts = ParamConfig {
        c: 0.3,
        ..Default::default()
    };
    let err = graph_gradient_error(1, &cts, Normalization::Shifted, false, 3, 1.0);
    assert!(err < 1e-5, "continuous: relative error {err}");
}

#[test]
fn a_wrong_adjoint_fails_the_finite_difference_check() {
    // The check is not vacuous: the gradient of a loss whose adjoint was solved at another
    // bias is off by far more than the tolerance.
    let err = graph_gradient_error(0, &discrete_param(), Normalization::Gcn, false, 2, 0.5);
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
    let e = deq.forward_from(&gcn, &f, None).unwrap_err();
    assert!(e.to_string().contains("shifted"), "{e}");
    let shifted = Arc::new(Adjacency::from_edges(8, &edges, Normalization::Shifted).unwrap());
    let out = deq.forward_from(&shifted, &f, None).unwrap();
    assert_eq!(out.stats.converged_fraction(), 1.0);
    // A directed graph has no real spectrum to prove: continuous time refuses it, discrete
    // time (which needs only ||A||_2 <= 1) takes it.
    let directed = Arc::new(
        Adjacency::from_directed_edges(8, &random_directed_edges(72, 8, 0.3), Normalization::Gcn)
            .unwrap(),
    );
    let e = deq.forward_from(&directed, &f, None).unwrap_err();
    assert!(e.to_string().contains("not symmetric"), "{e}");
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let discrete = GraphContractiveDeq::new(
        GraphDeqConfig {
            m: 3,
            param: discrete_param(),
            ..Default::default()
        },
        vb,
    )
    .unwrap();
    let out = discrete.forward_from(&directed, &f, None).unwrap();
    assert_eq!(out.stats.converged_fraction(), 1.0);
}

#[test]
fn a_zero_init_scale_starts_w_at_zero() {
    // K = L = 0 is the point where the discrete-time parameterization gives W = 0.
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let cfg = GraphDeqConfig {
        m: 4,
        param: discrete_param(),
        init_scale: 0.0,
        ..Default::default()
    };
    let w = GraphContractiveDeq::new(cfg, vb)
        .unwrap()
        .synaptic()
        .unwrap()
        .w;
    assert_eq!(
        w.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap(),
        0.0
    );
}

#[test]
fn the_graph_solves_residual_is_the_relative_residual_at_the_returned_state() {
    // SolveStats::residual holds ||Psi(A H W^T + F) - H||_F / ||Psi(A H W^T + F)||_F at the
    // returned H (it held the last step's ratio in the certificate's norm).
    let nodes = 30;
    let adj = Arc::new(
        Adjacency::from_edges(nodes, &random_edges(90, nodes, 0.2), Normalization::Gcn).unwrap(),
    );
    let mut r = rng(91);
    let free = DiscreteFreeVariables {
        d: randn(&mut r, &[1, 4], 0.5),
        k: randn(&mut r, &[1, 4, 4], 1.0),
        l: randn(&mut r, &[1, 4, 4], 1.0),
    };
    let syn = discrete_synaptic(&free, &ParamConfig::discrete(0.9)).unwrap();
    let problem = GraphEquilibrium::new(
        adj,
        syn.w.get(0).unwrap(),
        randn(&mut r, &[nodes, 4], 1.0),
        Activation::Relu,
        contraction(&syn, &ParamConfig::discrete(0.9)).unwrap(),
    )
    .unwrap();
    for tol in [1e-3, 1e-8] {
        let cfg = GraphSolverConfig {
            tol,
            max_iter: 1000,
        };
        let (h, stats) = solve(&problem, &cfg, None).unwrap();
        let fh = problem.map(&h).unwrap();
        let norm = |t: &Tensor| {
            t.sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
                .sqrt()
        };
        let want = norm(&(&fh - &h).unwrap()) / norm(&fh);
        let got = stats.residual[0];
        assert!(
            (got - want).abs() <= 1e-9 * want.max(1e-300) + 1e-15,
            "tol {tol}: residual {got}, measured {want}"
        );
        assert!(want > 0.0 && want < 10.0 * tol, "tol {tol}: {want}");
    }
}

#[test]
fn an_empty_state_is_refused() {
    // m = 0 has no iteration to run (and no block to split the nodes into): an error.
    let adj = Arc::new(Adjacency::from_edges(3, &[(0, 1)], Normalization::Gcn).unwrap());
    let syn = discrete_w(1, 2, 0.8, 1.0);
    let e = GraphEquilibrium::new(
        adj,
        Tensor::zeros((0, 0), DType::F64, &Device::Cpu).unwrap(),
        Tensor::zeros((3, 0), DType::F64, &Device::Cpu).unwrap(),
        Activation::Relu,
        contraction(&syn, &discrete_param()).unwrap(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("m >= 1"), "{e}");
}
