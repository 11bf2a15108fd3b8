//! The Jacobian-free and phantom gradients against the implicit gradient (f64): the true
//! error of the adjoint, in the certificate's dual norm, is never above the a-priori bound
//! theta^k or the proven bound each sample reports, and a problem built to meet the bound
//! meets it (src/phantom.rs).

mod common;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{randn, rng};
use contractive_deq::graph::{Adjacency, GraphImplicitGrad, Normalization};
use contractive_deq::implicit::ImplicitGrad;
use contractive_deq::layers::deq::contraction;
use contractive_deq::layers::graph::{GraphContractiveDeq, GraphDeqConfig};
use contractive_deq::linalg::batched_solve;
use contractive_deq::parameterization::{ParamConfig, TimeDomain};
use contractive_deq::phantom::{apriori_bound, PhantomConfig};
use contractive_deq::solver::{solve, Contraction, Equilibrium, SolverConfig, SolverKind};
use contractive_deq::{Activation, ContractiveDeq, DeqConfig, GradientMode};

fn tight() -> SolverConfig {
    SolverConfig {
        method: SolverKind::Anderson,
        tol: 1e-13,
        max_iter: 5000,
        stall_patience: 0,
        ..Default::default()
    }
}

/// ||r^-T v||_2 of each sample (r [B, n, n], v [B, n]).
fn dual_norms(r: &Tensor, v: &Tensor) -> Vec<f64> {
    let y = batched_solve(
        &r.transpose(1, 2).unwrap().contiguous().unwrap(),
        &v.unsqueeze(2).unwrap(),
    )
    .unwrap()
    .squeeze(2)
    .unwrap();
    y.sqr()
        .unwrap()
        .sum(1)
        .unwrap()
        .sqrt()
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn mode_of(cfg: &PhantomConfig) -> GradientMode {
    if *cfg == PhantomConfig::JACOBIAN_FREE {
        GradientMode::JacobianFree
    } else {
        GradientMode::Phantom
    }
}

/// For each setting, the largest ratio of the true relative error to the a-priori bound
/// and to the reported proven bound, over the batch (each must be <= 1).
fn worst_ratios(
    w: &Tensor,
    b: &Tensor,
    g: &Tensor,
    cert: &Contraction,
    settings: &[PhantomConfig],
) -> Vec<(f64, f64)> {
    let act = Activation::Relu;
    let prob = Equilibrium::new(w.clone(), b.clone(), act).unwrap();
    let (x, st) = solve(&prob, &tight(), None).unwrap();
    assert_eq!(st.converged_fraction(), 1.0);
    let exact =
        ImplicitGrad::new(act, GradientMode::ImplicitDirect, SolverConfig::default()).unwrap();
    let (ustar, _) = exact.adjoint(w, b, &x, g).unwrap();
    let size = dual_norms(&cert.metric, &ustar);
    settings
        .iter()
        .map(|cfg| {
            let op = ImplicitGrad::new(act, mode_of(cfg), SolverConfig::default())
                .unwrap()
                .with_phantom(*cfg)
                .unwrap()
                .with_contraction(cert.clone());
            let (uk, _) = op.adjoint(w, b, &x, g).unwrap();
            let stats = op
                .report()
                .stats()
                .expect("the approximate adjoint reports");
            assert!(stats.steps.iter().all(|s| *s == cfg.steps));
            let err = dual_norms(&cert.metric, &(&ustar - &uk).unwrap());
            let used = dual_norms(&cert.metric, &uk);
            let (mut to_apriori, mut to_proven) = (0.0f64, 0.0f64);
            let mut largest_apriori = 0.0f64;
            for s in 0..err.len() {
                let apriori = apriori_bound(cert.step[s], cert.factor[s], cfg);
                largest_apriori = largest_apriori.max(apriori);
                to_apriori = to_apriori.max(err[s] / size[s] / apriori);
                to_proven = to_proven.max(err[s] / used[s] / stats.error_bound[s]);
            }
            assert_eq!(op.report().apriori_bound(), Some(largest_apriori));
            (to_apriori, to_proven)
        })
        .collect()
}

const SETTINGS: [PhantomConfig; 5] = [
    PhantomConfig::JACOBIAN_FREE,
    PhantomConfig {
        steps: 2,
        damping: 1.0,
    },
    PhantomConfig {
        steps: 5,
        damping: 1.0,
    },
    PhantomConfig {
        steps: 5,
        damping: 0.5,
    },
    PhantomConfig {
        steps: 20,
        damping: 0.8,
    },
];

#[test]
fn random_discrete_time_models_stay_within_both_bounds() {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let param = ParamConfig {
        time: TimeDomain::Discrete,
        rho: 0.7,
        ..Default::default()
    };
    let cfg = DeqConfig {
        n: 10,
        hidden: vec![12],
        param,
        init_scale: 1.0,
        ..Default::default()
    };
    let deq = ContractiveDeq::new(6, cfg, vb).unwrap();
    let mut r = rng(7);
    let u = randn(&mut r, &[24, 6], 2.0);
    let g = randn(&mut r, &[24, 10], 1.0);
    let (syn, b) = deq.synaptic(&u).unwrap();
    let cert = contraction(&syn, &param).unwrap();
    let w = syn.w.detach();
    for ((a, p), cfg) in worst_ratios(&w, &b.detach(), &g, &cert, &SETTINGS)
        .into_iter()
        .zip(SETTINGS)
    {
        assert!(
            a <= 1.0 && p <= 1.0,
            "{cfg:?}: error / bound {a} (a-priori), {p} (proven)"
        );
        assert!(
            a > 0.0,
            "{cfg:?}: no error at all: the test would show nothing"
        );
    }
}

#[test]
fn a_searched_continuous_time_certificate_bounds_them_too() {
    // The continuous-time parameterization's own damped step gives a factor near 1 (the
    // bounds are then weak but still hold); a searched certificate gives a useful one.
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let param = ParamConfig {
        c: 0.3,
        ..Default::default()
    };
    let deq = ContractiveDeq::new(
        4,
        DeqConfig {
            n: 6,
            hidden: vec![8],
            param,
            init_scale: 0.5,
            ..Default::default()
        },
        vb,
    )
    .unwrap();
    let mut r = rng(11);
    let u = randn(&mut r, &[8, 4], 1.0);
    let g = randn(&mut r, &[8, 6], 1.0);
    let (syn, b) = deq.synaptic(&u).unwrap();
    let own = contraction(&syn, &param).unwrap();
    let (cert, _) = Contraction::searched(&syn, &own, &Default::default()).unwrap();
    for c in [own, cert] {
        for ((a, p), cfg) in worst_ratios(&syn.w.detach(), &b.detach(), &g, &c, &SETTINGS)
            .into_iter()
            .zip(SETTINGS)
        {
            assert!(a <= 1.0 && p <= 1.0, "{cfg:?}: {a}, {p}");
        }
    }
}

#[test]
fn a_problem_built_to_meet_the_bound_meets_it() {
    // W = rho I, P = I and every pre-activation positive (J = I): u* - u_k = theta^k u*
    // exactly, so the a-priori bound is the error, and the proven bound too (to rounding).
    let (n, rho) = (5, 0.8);
    let dev = Device::Cpu;
    let w = (Tensor::eye(n, DType::F64, &dev).unwrap() * rho)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let b = Tensor::ones((1, n), DType::F64, &dev).unwrap();
    let cert = Contraction {
        metric: Tensor::eye(n, DType::F64, &dev)
            .unwrap()
            .unsqueeze(0)
            .unwrap(),
        step: vec![1.0],
        factor: vec![rho],
    };
    let g = Tensor::new(&[[1.0f64, -2.0, 0.5, 3.0, -1.0]], &dev).unwrap();
    for cfg in SETTINGS {
        let (a, p) = worst_ratios(&w, &b, &g, &cert, &[cfg])[0];
        assert!(
            a <= 1.0 && a > 1.0 - 1e-9,
            "{cfg:?}: error / a-priori bound {a}"
        );
        assert!(
            p <= 1.0 && p > 1.0 - 1e-9,
            "{cfg:?}: error / proven bound {p}"
        );
    }
    // A bound one step smaller than the truth would fail: the error really is theta^k.
    let x = (b.clone() / (1.0 - rho)).unwrap();
    let op = ImplicitGrad::new(
        Activation::Relu,
        GradientMode::Phantom,
        SolverConfig::default(),
    )
    .unwrap()
    .with_phantom(PhantomConfig {
        steps: 3,
        damping: 1.0,
    })
    .unwrap();
    let (u3, _) = op.adjoint(&w, &b, &x, &g).unwrap();
    let ustar = (&g / (1.0 - rho)).unwrap();
    let err = dual_norms(&cert.metric, &(&ustar - &u3).unwrap())[0];
    let size = dual_norms(&cert.metric, &ustar)[0];
    assert!(err / size > rho.powi(4) * 1.1, "{}", err / size);
}

#[test]
fn the_layer_trains_with_each_mode_and_many_phantom_steps_give_the_implicit_gradient() {
    let param = ParamConfig {
        time: TimeDomain::Discrete,
        rho: 0.5,
        ..Default::default()
    };
    let mut r = rng(3);
    let u = randn(&mut r, &[12, 5], 1.0);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let cfg = DeqConfig {
        n: 6,
        hidden: vec![8],
        param,
        solver: tight(),
        init_scale: 0.8,
        ..Default::default()
    };
    let base = ContractiveDeq::new(5, cfg.clone(), vb).unwrap();
    // One set of weights, each mode in turn.
    let grads = |gradient: GradientMode, phantom: PhantomConfig| {
        let mut deq = base.clone();
        deq.set_solvers(cfg.solver, None, gradient, cfg.adjoint)
            .unwrap();
        deq.set_phantom(phantom).unwrap();
        let out = deq.forward_t(&u, true).unwrap();
        let loss = out.x.sin().unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        let mut flat = Vec::new();
        for (_, v) in common::sorted_vars(&vm) {
            flat.extend(
                g.get(v.as_tensor())
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f64>()
                    .unwrap(),
            );
        }
        (flat, out.adjoint)
    };
    let (exact, none) = grads(GradientMode::ImplicitDirect, PhantomConfig::default());
    assert!(none.stats().is_none());
    let many = PhantomConfig {
        steps: 80,
        damping: 1.0,
    };
    let (g80, rep) = grads(GradientMode::Phantom, many);
    assert!(
        common::rel_err(&g80, &exact) < 1e-12,
        "{}",
        common::rel_err(&g80, &exact)
    );
    // 0.5^80: the a-priori bound says the same.
    assert!(rep.apriori_bound().unwrap() < 1e-20);
    let (gjf, rep) = grads(GradientMode::JacobianFree, PhantomConfig::default());
    let e = common::rel_err(&gjf, &exact);
    assert!(
        e > 1e-6 && e < 1.0,
        "the Jacobian-free gradient differs, boundedly: {e}"
    );
    let st = rep.stats().unwrap();
    assert!(
        st.steps.iter().all(|s| *s == 1) && st.max_error_bound() <= 1.0,
        "{st:?}"
    );
    assert_eq!(rep.apriori_bound(), Some(0.5));
}

#[test]
fn the_graph_phantom_adjoint_stays_within_both_bounds() {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &dev);
    let m = 6;
    let layer_cfg = GraphDeqConfig {
        m,
        param: ParamConfig::discrete(0.8),
        init_scale: 0.8,
        ..Default::default()
    };
    let layer = GraphContractiveDeq::new(layer_cfg.clone(), vb).unwrap();
    let edges: Vec<(u32, u32)> = (0..30u32).map(|i| (i, (i * 7 + 3) % 30)).collect();
    let adj = Arc::new(Adjacency::from_edges(30, &edges, Normalization::Gcn).unwrap());
    let mut r = rng(5);
    let f = randn(&mut r, &[30, m], 1.0);
    let g = randn(&mut r, &[30, m], 1.0);
    let syn = layer.synaptic().unwrap();
    let cert = contraction(&syn, &layer_cfg.param).unwrap();
    let w = syn.w.get(0).unwrap().detach();
    let problem = contractive_deq::graph::GraphEquilibrium::new(
        adj.clone(),
        w,
        f.clone(),
        Activation::Relu,
        cert.clone(),
    )
    .unwrap();
    let tight = contractive_deq::graph::GraphSolverConfig {
        tol: 1e-12,
        max_iter: 5000,
    };
    let (h, _) = contractive_deq::graph::solve(&problem, &tight, None).unwrap();
    let (ustar, _, _, none) = GraphImplicitGrad::new(problem.clone(), tight)
        .adjoint(&h, &g)
        .unwrap();
    assert!(none.is_none());
    // ||U r^-1||_F: the rows of U in the dual norm of r^T.
    let frob = |v: &Tensor| -> f64 {
        let rows = cert
            .metric
            .broadcast_as((30, m, m))
            .unwrap()
            .contiguous()
            .unwrap();
        dual_norms(&rows, v)
            .iter()
            .map(|x| x * x)
            .sum::<f64>()
            .sqrt()
    };
    for cfg in SETTINGS {
        let op = GraphImplicitGrad::new(problem.clone(), tight)
            .with_phantom(cfg)
            .unwrap();
        let (uk, _, stats, apriori) = op.adjoint(&h, &g).unwrap();
        let err = frob(&(&ustar - &uk).unwrap());
        let (rel_true, rel_used) = (err / frob(&ustar), err / frob(&uk));
        let apriori = apriori.unwrap();
        assert_eq!(apriori, apriori_bound(cert.step[0], cert.factor[0], &cfg));
        assert!(rel_true <= apriori, "{cfg:?}: {rel_true} > {apriori}");
        assert!(
            rel_used <= stats.error_bound[0],
            "{cfg:?}: {rel_used} > {:?}",
            stats.error_bound
        );
    }
}

#[test]
fn the_graph_layer_refuses_gradients_it_cannot_run() {
    for gradient in [
        GradientMode::ImplicitDirect,
        GradientMode::ImplicitIterative,
        GradientMode::Unrolled,
    ] {
        let e = GraphDeqConfig {
            gradient,
            ..Default::default()
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("gradient") && e.contains("phantom"), "{e}");
    }
    let e = GraphDeqConfig {
        gradient: GradientMode::Phantom,
        phantom: PhantomConfig {
            steps: 0,
            damping: 1.0,
        },
        ..Default::default()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(e.contains("phantom.steps"), "{e}");
}
