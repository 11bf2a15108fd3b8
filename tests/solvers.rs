//! Solvers against each other and against plain iteration; per-sample stopping, warm start,
//! and errors on bad input.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{free_vars, max_abs_diff, randn, rng};
use contractive_deq::parameterization::{synaptic_matrix, ParamConfig};
use contractive_deq::solver::{
    solve, solve_with_ops, Equilibrium, Fallback, SampleStatus, SolverConfig, SolverKind,
};
use contractive_deq::{Activation, Error};

fn problem(seed: u64, b: usize, n: usize, scale: f64, c: f64, act: Activation) -> Equilibrium {
    let mut r = rng(seed);
    let syn = synaptic_matrix(
        &free_vars(&mut r, b, n, scale),
        &ParamConfig {
            c,
            ..Default::default()
        },
    )
    .unwrap();
    Equilibrium::new(syn.w, randn(&mut r, &[b, n], 1.0), act).unwrap()
}

fn cfg(method: SolverKind, tol: f64) -> SolverConfig {
    SolverConfig {
        method,
        tol,
        max_iter: 20000,
        damping: if method == SolverKind::ForwardIteration {
            0.02
        } else {
            1.0
        },
        stall_patience: 0,
        ..Default::default()
    }
}

#[test]
fn solvers_agree_with_each_other_and_satisfy_the_fixed_point() {
    for (seed, act) in [
        (1u64, Activation::Relu),
        (2, Activation::LeakyRelu { slope: 0.2 }),
        (3, Activation::Identity),
    ] {
        let prob = problem(seed, 16, 8, 0.3, 0.2, act);
        let (x_ref, s) = solve(&prob, &cfg(SolverKind::Anderson, 1e-12), None).unwrap();
        assert_eq!(s.converged_fraction(), 1.0, "{s:?}");
        // The fixed-point equation itself, independently of the solver's residual.
        assert!(max_abs_diff(&prob.map(&x_ref).unwrap(), &x_ref) < 1e-9);
        for method in [
            SolverKind::ForwardIteration,
            SolverKind::PeacemanRachford,
            SolverKind::Broyden,
        ] {
            let (x, s) = solve(&prob, &cfg(method, 1e-12), None).unwrap();
            assert_eq!(s.converged_fraction(), 1.0, "{method:?}: {s:?}");
            assert!(
                max_abs_diff(&x, &x_ref) < 1e-8,
                "{method:?} disagrees with Anderson by {}",
                max_abs_diff(&x, &x_ref)
            );
        }
    }
}

#[test]
fn solvers_match_an_unrolled_plain_iteration() {
    let prob = problem(4, 8, 6, 0.2, 0.3, Activation::Tanh);
    let mut x = Tensor::zeros((8, 6), DType::F64, &Device::Cpu).unwrap();
    for _ in 0..20000 {
        x = ((&x * 0.98).unwrap() + (prob.map(&x).unwrap() * 0.02).unwrap()).unwrap();
    }
    for method in [SolverKind::Anderson, SolverKind::Broyden] {
        let (xa, s) = solve(&prob, &cfg(method, 1e-12), None).unwrap();
        assert_eq!(s.converged_fraction(), 1.0, "{method:?}");
        assert!(
            max_abs_diff(&xa, &x) < 1e-9,
            "{method:?}: {}",
            max_abs_diff(&xa, &x)
        );
    }
}

#[test]
fn broyden_memory_is_bounded_and_its_iterations_beat_forward_iteration() {
    // A slowly contracting problem (small c): the rank-one history, capped at m pairs,
    // still cuts the iterations against the damped iteration it starts from, for m = 1 to
    // 16; and a tiny budget with m = 1 ends as a reported max_iter, not a failure.
    let prob = problem(12, 8, 16, 0.3, 0.05, Activation::Relu);
    let plain = SolverConfig {
        method: SolverKind::ForwardIteration,
        damping: 0.3,
        tol: 1e-8,
        max_iter: 20000,
        fallback: Fallback::None,
        stall_patience: 0,
        ..Default::default()
    };
    let (x_ref, s_ref) = solve(&prob, &plain, None).unwrap();
    assert_eq!(s_ref.converged_fraction(), 1.0);
    for m in [1, 2, 4, 16] {
        let c = SolverConfig {
            method: SolverKind::Broyden,
            broyden_m: m,
            damping: 0.5,
            ..plain
        };
        let (x, s) = solve(&prob, &c, None).unwrap();
        assert_eq!(s.converged_fraction(), 1.0, "m = {m}: {s:?}");
        assert!(max_abs_diff(&x, &x_ref) < 1e-6, "m = {m}");
        assert!(
            s.mean_steps() < s_ref.mean_steps(),
            "m = {m}: {} against {}",
            s.mean_steps(),
            s_ref.mean_steps()
        );
    }
    let c = SolverConfig {
        method: SolverKind::Broyden,
        broyden_m: 1,
        max_iter: 2,
        ..plain
    };
    let (_, s) = solve(&prob, &c, None).unwrap();
    assert!(
        s.status.iter().all(|st| *st == SampleStatus::MaxIter),
        "{:?}",
        s.status
    );
    let bad = SolverConfig { broyden_m: 0, ..c };
    assert!(solve(&prob, &bad, None)
        .unwrap_err()
        .to_string()
        .contains("broyden_m"));
}

#[test]
fn converged_samples_stop_iterating() {
    // Half the batch has W = 0 (one step converges), half a slow W: steps must differ.
    let slow = problem(5, 4, 6, 0.5, 0.05, Activation::Relu);
    let w = Tensor::cat(&[slow.w.zeros_like().unwrap(), slow.w.clone()], 0).unwrap();
    let b = Tensor::cat(&[slow.b.clone(), slow.b.clone()], 0).unwrap();
    let prob = Equilibrium::new(w, b, Activation::Relu).unwrap();
    let (x, s) = solve(&prob, &cfg(SolverKind::Anderson, 1e-10), None).unwrap();
    assert!(s.steps[..4].iter().all(|&k| k <= 2), "{:?}", s.steps);
    assert!(s.steps[4..].iter().all(|&k| k > 5), "{:?}", s.steps);
    // Results stay in batch order: the W = 0 half is relu(b).
    let first = x.narrow(0, 0, 4).unwrap();
    assert!(max_abs_diff(&first, &slow.b.relu().unwrap()) < 1e-12);
}

#[test]
fn warm_start_from_the_solution_converges_at_once() {
    let prob = problem(6, 8, 8, 0.3, 0.1, Activation::Relu);
    let c = cfg(SolverKind::Anderson, 1e-10);
    let (x, s) = solve(&prob, &c, None).unwrap();
    let (_, s2) = solve(&prob, &c, Some(&x)).unwrap();
    assert!(s.mean_steps() > 3.0);
    assert!(s2.steps.iter().all(|&k| k == 0), "{:?}", s2.steps);
}

#[test]
fn budget_exhaustion_and_divergence_are_reported() {
    let prob = problem(7, 4, 8, 1.0, 0.001, Activation::Relu);
    let c = SolverConfig {
        max_iter: 2,
        ..cfg(SolverKind::PeacemanRachford, 1e-12)
    };
    let (_, s) = solve(&prob, &c, None).unwrap();
    assert!(
        s.status.iter().all(|st| *st == SampleStatus::MaxIter),
        "{:?}",
        s.status
    );
    // An undamped iteration of an expansive W blows up: reported as diverged, not hidden.
    let w = (Tensor::eye(3, DType::F64, &Device::Cpu).unwrap() * 1e3)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let b = Tensor::ones((1, 3), DType::F64, &Device::Cpu).unwrap();
    let prob = Equilibrium::new(w, b, Activation::Identity).unwrap();
    let c = SolverConfig {
        method: SolverKind::ForwardIteration,
        max_iter: 500,
        fallback: Fallback::None,
        ..Default::default()
    };
    let (_, s) = solve(&prob, &c, None).unwrap();
    assert_eq!(s.status[0], SampleStatus::Diverged, "{s:?}");
}

#[test]
fn a_stall_is_reported() {
    // x = relu(-x + 1) (W = -1) under plain undamped iteration alternates 0, 1, 0, ...
    let w = Tensor::new(&[[[-1.0f64]]], &Device::Cpu).unwrap();
    let b = Tensor::new(&[[1.0f64]], &Device::Cpu).unwrap();
    let prob = Equilibrium::new(w, b, Activation::Relu).unwrap();
    let c = SolverConfig {
        method: SolverKind::ForwardIteration,
        max_iter: 1000,
        stall_patience: 20,
        fallback: Fallback::None,
        ..Default::default()
    };
    let (_, s) = solve(&prob, &c, None).unwrap();
    assert_eq!(s.status[0], SampleStatus::Stalled);
    assert!(s.steps[0] < 100);
    assert_eq!(s.fallbacks(), 0);
}

#[test]
fn the_fallback_solves_what_the_first_method_could_not() {
    // Undamped forward iteration cycles on x = relu(-x + 1) (and stalls); Peaceman-Rachford,
    // the default fallback, finds x = 1/2, and the sample is flagged.
    let w = Tensor::new(&[[[-1.0f64]], [[0.0]]], &Device::Cpu).unwrap();
    let b = Tensor::new(&[[1.0f64], [1.0]], &Device::Cpu).unwrap();
    let prob = Equilibrium::new(w, b, Activation::Relu).unwrap();
    let c = SolverConfig {
        method: SolverKind::ForwardIteration,
        max_iter: 1000,
        stall_patience: 20,
        tol: 1e-10,
        ..Default::default()
    };
    let (x, s) = solve(&prob, &c, None).unwrap();
    assert_eq!(
        s.status,
        vec![SampleStatus::Converged, SampleStatus::Converged],
        "{s:?}"
    );
    assert_eq!(s.fell_back, vec![true, false]);
    let x = x.to_vec2::<f64>().unwrap();
    assert!(
        (x[0][0] - 0.5).abs() < 1e-9 && (x[1][0] - 1.0).abs() < 1e-12,
        "{x:?}"
    );
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let dev = Device::Cpu;
    let w = Tensor::zeros((2, 3, 4), DType::F32, &dev).unwrap();
    let b = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
    let e = Equilibrium::new(w, b.clone(), Activation::Relu).unwrap_err();
    assert!(
        matches!(e, Error::Shape { .. }) && e.to_string().contains("[2, 3, 4]"),
        "{e}"
    );
    let w = Tensor::zeros((2, 3, 3), DType::F32, &dev).unwrap();
    let e = Equilibrium::new(
        w.clone(),
        Tensor::zeros((2, 4), DType::F32, &dev).unwrap(),
        Activation::Relu,
    )
    .unwrap_err();
    assert!(e.to_string().contains("expected shape [2, 3]"), "{e}");
    let e =
        Equilibrium::new(w.to_dtype(DType::U8).unwrap(), b.clone(), Activation::Relu).unwrap_err();
    assert!(matches!(e, Error::DType { .. }), "{e}");
    let e =
        Equilibrium::new(w.clone(), b.to_dtype(DType::F64).unwrap(), Activation::Relu).unwrap_err();
    assert!(matches!(e, Error::DType { .. }), "{e}");
    let nan = Tensor::new(&[[[f32::NAN]]], &dev).unwrap();
    let e = Equilibrium::new(
        nan,
        Tensor::zeros((1, 1), DType::F32, &dev).unwrap(),
        Activation::Relu,
    )
    .unwrap_err();
    assert!(matches!(e, Error::NonFinite { .. }), "{e}");
    let inf = Tensor::new(&[[f32::INFINITY]], &dev).unwrap();
    let e = Equilibrium::new(
        Tensor::zeros((1, 1, 1), DType::F32, &dev).unwrap(),
        inf,
        Activation::Relu,
    )
    .unwrap_err();
    assert!(matches!(e, Error::NonFinite { .. }), "{e}");
    let e =
        Equilibrium::new(w.clone(), b.clone(), Activation::LeakyRelu { slope: 2.0 }).unwrap_err();
    assert!(e.to_string().contains("slope"), "{e}");
    // Peaceman-Rachford refuses activations without a closed-form prox.
    let prob = Equilibrium::new(w, b, Activation::Tanh).unwrap();
    let e = solve(
        &prob,
        &SolverConfig {
            method: SolverKind::PeacemanRachford,
            ..Default::default()
        },
        None,
    )
    .unwrap_err();
    assert!(e.to_string().contains("Peaceman-Rachford"), "{e}");
    // Invalid solver settings name the field.
    let e = solve(
        &prob,
        &SolverConfig {
            damping: 0.0,
            ..Default::default()
        },
        None,
    )
    .unwrap_err();
    assert!(e.to_string().contains("damping"), "{e}");
    let e = solve(
        &prob,
        &SolverConfig::default(),
        Some(&Tensor::zeros((3, 3), DType::F32, &dev).unwrap()),
    )
    .unwrap_err();
    assert!(e.to_string().contains("initial point"), "{e}");
}

#[test]
fn f32_and_f64_agree() {
    let prob = problem(8, 8, 8, 0.3, 0.1, Activation::Relu);
    let p32 = Equilibrium::new(
        prob.w.to_dtype(DType::F32).unwrap(),
        prob.b.to_dtype(DType::F32).unwrap(),
        Activation::Relu,
    )
    .unwrap();
    let c = cfg(SolverKind::Anderson, 1e-5);
    let (x64, _) = solve(&prob, &cfg(SolverKind::Anderson, 1e-12), None).unwrap();
    let (x32, s) = solve(&p32, &c, None).unwrap();
    assert_eq!(s.converged_fraction(), 1.0);
    assert!(max_abs_diff(&x32.to_dtype(DType::F64).unwrap(), &x64) < 1e-3);
}

#[test]
fn the_cpu_fast_path_matches_the_tensor_op_solver() {
    // Per-sample host loops against the batched candle-op solver: the same iterates, steps,
    // statuses and residuals, for the methods it runs (forward iteration, Anderson, Broyden),
    // damping and Anderson mixing, short
    // budgets (some samples stop at the cap while others converge), stalls, warm starts,
    // every activation, f64 and f32.
    let acts = [
        Activation::Relu,
        Activation::LeakyRelu { slope: 0.2 },
        Activation::Tanh,
        Activation::Sigmoid,
        Activation::Identity,
    ];
    let configs = [
        SolverConfig {
            method: SolverKind::Anderson,
            fallback: Fallback::None,
            ..Default::default()
        },
        SolverConfig {
            method: SolverKind::Anderson,
            anderson_m: 2,
            anderson_beta: 0.7,
            damping: 0.8,
            tol: 1e-9,
            max_iter: 12,
            fallback: Fallback::None,
            ..Default::default()
        },
        SolverConfig {
            method: SolverKind::ForwardIteration,
            damping: 0.5,
            tol: 1e-6,
            max_iter: 40,
            stall_patience: 5,
            fallback: Fallback::None,
            ..Default::default()
        },
        SolverConfig {
            method: SolverKind::Broyden,
            broyden_m: 3,
            damping: 0.8,
            tol: 1e-9,
            max_iter: 25,
            fallback: Fallback::None,
            ..Default::default()
        },
        // The default fallback (Peaceman-Rachford, on the tensor path) for what is left.
        SolverConfig {
            method: SolverKind::ForwardIteration,
            max_iter: 3,
            ..Default::default()
        },
    ];
    for (ai, act) in acts.iter().enumerate() {
        for (ci, c) in configs.iter().enumerate() {
            if ci == 4 && matches!(act, Activation::Tanh | Activation::Sigmoid) {
                continue; // no closed-form prox for the fallback
            }
            for dtype in [DType::F64, DType::F32] {
                let p = problem(40 + ai as u64, 9, 7, 0.8, 0.05, *act);
                let p = Equilibrium::new(
                    p.w.to_dtype(dtype).unwrap(),
                    p.b.to_dtype(dtype).unwrap(),
                    *act,
                )
                .unwrap();
                let x0 = randn(&mut rng(77), &[9, 7], 0.5).to_dtype(dtype).unwrap();
                for start in [None, Some(&x0)] {
                    let (xf, sf) = solve(&p, c, start).unwrap();
                    let (xo, so) = solve_with_ops(&p, c, start).unwrap();
                    let what = format!("{act:?}, config {ci}, {dtype:?}, warm {}", start.is_some());
                    // In f64: far below what the solves promise (residual tolerances 1e-4 to
                    // 1e-9), above what rounding, amplified by Anderson's least squares,
                    // leaves: from a warm start, a change of 1e-14 in x0 moves the tensor-op
                    // solver's own result by about 1e-7. In f32 that amplification of f32
                    // rounding makes unconverged iterates incomparable, and converged ones may
                    // stop at different points within the tolerance: the same equilibrium is
                    // what is checked there, on the samples both converged.
                    // Broyden's rank-one updates amplify rounding the same way on the samples it
                    // does not converge on (this problem is not a contraction of the damped
                    // map): there the iterates are compared through their steps, statuses and
                    // residuals below, the converged ones as values.
                    let chaotic = c.method == SolverKind::Broyden;
                    if dtype == DType::F64 && !chaotic {
                        let d = max_abs_diff(&xf, &xo);
                        assert!(d < 1e-6, "x: {what}: {d}");
                    } else {
                        let (xf, xo) = (
                            xf.to_dtype(DType::F32).unwrap(),
                            xo.to_dtype(DType::F32).unwrap(),
                        );
                        let (a, e) = (xf.to_vec2::<f32>().unwrap(), xo.to_vec2::<f32>().unwrap());
                        let tol = if dtype == DType::F64 { 1e-6 } else { 1e-2 };
                        for i in 0..a.len() {
                            let both = sf.status[i] == SampleStatus::Converged
                                && so.status[i] == SampleStatus::Converged;
                            let d = a[i]
                                .iter()
                                .zip(&e[i])
                                .map(|(p, q)| (p - q).abs())
                                .fold(0f32, f32::max);
                            assert!(!both || d < tol, "x of sample {i}: {what}: {d}");
                        }
                    }
                    if dtype == DType::F64 {
                        assert_eq!(sf.steps, so.steps, "steps: {what}");
                        assert_eq!(sf.status, so.status, "status: {what}");
                        assert_eq!(sf.fell_back, so.fell_back, "fallback: {what}");
                        for (a, e) in sf.residual.iter().zip(&so.residual) {
                            // Relative above 1: a diverging Broyden sample ends at 4e8.
                            assert!(
                                (a - e).abs() <= 1e-6 * e.abs().max(1.0),
                                "residual: {what}: {a} vs {e}"
                            );
                        }
                    }
                }
            }
        }
    }
}
