//! The one switch is obeyed inside the library: with `Backend::TensorOps` on the CPU no CPU
//! kernel runs where a tensor-op path exists (the batched solve is Gauss-Jordan, as on every
//! other device, in every parameterization), and `Auto` keeps the kernels.

use candle_core::{DType, Device, Tensor};
use contractive_deq::backend::Backend;
use contractive_deq::linalg::{batched_eye, batched_solve, batched_solve_on, gauss_jordan};
use contractive_deq::parameterization::{for_layer, ParamConfig, TimeDomain};
use contractive_deq::solver::Equilibrium;
use contractive_deq::Activation;

fn randn(seed: u64, shape: &[usize], scale: f64) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut r = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n).map(|_| scale * (r.random::<f64>() - 0.5)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn bits(t: &Tensor) -> Vec<u64> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn the_batched_solve_follows_the_backend() {
    let (b, n) = (3, 7);
    let a = (batched_eye(b, n, DType::F64, &Device::Cpu).unwrap() * 3.0)
        .unwrap()
        .add(&randn(1, &[b, n, n], 1.0))
        .unwrap();
    let r = randn(2, &[b, n, 2], 1.0);
    let ops = batched_solve_on(&a, &r, Backend::TensorOps).unwrap();
    let kernel = batched_solve_on(&a, &r, Backend::Auto).unwrap();
    assert_eq!(bits(&ops), bits(&gauss_jordan(&a, &r).unwrap()));
    assert_eq!(bits(&kernel), bits(&batched_solve(&a, &r).unwrap()));
    // Two different algorithms: the same solution, not the same rounding.
    assert_ne!(bits(&ops), bits(&kernel));
    let d = (&ops - &kernel).unwrap().abs().unwrap().max_all().unwrap();
    assert!(d.to_scalar::<f64>().unwrap() < 1e-12);
}

#[test]
fn every_parameterization_solves_on_the_callers_backend() {
    // The discrete form's solve, and the continuous (Cayley) form: with TensorOps the tensor
    // ops with Gauss-Jordan, with Auto the LU kernel (discrete) or the fused CPU kernel
    // (continuous): the same W up to rounding, from different arithmetic.
    let (b, n) = (2, 6);
    for (time, names) in [
        (TimeDomain::Discrete, 2usize),
        (TimeDomain::Continuous, 3usize),
    ] {
        let cfg = ParamConfig {
            time,
            rho: 0.9,
            ..Default::default()
        };
        let p = for_layer(&cfg);
        assert_eq!(p.matrix_names().len(), names, "{time:?}");
        let d = randn(3, &[b, n], 0.5);
        let mats: Vec<Tensor> = (0..names)
            .map(|i| randn(10 + i as u64, &[b, n, n], 1.0))
            .collect();
        let ops = p.synaptic(Some(&d), &mats, Backend::TensorOps).unwrap();
        let auto = p.synaptic(Some(&d), &mats, Backend::Auto).unwrap();
        let diff = (&ops.w - &auto.w)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(diff.to_scalar::<f64>().unwrap() < 1e-10, "{time:?}");
        if time == TimeDomain::Discrete {
            assert_ne!(
                bits(&ops.w),
                bits(&auto.w),
                "{time:?}: the same solve ran twice"
            );
        }
    }
}

#[test]
fn a_problem_is_checked_and_solved_on_its_backend() {
    let w = randn(4, &[2, 3, 3], 0.2);
    let b = randn(5, &[2, 3], 1.0);
    let p =
        Equilibrium::new_on(w.clone(), b.clone(), Activation::Relu, Backend::TensorOps).unwrap();
    assert_eq!(p.backend, Backend::TensorOps);
    assert_eq!(
        Equilibrium::new(w, b.clone(), Activation::Relu)
            .unwrap()
            .backend,
        Backend::default()
    );
    // A NaN is found on either path.
    let bad = (randn(6, &[2, 3, 3], 0.2) / 0.0).unwrap();
    for backend in [Backend::Auto, Backend::TensorOps] {
        assert!(Equilibrium::new_on(bad.clone(), b.clone(), Activation::Relu, backend).is_err());
    }
}
