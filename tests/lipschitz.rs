//! Lipschitz bounds of the equilibrium map against the math and against measured
//! perturbations: exact on scalars, absent where W - I is not diagonally stable, never
//! exceeded by random perturbations of b on random models of both parameterizations (and
//! how tight they are, printed).

mod common;

use candle_core::{DType, Device, Tensor};
use common::{free_vars, randn, rng};
use contractive_deq::lipschitz::{bound, diagonal_stability_bound};
use contractive_deq::parameterization::{
    discrete_synaptic, synaptic_matrix_with_ops, DiscreteFreeVariables, ParamConfig, Synaptic,
    TimeDomain,
};
use contractive_deq::solver::{solve, Contraction, Equilibrium, SolverConfig, SolverKind};
use contractive_deq::Activation;

#[test]
fn scalar_bounds_are_exact_and_an_unstable_w_has_none() {
    for w in [-0.5, 0.0, 0.3, 0.8] {
        let l = diagonal_stability_bound(&[w], 1).unwrap().unwrap();
        assert!((l - 1.0 / (1.0 - w)).abs() < 1e-6 * l, "w = {w}: {l}");
        // The contraction bound with rho = |w|, a = 1, r = 1.
        let b = bound(&[w], &[1.0], 1, 1.0, w.abs()).unwrap();
        assert!((b.contraction - 1.0 / (1.0 - w.abs())).abs() < 1e-9);
        assert!((b.bound() - 1.0 / (1.0 - w)).abs() < 1e-6 * l);
    }
    // W - I not diagonally stable: no bound from it.
    let two = [2.0, 0.0, 0.0, 2.0];
    assert_eq!(diagonal_stability_bound(&two, 2).unwrap(), None);
    // A symmetric W: Q = I gives 1 / (1 - lambda_max), the SDP does at least as well.
    let w = [0.2, 0.3, 0.3, -0.4];
    let lmax = (-0.1f64) + (0.09f64 + 0.09).sqrt(); // eigenvalues of [[.2,.3],[.3,-.4]]
    let l = diagonal_stability_bound(&w, 2).unwrap().unwrap();
    // (Within the SDP's relative tolerance, 1e-4.)
    assert!(
        l <= 1.0 / (1.0 - lmax) * (1.0 + 1e-4),
        "{l} vs {}",
        1.0 / (1.0 - lmax)
    );
}

fn equilibrium(w: &Tensor, b: &Tensor) -> Tensor {
    let cfg = SolverConfig {
        method: SolverKind::Anderson,
        tol: 1e-13,
        max_iter: 2000,
        stall_patience: 0,
        ..Default::default()
    };
    let (x, stats) = solve(
        &Equilibrium::new(w.clone(), b.clone(), Activation::Relu).unwrap(),
        &cfg,
        None,
    )
    .unwrap();
    assert_eq!(stats.converged_fraction(), 1.0);
    x
}

/// The largest ||dx|| / ||db|| over random b and perturbations, per sample, against the bound.
fn check(syn: &Synaptic, cert: &Contraction, seed: u64) -> f64 {
    let (bs, n) = (syn.w.dims()[0], syn.w.dims()[1]);
    let mut r = rng(seed);
    let mut tightest: f64 = 0.0;
    for i in 0..bs {
        let w: Vec<f64> = syn
            .w
            .get(i)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let rr: Vec<f64> = cert
            .metric
            .get(i)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let l = bound(&w, &rr, n, cert.step[i], cert.factor[i]).unwrap();
        let wt = syn.w.narrow(0, i, 1).unwrap();
        let mut worst: f64 = 0.0;
        for k in 0..6 {
            let b = randn(&mut r, &[1, n], 1.0);
            let scale = [1e-3, 1e-1, 1.0, 3.0, 1e-2, 0.5][k];
            let db = randn(&mut r, &[1, n], scale);
            let x = equilibrium(&wt, &b);
            let x2 = equilibrium(&wt, &(&b + &db).unwrap());
            let dx = (x2 - x)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
                .sqrt();
            let dbn = db
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap()
                .sqrt();
            worst = worst.max(dx / dbn);
        }
        assert!(
            worst <= l.bound() * (1.0 + 1e-6) + 1e-9,
            "sample {i}: {worst} > {:?}",
            l
        );
        tightest = tightest.max(worst / l.bound());
    }
    tightest
}

#[test]
fn random_perturbations_never_exceed_the_bounds() {
    let n = 6;
    for (case, scale) in [0.3, 1.0, 2.0].into_iter().enumerate() {
        let cfg = ParamConfig {
            c: 0.1,
            ..Default::default()
        };
        let syn =
            synaptic_matrix_with_ops(&free_vars(&mut rng(10 + case as u64), 6, n, scale), &cfg)
                .unwrap();
        let cert = Contraction::damped(&syn, 0.1).unwrap();
        let t = check(&syn, &cert, 20 + case as u64);
        let dcfg = ParamConfig {
            time: TimeDomain::Discrete,
            rho: 0.8,
            ..Default::default()
        };
        let mut r = rng(30 + case as u64);
        let dsyn = discrete_synaptic(
            &DiscreteFreeVariables {
                d: randn(&mut r, &[6, n], 0.5),
                k: randn(&mut r, &[6, n, n], scale),
                l: randn(&mut r, &[6, n, n], scale),
            },
            &dcfg,
        )
        .unwrap();
        let dcert = Contraction::discrete(&dsyn, 0.8).unwrap();
        let td = check(&dsyn, &dcert, 40 + case as u64);
        eprintln!("scale {scale}: largest measured / bound: continuous {t:.3}, discrete {td:.3}");
        assert!(t > 0.0 && td > 0.0);
    }
    let _ = (DType::F64, Device::Cpu);
}

#[test]
fn the_diagonal_stability_sdp_at_n_32_finds_a_bound_within_a_time_budget() {
    // The bound must exist and hold its exact recheck (which `diagonal_stability_bound`
    // does itself), well within a budget that only a hang or an order-of-magnitude
    // regression can exceed (measured: tens of ms per matrix on a 2-core CI machine).
    let n = 32;
    let cfg = ParamConfig {
        time: TimeDomain::Discrete,
        rho: 0.9,
        ..Default::default()
    };
    let mut r = rng(77);
    let syn = discrete_synaptic(
        &DiscreteFreeVariables {
            d: randn(&mut r, &[4, n], 0.5),
            k: randn(&mut r, &[4, n, n], 0.5),
            l: randn(&mut r, &[4, n, n], 0.5),
        },
        &cfg,
    )
    .unwrap();
    let t = std::time::Instant::now();
    for i in 0..4 {
        let w: Vec<f64> = syn
            .w
            .get(i)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(diagonal_stability_bound(&w, n).unwrap().is_some());
    }
    let per_matrix = t.elapsed().as_secs_f64() / 4.0;
    eprintln!(
        "diagonal-stability bound, n = 32: {:.1} ms per matrix",
        per_matrix * 1e3
    );
    assert!(per_matrix < 5.0, "{per_matrix:.2} s per matrix");
}
