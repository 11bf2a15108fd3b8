//! The discrete-time parameterization and certified forward iteration: every W certified by
//! fr_disc_mone (and, through the paper's discretization item, by fr_cts_mone with
//! c = (1 - rho^2) / 2), forward iteration within its a-priori bound and its certified error
//! against a tight reference, the certified continuous-time step, and gradients (f64)
//! against finite differences. Also one case just outside each of the eight sets of Table I.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use common::{check_gradient, free_vars, randn, rel_err, rng};
use contractive_deq::certificates::{Certificate, Model, Nonlinearity, Time};
use contractive_deq::implicit::{GradientMode, ImplicitGrad};
use contractive_deq::parameterization::{
    certificate_matrices, discrete_synaptic, synaptic_matrix, DiscreteFreeVariables, ParamConfig,
    Synaptic, TimeDomain,
};
use contractive_deq::solver::{
    solve, Contraction, Equilibrium, SampleStatus, SolverConfig, SolverKind,
};
use contractive_deq::Backend;
use contractive_deq::{Activation, DiagonalMap};
use faer::{MatRef, Side};

fn discrete(rho: f64, bound: f64) -> ParamConfig {
    ParamConfig {
        time: TimeDomain::Discrete,
        rho,
        diagonal: DiagonalMap::Exp { bound },
        ..Default::default()
    }
}

fn free(seed: u64, b: usize, n: usize, scale: f64) -> DiscreteFreeVariables {
    let mut r = rng(seed);
    DiscreteFreeVariables {
        d: randn(&mut r, &[b, n], scale.min(1.5)),
        k: randn(&mut r, &[b, n, n], scale),
        l: randn(&mut r, &[b, n, n], scale),
    }
}

fn holds(cert: Certificate, syn: &Synaptic, i: usize) -> bool {
    let (w, p, q) = certificate_matrices(syn, i).unwrap();
    let n = q.len();
    cert.evaluate(
        MatRef::from_row_major_slice(&w, n, n),
        MatRef::from_row_major_slice(&p, n, n),
        &q,
    )
    .unwrap()
    .certified()
}

fn fr(nonlinearity: Nonlinearity, time: Time) -> Certificate {
    Certificate {
        model: Model::FiringRate,
        nonlinearity,
        time,
    }
}

#[test]
fn discrete_parameterization_certifies_300_random_cases_in_both_time_domains() {
    let mut count = 0;
    for (seed, &scale) in [0.1, 1.0, 3.0, 10.0].iter().enumerate() {
        for &n in &[2usize, 8, 32] {
            for &rho in &[0.5, 0.9] {
                let b = 13;
                let cfg = discrete(rho, 2.0);
                let syn = discrete_synaptic(&free(seed as u64 * 100 + n as u64, b, n, scale), &cfg)
                    .unwrap();
                for i in 0..b {
                    assert!(
                        holds(fr(Nonlinearity::Mone, Time::Discrete { rho }), &syn, i),
                        "fr_disc_mone fails: scale {scale}, n {n}, rho {rho}, sample {i}"
                    );
                    let c = (1.0 - rho * rho) / 2.0;
                    assert!(
                        holds(fr(Nonlinearity::Mone, Time::Continuous { c }), &syn, i),
                        "fr_cts_mone with c = (1 - rho^2)/2 fails: scale {scale}, n {n}, sample {i}"
                    );
                    // P is positive definite (the norm is a norm).
                    let (_, p, _) = certificate_matrices(&syn, i).unwrap();
                    let pm = MatRef::from_row_major_slice(&p, n, n);
                    let eig = pm.self_adjoint_eigenvalues(Side::Lower).unwrap();
                    assert!(eig.iter().all(|&v| v > 0.0), "P not positive definite");
                    count += 1;
                }
            }
        }
    }
    assert!(count >= 300, "{count} cases");
}

#[test]
fn discrete_parameterization_fails_a_smaller_factor_and_bounds_w() {
    // The certificate is tight somewhere: at a factor well below rho, some sample fails.
    let rho = 0.9;
    let syn = discrete_synaptic(&free(7, 20, 8, 3.0), &discrete(rho, 2.0)).unwrap();
    let failing = (0..20)
        .filter(|&i| !holds(fr(Nonlinearity::Mone, Time::Discrete { rho: 0.5 }), &syn, i))
        .count();
    assert!(
        failing > 0,
        "no sample is tighter than 0.5: the check cannot fail"
    );
    // ||W||_2 <= 2 rho cond(D) <= 2 rho e^{2 bound}, for huge free variables too.
    let syn = discrete_synaptic(&free(8, 10, 8, 1e4), &discrete(rho, 1.0)).unwrap();
    let w = syn.w.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    let fro = w
        .chunks(64)
        .map(|c| c.iter().map(|v| v * v).sum::<f64>().sqrt());
    for f in fro {
        assert!(
            f.is_finite() && f <= 8f64.sqrt() * 2.0 * rho * (2.0f64).exp() + 1e-9,
            "{f}"
        );
    }
}

fn certified_cfg(tol: f64, max_iter: usize) -> SolverConfig {
    SolverConfig {
        method: SolverKind::Certified,
        tol,
        max_iter,
        fallback: contractive_deq::Fallback::None,
        ..Default::default()
    }
}

fn p_norm(r: &Tensor, v: &Tensor) -> Vec<f64> {
    r.matmul(&v.unsqueeze(2).unwrap())
        .unwrap()
        .squeeze(2)
        .unwrap()
        .sqr()
        .unwrap()
        .sum(1)
        .unwrap()
        .sqrt()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// A tight independent reference equilibrium: Anderson to 1e-13, every sample converged.
fn tight_reference(prob: &Equilibrium) -> Tensor {
    let reference = SolverConfig {
        method: SolverKind::Anderson,
        tol: 1e-13,
        max_iter: 5000,
        stall_patience: 0,
        ..Default::default()
    };
    let (x, st) = solve(prob, &reference, None).unwrap();
    assert_eq!(st.converged_fraction(), 1.0);
    x
}

#[test]
fn forward_iteration_converges_within_the_apriori_bound_and_its_error_is_below_the_bound() {
    for (seed, &(n, rho, scale)) in [
        (4, 0.5, 1.0),
        (16, 0.9, 2.0),
        (32, 0.95, 3.0),
        (32, 0.9, 0.3),
    ]
    .iter()
    .enumerate()
    {
        let b = 24;
        let syn =
            discrete_synaptic(&free(seed as u64 + 40, b, n, scale), &discrete(rho, 2.0)).unwrap();
        let bias = randn(&mut rng(seed as u64 + 90), &[b, n], 2.0);
        let cert = Contraction::discrete(&syn, rho).unwrap();
        let prob = Equilibrium::new(syn.w.clone(), bias.clone(), Activation::Relu)
            .unwrap()
            .with_contraction(cert)
            .unwrap();
        let tol = 1e-4;
        let (x, st) = solve(&prob, &certified_cfg(tol, 10_000), None).unwrap();
        let xref = tight_reference(&prob);
        let err = p_norm(&syn.r, &(&x - &xref).unwrap());
        let size = p_norm(&syn.r, &x);
        for i in 0..b {
            assert_eq!(
                st.status[i],
                SampleStatus::Converged,
                "n {n} rho {rho} sample {i}"
            );
            assert!(st.error_bound[i] <= tol, "{}", st.error_bound[i]);
            // The certified bound holds against the true equilibrium.
            assert!(
                err[i] <= st.error_bound[i] * size[i] * (1.0 + 1e-6) + 1e-12,
                "sample {i}: error {} > bound {}",
                err[i],
                st.error_bound[i] * size[i]
            );
            assert!(
                st.steps[i] as f64 <= st.apriori_steps[i],
                "sample {i}: {} steps > a-priori {}",
                st.steps[i],
                st.apriori_steps[i]
            );
        }
        assert_eq!(st.over_apriori(), 0);
        // The tensor-op path follows the same rules.
        let (xo, so) =
            contractive_deq::solver::solve_with_ops(&prob, &certified_cfg(tol, 10_000), None)
                .unwrap();
        assert_eq!(so.steps, st.steps);
        let diff = (&xo - &x)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(diff < 1e-10, "{diff}");
    }
}

#[test]
fn a_wrong_certificate_is_caught_by_the_reference() {
    // Claiming a factor far smaller than the truth makes the "certified" error wrong: the
    // check of the test above can fail.
    let (b, n) = (16, 16);
    let syn = discrete_synaptic(&free(3, b, n, 2.0), &discrete(0.95, 2.0)).unwrap();
    let bias = randn(&mut rng(4), &[b, n], 2.0);
    let mut cert = Contraction::discrete(&syn, 0.95).unwrap();
    cert.factor = vec![0.01; b];
    let prob = Equilibrium::new(syn.w.clone(), bias, Activation::Relu)
        .unwrap()
        .with_contraction(cert)
        .unwrap();
    let (x, st) = solve(&prob, &certified_cfg(1e-4, 10_000), None).unwrap();
    let xref = tight_reference(&prob);
    let err = p_norm(&syn.r, &(&x - &xref).unwrap());
    let size = p_norm(&syn.r, &x);
    let violated = (0..b)
        .filter(|&i| err[i] > st.error_bound[i] * size[i] * 1.01)
        .count();
    assert!(violated > 0, "a false factor went unnoticed");
}

/// Random pairs of points: ||T x - T x'||_P <= gamma ||x - x'||_P for the damped map T of
/// each sample's step, in the certificate's metric.
fn assert_contracts_on_random_pairs(prob: &Equilibrium, cert: &Contraction, seed: u64) {
    let (b, n) = (cert.step.len(), cert.metric.dims()[1]);
    let mut r = rng(seed);
    let step = Tensor::from_vec(cert.step.clone(), (b, 1), &Device::Cpu).unwrap();
    let t = |x: &Tensor| {
        (x + step
            .broadcast_mul(&(prob.map(x).unwrap() - x).unwrap())
            .unwrap())
        .unwrap()
    };
    for _ in 0..20 {
        let x = randn(&mut r, &[b, n], 3.0);
        let y = randn(&mut r, &[b, n], 3.0);
        let before = p_norm(&cert.metric, &(&x - &y).unwrap());
        let after = p_norm(&cert.metric, &(t(&x) - t(&y)).unwrap());
        for i in 0..b {
            assert!(
                after[i] <= cert.factor[i] * before[i] * (1.0 + 1e-9),
                "n {n} sample {i}"
            );
            assert!(cert.factor[i] < 1.0 && cert.step[i] > 0.0);
        }
    }
}

#[test]
fn certified_steps_contract_continuous_time_models_and_the_searched_ones_are_larger() {
    for (seed, &(n, c, scale)) in [(4, 0.3, 0.5), (8, 0.1, 1.0), (16, 0.05, 0.3)]
        .iter()
        .enumerate()
    {
        let b = 12;
        let cfg = ParamConfig {
            c,
            ..Default::default()
        };
        let syn =
            synaptic_matrix(&free_vars(&mut rng(seed as u64 + 7), b, n, scale), &cfg).unwrap();
        let bias = randn(&mut rng(seed as u64 + 70), &[b, n], 1.0);
        let prob = Equilibrium::new(syn.w.clone(), bias.clone(), Activation::Relu).unwrap();
        // The parameterization's certified step (module docs' formula).
        let own = Contraction::damped(&syn, c).unwrap();
        assert_contracts_on_random_pairs(&prob, &own, seed as u64 + 700);
        let with_own = prob.clone().with_contraction(own.clone()).unwrap();
        let (_, st) = solve(&with_own, &certified_cfg(1e-4, 2_000_000), None).unwrap();
        assert_eq!(st.converged_fraction(), 1.0);
        assert_eq!(st.over_apriori(), 0);
        // A certificate searched for the damped iteration itself.
        let (cert, kept) = Contraction::searched(&syn, &own, &Default::default()).unwrap();
        assert_eq!(kept, 0, "n {n}: every sample gets a searched certificate");
        assert_contracts_on_random_pairs(&prob, &cert, seed as u64 + 700);
        // Fewer iterations than the parameterization's worst-case certificate promises.
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let rate = |g: &[f64]| mean(&g.iter().map(|g| -g.ln()).collect::<Vec<_>>());
        assert!(
            rate(&cert.factor) > 2.0 * rate(&own.factor),
            "n {n}: searched {:?} vs own {:?}",
            cert.factor,
            own.factor
        );
        // The certified solver reaches its bound within the a-priori count, and the bound
        // holds against a tight independent reference.
        let prob = prob.with_contraction(cert.clone()).unwrap();
        let tol = 1e-4;
        let (x, st) = solve(&prob, &certified_cfg(tol, 100_000), None).unwrap();
        assert_eq!(st.converged_fraction(), 1.0);
        assert_eq!(st.over_apriori(), 0);
        let xref = tight_reference(&prob);
        let err = p_norm(&cert.metric, &(&x - &xref).unwrap());
        let size = p_norm(&cert.metric, &x);
        for i in 0..b {
            assert!(err[i] <= st.error_bound[i] * size[i] * (1.0 + 1e-6) + 1e-12);
        }
    }
}

#[test]
fn a_certified_solve_without_a_certificate_is_an_error() {
    let w = Tensor::zeros((1, 2, 2), DType::F64, &Device::Cpu).unwrap();
    let b = Tensor::ones((1, 2), DType::F64, &Device::Cpu).unwrap();
    let prob = Equilibrium::new(w, b, Activation::Relu).unwrap();
    let err = solve(&prob, &certified_cfg(1e-4, 10), None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("certificate"), "{err}");
}

#[test]
fn discrete_parameterization_gradient_matches_finite_differences() {
    let (b, n) = (3, 5);
    let f = free(11, b, n, 0.8);
    let vars: Vec<Var> = [f.d, f.k, f.l]
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let wts = randn(&mut rng(12), &[b, n, n], 1.0);
    let wtr = randn(&mut rng(13), &[b, n, n], 1.0);
    let cfg = discrete(0.9, 2.0);
    // The tensor-op composition, differentiable in r too (the CPU kernel's r is a value:
    // tests/discrete_kernel.rs checks its W's gradient).
    let p = contractive_deq::parameterization::for_layer(&cfg);
    let loss = |t: &[Tensor]| {
        let syn = p
            .synaptic(Some(&t[0]), &t[1..], Backend::TensorOps)
            .unwrap();
        ((&syn.w * &wts).unwrap().sum_all().unwrap() + (&syn.r * &wtr).unwrap().sum_all().unwrap())
            .unwrap()
    };
    let e = check_gradient(&vars, loss, 12, 99);
    assert!(e < 1e-5, "relative error {e}");
}

#[test]
fn certified_adjoint_gradient_matches_finite_differences() {
    let (b, n) = (3, 6);
    let f = free(21, b, n, 1.0);
    let bias = randn(&mut rng(22), &[b, n], 1.0);
    let vars: Vec<Var> = [f.d, f.k, f.l, bias]
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let wts = randn(&mut rng(23), &[b, n], 1.0);
    let rho = 0.9;
    let cfg = discrete(rho, 2.0);
    let tight = certified_cfg(1e-13, 100_000);
    let loss = |t: &[Tensor]| {
        let syn = discrete_synaptic(
            &DiscreteFreeVariables {
                d: t[0].clone(),
                k: t[1].clone(),
                l: t[2].clone(),
            },
            &cfg,
        )
        .unwrap();
        let cert = Contraction::discrete(&syn, rho).unwrap();
        let prob = Equilibrium::new(syn.w.detach(), t[3].detach(), Activation::Relu)
            .unwrap()
            .with_contraction(cert.clone())
            .unwrap();
        let (xs, st) = solve(&prob, &tight, None).unwrap();
        assert_eq!(st.converged_fraction(), 1.0);
        let op = ImplicitGrad::new(Activation::Relu, GradientMode::ImplicitCertified, tight)
            .unwrap()
            .with_contraction(cert);
        let x = op.attach(&syn.w, &t[3], &xs).unwrap();
        (&x * &wts).unwrap().sum_all().unwrap()
    };
    let e = check_gradient(&vars, loss, 8, 99);
    assert!(e < 1e-5, "relative error {e}");
}

#[test]
fn certified_backward_on_the_cpu_fast_path_matches_the_tensor_op_adjoint() {
    // The certified-mode backward runs per sample on host slices on the CPU (J, the direct
    // solve and its proof, the gradients); its dL/dW, dL/db and adjoint statistics must be
    // those of ImplicitGrad::adjoint (J from candle ops, the same certified adjoint), for
    // both float types.
    for (ai, act) in [Activation::Relu, Activation::Tanh].into_iter().enumerate() {
        for dtype in [DType::F64, DType::F32] {
            let (b, n) = (6, 8);
            let syn =
                discrete_synaptic(&free(70 + ai as u64, b, n, 1.0), &discrete(0.9, 2.0)).unwrap();
            let w = syn.w.to_dtype(dtype).unwrap();
            let cert = Contraction::discrete(&syn, 0.9).unwrap();
            let cert = Contraction {
                metric: cert.metric.to_dtype(dtype).unwrap(),
                ..cert
            };
            let bias = randn(&mut rng(80 + ai as u64), &[b, n], 1.0)
                .to_dtype(dtype)
                .unwrap();
            let prob = Equilibrium::new(w.clone(), bias.clone(), act)
                .unwrap()
                .with_contraction(cert.clone())
                .unwrap();
            let (x, _) = solve(&prob, &certified_cfg(1e-4, 1000), None).unwrap();
            let g = randn(&mut rng(90 + ai as u64), &[b, n], 1.0)
                .to_dtype(dtype)
                .unwrap();
            let op = ImplicitGrad::new(
                act,
                GradientMode::ImplicitCertified,
                certified_cfg(1e-5, 300),
            )
            .unwrap()
            .with_contraction(cert.clone());
            let cert_kept = cert;
            let (gap_w, gap_b, fused) = common::fast_path_gradient_gaps(&op, &w, &bias, &x, &g);
            let (fused, ops) = (fused.unwrap(), op.report().stats().unwrap());
            let tol = if dtype == DType::F64 { 1e-12 } else { 1e-6 };
            let what = format!("{act:?}, {dtype:?}");
            assert!(gap_w < tol, "dL/dW: {what}: {gap_w}");
            assert!(gap_b < tol, "dL/db: {what}: {gap_b}");
            assert_eq!(
                (&fused.status, &fused.steps),
                (&ops.status, &ops.steps),
                "{what}"
            );
            assert!(
                fused.status.iter().all(|s| *s == SampleStatus::Converged),
                "{what}"
            );
            // Both proven within the tolerance (the bounds themselves are at the size of u's
            // rounding, where J's last bits, tanh' on the host or in candle, move them).
            for (a, e) in fused.error_bound.iter().zip(&ops.error_bound) {
                assert!(*a <= 1e-5 && *e <= 1e-5, "{what}: {a} {e}");
            }
            // At a tolerance no arithmetic meets every sample falls back to the certified
            // iteration, and the fast path forms those samples' gradients again from its
            // result. (The iteration starts at the direct solution, a fixed point up to
            // rounding, so this checks the fallback's statistics and that its gradients stay
            // the tensor path's, not that they moved.)
            let op = ImplicitGrad::new(
                act,
                GradientMode::ImplicitCertified,
                certified_cfg(1e-300, 50),
            )
            .unwrap()
            .with_contraction(cert_kept.clone());
            let (gap_w, gap_b, fused) = common::fast_path_gradient_gaps(&op, &w, &bias, &x, &g);
            let fused = fused.unwrap();
            assert!(fused.fell_back.iter().all(|&f| f), "{what}: {fused:?}");
            assert!(
                gap_w < tol && gap_b < tol,
                "fallback, {what}: {gap_w} {gap_b}"
            );
        }
    }
}

/// For n = 1 the eight sets of Table I are known exactly (minimize over the one free ratio
/// t = p / q): CONE, continuous: |w| <= 1 - c; MONE, continuous: w <= 1 - c; discrete, both:
/// |w| <= rho. A w just outside fails for every (p, q) of a dense grid, one inside holds
/// (proven, strictly: inside by 1e-2 so that the grid has a point with a margin, where 1e-3
/// leaves only the boundary point t = 1).
#[test]
fn each_of_the_eight_certificates_fails_just_outside_its_set() {
    let (c, rho, delta, inside) = (0.2, 0.7, 1e-3, 1e-2);
    let grid: Vec<f64> = (0..4001)
        .map(|k| 10f64.powf(-4.0 + 8.0 * k as f64 / 4000.0))
        .collect();
    let holds_somewhere = |cert: Certificate, w: f64| {
        grid.iter().any(|&t| {
            cert.evaluate(
                MatRef::from_row_major_slice(&[w], 1, 1),
                MatRef::from_row_major_slice(&[t], 1, 1),
                &[1.0],
            )
            .unwrap()
            .certified()
        })
    };
    for model in [Model::FiringRate, Model::Hopfield] {
        for nl in [Nonlinearity::Cone, Nonlinearity::Mone] {
            for time in [Time::Continuous { c }, Time::Discrete { rho }] {
                let cert = Certificate {
                    model,
                    nonlinearity: nl,
                    time,
                };
                let (upper, lower) = match (nl, time) {
                    (_, Time::Discrete { rho }) => (rho, Some(-rho)),
                    (Nonlinearity::Cone, Time::Continuous { c }) => (1.0 - c, Some(c - 1.0)),
                    (Nonlinearity::Mone, Time::Continuous { c }) => (1.0 - c, None),
                };
                assert!(
                    holds_somewhere(cert, upper - inside),
                    "{cert:?} inside (upper)"
                );
                assert!(
                    !holds_somewhere(cert, upper + delta),
                    "{cert:?} outside (upper)"
                );
                match lower {
                    Some(lo) => {
                        assert!(
                            holds_somewhere(cert, lo + inside),
                            "{cert:?} inside (lower)"
                        );
                        assert!(
                            !holds_somewhere(cert, lo - delta),
                            "{cert:?} outside (lower)"
                        );
                    }
                    // MONE, continuous: every negative w is in the set.
                    None => assert!(holds_somewhere(cert, -50.0), "{cert:?} w = -50"),
                }
            }
        }
    }
}

#[test]
fn discrete_layer_fast_hypernetworks_match_the_tensor_ops_and_train() {
    use candle_nn::{VarBuilder, VarMap};
    use contractive_deq::{ContractiveDeq, DeqConfig, GradientMode};
    let cfg = DeqConfig {
        n: 6,
        init_scale: 0.5,
        param: discrete(0.9, 2.0),
        solver: certified_cfg(1e-10, 1000),
        adjoint: certified_cfg(1e-10, 1000),
        gradient: GradientMode::ImplicitCertified,
        ..Default::default()
    };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
    let fast = ContractiveDeq::new(10, cfg.clone(), vb.clone()).unwrap();
    let slow = ContractiveDeq::new(
        10,
        DeqConfig {
            backend: Backend::TensorOps,
            ..cfg
        },
        vb,
    )
    .unwrap();
    let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    assert!(
        names.iter().any(|k| k.starts_with("k.")) && !names.iter().any(|k| k.starts_with("y."))
    );
    let u = randn(&mut rng(5), &[7, 10], 1.0);
    let mut grads = Vec::new();
    for layer in [&fast, &slow] {
        let out = layer.forward_t(&u, true).unwrap();
        assert_eq!(out.stats.converged_fraction(), 1.0);
        assert!(out.stats.max_error_bound() <= 1e-10);
        let g = out.x.sqr().unwrap().sum_all().unwrap().backward().unwrap();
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
        grads.push((out.x, flat));
    }
    let dx = (&grads[0].0 - &grads[1].0)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap();
    assert!(dx < 1e-12, "{dx}");
    let e = rel_err(&grads[0].1, &grads[1].1);
    assert!(e < 1e-10, "{e}");
    assert!(grads[0].1.iter().any(|v| *v != 0.0));
}

#[test]
fn a_warm_start_keeps_the_certified_rule_and_its_apriori_bound_comes_from_its_first_step() {
    let (b, n, rho, tol) = (16, 12, 0.9, 1e-5);
    let syn = discrete_synaptic(&free(77, b, n, 2.0), &discrete(rho, 2.0)).unwrap();
    let bias = randn(&mut rng(78), &[b, n], 2.0);
    let cert = Contraction::discrete(&syn, rho).unwrap();
    let prob = Equilibrium::new(syn.w.clone(), bias.clone(), Activation::Relu)
        .unwrap()
        .with_contraction(cert)
        .unwrap();
    let xref = tight_reference(&prob);
    let (_, cold) = solve(&prob, &certified_cfg(tol, 10_000), None).unwrap();
    // A start near the equilibrium (as last epoch's, for a model that moved a little).
    let x0 = (&xref + randn(&mut rng(79), &[b, n], 1e-3)).unwrap();
    let (x, warm) = solve(&prob, &certified_cfg(tol, 10_000), Some(&x0)).unwrap();
    let err = p_norm(&syn.r, &(&x - &xref).unwrap());
    let size = p_norm(&syn.r, &x);
    // The first step from x0, in the certificate's norm: Delta_1 = ||Psi(W x0 + b) - x0||_P.
    let delta1 = p_norm(&syn.r, &(prob.map(&x0).unwrap() - &x0).unwrap());
    for i in 0..b {
        assert_eq!(warm.status[i], SampleStatus::Converged);
        assert!(
            err[i] <= warm.error_bound[i] * size[i] * (1.0 + 1e-6) + 1e-12,
            "sample {i}"
        );
        assert!(warm.steps[i] as f64 <= warm.apriori_steps[i], "sample {i}");
        assert!(
            warm.steps[i] < cold.steps[i],
            "sample {i}: {} vs {}",
            warm.steps[i],
            cold.steps[i]
        );
        // The reported a-priori bound is the formula at the warm start's first step (with
        // ||x*|| replaced by its certified lower bound at the last iterate).
        let expected = contractive_deq::solver::certified::apriori_steps(
            rho,
            delta1[i],
            (1.0 - tol) * size[i],
            tol,
        );
        assert!(
            (warm.apriori_steps[i] - expected).abs() <= 1.0,
            "sample {i}: {} vs {expected}",
            warm.apriori_steps[i]
        );
        assert!(warm.apriori_steps[i] < cold.apriori_steps[i], "sample {i}");
    }
}
