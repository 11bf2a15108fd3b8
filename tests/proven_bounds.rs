//! The proven error bounds of the graph solve and of the certified adjoint (issue 29,
//! item 3): the f32 probe on graphs (A = I, W = w I, iterated in f32 at gamma 0.99
//! and 0.9), whose equilibrium is known exactly, and the certified adjoint of f32 models
//! against a dense f64 solve of (I - W^T J) u = g in the adjoint's norm ||r^-T u||.

mod common;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use common::{randn, rng};
use contractive_deq::graph::{self, Adjacency, GraphEquilibrium, GraphSolverConfig, Normalization};
use contractive_deq::implicit::{GradientMode, ImplicitGrad};
use contractive_deq::parameterization::{
    discrete_synaptic, DiscreteFreeVariables, ParamConfig, TimeDomain,
};
use contractive_deq::solver::{Contraction, SampleStatus, SolverConfig};
use contractive_deq::Activation;
use faer::linalg::solvers::Solve;
use faer::Mat;
use rand::{Rng, SeedableRng};

/// (graphs whose true error exceeded the reported bound, graphs reported converged).
fn graph_probe(gamma: f64, tol: f64, runs: usize) -> (usize, usize) {
    let dev = Device::Cpu;
    let (nodes, m) = (30usize, 4usize);
    // No edges: the GCN normalization leaves A = I, so each entry is its own problem
    // h = relu(w h + f), with h* = f / (1 - w) for f > 0 and 0 otherwise.
    let adj = Arc::new(Adjacency::from_edges(nodes, &[], Normalization::Gcn).unwrap());
    let w32 = (gamma - 1e-4) as f32;
    let w = Tensor::from_vec(
        (0..m * m)
            .map(|k| if k % (m + 1) == 0 { w32 } else { 0.0 })
            .collect::<Vec<f32>>(),
        (m, m),
        &dev,
    )
    .unwrap();
    let eye = Tensor::eye(m, DType::F32, &dev)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let mut r = rand::rngs::StdRng::seed_from_u64((gamma * 1e4) as u64);
    let (mut exceeded, mut converged) = (0, 0);
    for _ in 0..runs {
        let f: Vec<f32> = (0..nodes * m)
            .map(|_| r.random_range(-1.0f32..1.0))
            .collect();
        let problem = GraphEquilibrium::new(
            adj.clone(),
            w.clone(),
            Tensor::from_vec(f.clone(), (nodes, m), &dev).unwrap(),
            Activation::Relu,
            Contraction {
                metric: eye.clone(),
                step: vec![1.0],
                factor: vec![gamma],
            },
        )
        .unwrap();
        let cfg = GraphSolverConfig {
            tol,
            max_iter: 3_000,
        };
        let (h, st) = graph::solve(&problem, &cfg, None).unwrap();
        let h: Vec<f32> = h.flatten_all().unwrap().to_vec1().unwrap();
        let (mut err, mut size) = (0.0f64, 0.0f64);
        for (hi, fi) in h.iter().zip(&f) {
            let star = if *fi > 0.0 {
                *fi as f64 / (1.0 - w32 as f64)
            } else {
                0.0
            };
            err += (*hi as f64 - star).powi(2);
            size += (*hi as f64).powi(2);
        }
        let truth = (err / size).sqrt();
        if st.status[0] == SampleStatus::Converged {
            converged += 1;
            assert!(st.error_bound[0] <= tol);
        }
        if truth > st.error_bound[0] || st.error_bound[0].is_nan() {
            exceeded += 1;
        }
    }
    (exceeded, converged)
}

#[test]
fn the_graph_bound_holds_for_f32_iterates() {
    // Before the proof, a rounding fixed point (a step of exactly 0) was reported with a
    // bound of 0. Tolerances this close to f32's floor are rarely provable at gamma 0.99
    // (the rounding of one step, 1.5 u relative, over 1 - gamma is 9e-6): reported as such.
    for (gamma, tol, min_converged) in [(0.9, 1e-6, 100), (0.99, 1e-5, 1)] {
        let (exceeded, converged) = graph_probe(gamma, tol, 200);
        assert_eq!(
            exceeded, 0,
            "gamma {gamma}: {exceeded} of 200 graphs exceeded their bound"
        );
        assert!(
            converged >= min_converged,
            "gamma {gamma}: only {converged} of 200 converged"
        );
    }
}

#[test]
fn check_bound_agrees_with_the_exact_equilibrium() {
    // The reference `cdeq eval --verify` uses, on the probe: 0 exceeded, ratio below 1.
    let dev = Device::Cpu;
    let adj = Arc::new(
        Adjacency::from_edges(5, &[(0, 1), (1, 2), (2, 3), (3, 4)], Normalization::Gcn).unwrap(),
    );
    let cfg = ParamConfig {
        time: TimeDomain::Discrete,
        rho: 0.9,
        margin: 1e-3,
        ..Default::default()
    };
    let mut g = rng(5);
    let free = DiscreteFreeVariables {
        d: randn(&mut g, &[1, 3], 0.5),
        k: randn(&mut g, &[1, 3, 3], 1.0),
        l: randn(&mut g, &[1, 3, 3], 1.0),
    };
    let syn = discrete_synaptic(&free, &cfg).unwrap();
    let to32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
    let syn32 = contractive_deq::parameterization::Synaptic {
        w: to32(&syn.w),
        r: to32(&syn.r),
        q: to32(&syn.q),
    };
    let problem = GraphEquilibrium::new(
        adj,
        syn32.w.get(0).unwrap(),
        Tensor::randn(0f32, 1.0, (5, 3), &dev).unwrap(),
        Activation::Relu,
        Contraction::discrete(&syn32, 0.9).unwrap(),
    )
    .unwrap();
    let (h, st) = graph::solve(&problem, &GraphSolverConfig::default(), None).unwrap();
    let check = graph::check_bound(&problem, &h, st.error_bound[0], 1e-12).unwrap();
    assert_eq!(check.exceeded(), 0);
    assert!(check.worst_ratio() < 1.0 && check.true_error[0] > 0.0);
    assert!(check.max_reference_bound() <= 1e-11);
}

/// ||r^-T v|| in f64.
fn dual_norm(r: &Mat<f64>, v: &[f64]) -> f64 {
    let n = v.len();
    let y = r
        .transpose()
        .partial_piv_lu()
        .solve(Mat::from_fn(n, 1, |i, _| v[i]));
    (0..n).map(|i| y[(i, 0)] * y[(i, 0)]).sum::<f64>().sqrt()
}

#[test]
fn the_certified_adjoint_bound_holds_for_f32_models() {
    let (bs, n) = (256usize, 8usize);
    for (rho, tol) in [(0.9, 1e-6), (0.99, 1e-5)] {
        let cfg = ParamConfig {
            time: TimeDomain::Discrete,
            rho,
            ..Default::default()
        };
        let mut g = rng(21);
        let free = DiscreteFreeVariables {
            d: randn(&mut g, &[bs, n], 1.0),
            k: randn(&mut g, &[bs, n, n], 0.3),
            l: randn(&mut g, &[bs, n, n], 0.3),
        };
        let syn = discrete_synaptic(&free, &cfg).unwrap();
        let to32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        let syn = contractive_deq::parameterization::Synaptic {
            w: to32(&syn.w),
            r: to32(&syn.r),
            q: to32(&syn.q),
        };
        let b = to32(&randn(&mut g, &[bs, n], 1.0));
        let x = to32(&randn(&mut g, &[bs, n], 1.0));
        let grad = to32(&randn(&mut g, &[bs, n], 1.0));
        let adjoint = SolverConfig {
            tol,
            max_iter: 5000,
            ..Default::default()
        };
        let op = ImplicitGrad::new(Activation::Relu, GradientMode::ImplicitCertified, adjoint)
            .unwrap()
            .with_contraction(Contraction::discrete(&syn, rho).unwrap());
        let (u, j) = op.adjoint(&syn.w, &b, &x, &grad).unwrap();
        let stats = op.report().stats().expect("the certified adjoint reports");
        let host = |t: &Tensor| -> Vec<f64> {
            t.to_dtype(DType::F64)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let (w, j, gv, r, u) = (host(&syn.w), host(&j), host(&grad), host(&syn.r), host(&u));
        let mut converged = 0;
        for s in 0..bs {
            let ws = |i: usize, k: usize| w[s * n * n + i * n + k];
            // (I - W^T J) u = g in f64.
            let a = Mat::from_fn(n, n, |i, k| {
                (if i == k { 1.0 } else { 0.0 }) - ws(k, i) * j[s * n + k]
            });
            let exact = a
                .partial_piv_lu()
                .solve(Mat::from_fn(n, 1, |i, _| gv[s * n + i]));
            let rs = Mat::from_fn(n, n, |i, k| r[s * n * n + i * n + k]);
            let us = &u[s * n..(s + 1) * n];
            let d: Vec<f64> = (0..n).map(|i| us[i] - exact[(i, 0)]).collect();
            let truth = dual_norm(&rs, &d) / dual_norm(&rs, us);
            assert!(
                truth <= stats.error_bound[s],
                "rho {rho}, sample {s}: true {truth:e} above the reported {:e}",
                stats.error_bound[s]
            );
            if stats.status[s] == SampleStatus::Converged {
                converged += 1;
                assert!(stats.error_bound[s] <= tol);
            }
        }
        // Iterated in f64, only u's final rounding to f32 stands between it and tol.
        assert!(
            converged >= bs * 9 / 10,
            "rho {rho}: {converged} of {bs} reached {tol:e}"
        );
    }
}
