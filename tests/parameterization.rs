//! The fused CPU parameterization kernel against the tensor-op path: W, R, q and the
//! gradients of a loss on W with respect to d, Z, Y, V, in f64 and f32, for both diagonal
//! maps, bounded and unbounded R, the sizes with compiled-in loops (8, 16, 32) and others,
//! and a skew-dominant M whose inversion must exchange rows.

mod common;

use candle_core::{DType, Tensor, Var};
use common::{free_vars, max_abs, max_abs_diff, randn, rng};
use contractive_deq::parameterization::{
    synaptic_matrix, synaptic_matrix_with_ops, DiagonalMap, FreeVariables, ParamConfig,
};
use contractive_deq::Backend;

fn relative(a: &Tensor, b: &Tensor) -> f64 {
    max_abs_diff(a, b) / max_abs(b).max(1e-12)
}

#[test]
fn fused_parameterization_matches_the_tensor_ops() {
    let configs = [
        ParamConfig::default(),
        ParamConfig {
            c: 0.3,
            r_max: f64::INFINITY,
            ..Default::default()
        },
        ParamConfig {
            c: 0.001,
            diagonal: DiagonalMap::Clamped { floor: 1e-3 },
            r_max: 2.0,
            ..Default::default()
        },
    ];
    // (batch, n, scale of Y): a large Y makes the skew part of M dominate its diagonal, so
    // that the kernel's Gauss-Jordan inversion pivots.
    let cases = [
        (3usize, 5usize, 1.0),
        (4, 32, 1.0),
        (1, 1, 1.0),
        (2, 8, 1.0),
        (2, 16, 1.0),
        (2, 33, 1.0),
        (3, 5, 40.0),
        (2, 32, 40.0),
    ];
    for (ci, cfg) in configs.iter().enumerate() {
        for (b, n, y_scale) in cases {
            for dtype in [DType::F64, DType::F32] {
                let mut r = rng(100 + ci as u64 * 10 + n as u64);
                let mut f = free_vars(&mut r, b, n, 0.7);
                f.y = (f.y * y_scale).unwrap();
                let weights = randn(&mut r, &[b, n, n], 1.0).to_dtype(dtype).unwrap();
                let vars: Vec<Var> = [&f.d, &f.z, &f.y, &f.v]
                    .iter()
                    .map(|t| Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap())
                    .collect();
                let free = FreeVariables {
                    d: vars[0].as_tensor().clone(),
                    z: vars[1].as_tensor().clone(),
                    y: vars[2].as_tensor().clone(),
                    v: vars[3].as_tensor().clone(),
                };
                let fast = synaptic_matrix(&free, cfg).unwrap();
                let slow = synaptic_matrix_with_ops(&free, cfg).unwrap();
                let tol = if dtype == DType::F64 { 1e-11 } else { 2e-5 };
                let what = format!("config {ci}, b={b}, n={n}, Y x{y_scale}, {dtype:?}");
                assert!(relative(&fast.w, &slow.w) < tol, "W: {what}");
                assert!(relative(&fast.r, &slow.r) < tol, "R: {what}");
                assert!(relative(&fast.q, &slow.q) < tol, "q: {what}");
                let grads = |w: &Tensor| {
                    let g = (w * &weights)
                        .unwrap()
                        .sum_all()
                        .unwrap()
                        .backward()
                        .unwrap();
                    vars.iter()
                        .map(|v| g.get(v.as_tensor()).unwrap().clone())
                        .collect::<Vec<_>>()
                };
                for (name, (a, e)) in ["d", "Z", "Y", "V"]
                    .iter()
                    .zip(grads(&fast.w).iter().zip(&grads(&slow.w)))
                {
                    let gtol = if dtype == DType::F64 { 1e-9 } else { 1e-3 };
                    assert!(
                        relative(a, e) < gtol,
                        "dL/d{name}: {what}: {}",
                        relative(a, e)
                    );
                }
            }
        }
    }
}

#[test]
fn fused_parameterization_reports_non_finite_inputs() {
    let mut r = rng(7);
    let mut f = free_vars(&mut r, 2, 4, 1.0);
    let mut z = f.z.to_vec3::<f64>().unwrap();
    z[1][2][3] = f64::NAN;
    f.z = Tensor::new(z, &candle_core::Device::Cpu).unwrap();
    let err = synaptic_matrix(&f, &ParamConfig::default())
        .unwrap_err()
        .to_string();
    assert!(err.contains("sample 1"), "{err}");
}

#[test]
fn fused_hypernetworks_match_the_candle_mlps() {
    use candle_nn::{VarBuilder, VarMap};
    use contractive_deq::{ContractiveDeq, DeqConfig};
    for (hidden, n, input) in [
        (vec![16, 16], 6usize, 24usize),
        (vec![3, 5, 2], 4, 7),
        (vec![], 3, 5),
    ] {
        let mut runs = Vec::new();
        for fast in [true, false] {
            let vm = VarMap::new();
            let vb = VarBuilder::from_varmap(&vm, DType::F64, &candle_core::Device::Cpu);
            let cfg = DeqConfig {
                n,
                hidden: hidden.clone(),
                backend: if fast {
                    Backend::Auto
                } else {
                    Backend::TensorOps
                },
                ..Default::default()
            };
            let deq = ContractiveDeq::new(input, cfg, vb).unwrap();
            let vars = common::sorted_vars(&vm);
            for (i, (_, v)) in vars.iter().enumerate() {
                v.set(&randn(&mut rng(300 + i as u64), v.dims(), 0.4))
                    .unwrap();
            }
            let u = randn(&mut rng(9), &[5, input], 1.0);
            let (syn, b) = deq.synaptic(&u).unwrap();
            let wts = randn(&mut rng(10), &[5, n, n], 1.0);
            let loss = ((&syn.w * &wts).unwrap().sum_all().unwrap()
                + (b.sqr().unwrap().sum_all().unwrap()))
            .unwrap();
            let g = loss.backward().unwrap();
            let grads: Vec<(String, Tensor)> = vars
                .iter()
                .map(|(name, v)| (name.clone(), g.get(v.as_tensor()).unwrap().clone()))
                .collect();
            runs.push((syn.w, b, grads));
        }
        let what = format!("hidden {hidden:?}, n {n}, input {input}");
        assert!(relative(&runs[0].0, &runs[1].0) < 1e-12, "W: {what}");
        assert!(relative(&runs[0].1, &runs[1].1) < 1e-12, "B: {what}");
        for ((name, a), (_, e)) in runs[0].2.iter().zip(&runs[1].2) {
            assert!(
                relative(a, e) < 1e-9,
                "dL/d{name}: {what}: {}",
                relative(a, e)
            );
        }
    }
}

#[test]
fn a_backward_after_an_eval_forward_recomputes_the_same_gradients() {
    // In eval mode the parameterization kernel keeps nothing for a backward; one that comes
    // anyway (e.g. an attack on a trained model) must recompute the intermediates exactly.
    use candle_nn::{VarBuilder, VarMap};
    use contractive_deq::{ContractiveDeq, DeqConfig};
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, &candle_core::Device::Cpu);
    let deq = ContractiveDeq::new(
        7,
        DeqConfig {
            n: 6,
            init_scale: 0.3,
            ..Default::default()
        },
        vb,
    )
    .unwrap();
    let vars = common::sorted_vars(&vm);
    let u = randn(&mut rng(21), &[4, 7], 1.0);
    let grads = |train: bool| {
        let x = deq.forward_t(&u, train).unwrap().x;
        let g = x.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        vars.iter()
            .map(|(_, v)| g.get(v.as_tensor()).unwrap().clone())
            .collect::<Vec<_>>()
    };
    let (train, eval) = (grads(true), grads(false));
    for ((name, _), (a, e)) in vars.iter().zip(train.iter().zip(&eval)) {
        assert!(max_abs(a) > 0.0, "dL/d{name} is zero");
        assert!(relative(e, a) < 1e-12, "dL/d{name}: {}", relative(e, a));
    }
}

#[test]
fn an_unconstrained_w_comes_straight_from_its_network_and_refuses_certified_solvers() {
    use candle_nn::{VarBuilder, VarMap};
    use contractive_deq::{ContractiveDeq, DeqConfig, GradientMode, StaticContractiveDeq};
    let dev = candle_core::Device::Cpu;
    let param = ParamConfig {
        time: contractive_deq::parameterization::TimeDomain::Unconstrained,
        ..Default::default()
    };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, candle_core::DType::F32, &dev);
    let cfg = DeqConfig {
        n: 5,
        param,
        init_scale: 1.0,
        ..Default::default()
    };
    let deq = ContractiveDeq::new(7, cfg.clone(), vb).unwrap();
    // One network for W ("w"), one for B ("b"); none for q.
    let names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    assert!(names.iter().any(|k| k.starts_with("w.")), "{names:?}");
    assert!(!names.iter().any(|k| k.starts_with("q.")), "{names:?}");
    let u = candle_core::Tensor::randn(0f32, 1.0, (3, 7), &dev).unwrap();
    let (syn, b) = deq.synaptic(&u).unwrap();
    assert_eq!(syn.w.dims(), &[3, 5, 5]);
    assert_eq!(b.dims(), &[3, 5]);
    assert_eq!(deq.forward_t(&u, false).unwrap().x.dims(), &[3, 5]);
    // No certificate: the certified solver, its gradient and the static layer are refused.
    let certified = DeqConfig {
        gradient: GradientMode::ImplicitCertified,
        ..cfg.clone()
    };
    let e = certified.validate().unwrap_err().to_string();
    assert!(e.contains("time") && e.contains("none"), "{e}");
    let vm2 = VarMap::new();
    let vb2 = VarBuilder::from_varmap(&vm2, candle_core::DType::F32, &dev);
    assert!(StaticContractiveDeq::new(7, cfg, vb2).is_err());
}
