//! The reference classifier: the fast CPU path (trunk, hypernetwork and parameterization
//! kernels) and candle's tensor-op path (the one other devices run) agree in values,
//! gradients and running statistics; parameter counts match the reference.

mod common;

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use common::{max_abs, max_abs_diff, randn, rng, sorted_vars};
use contractive_deq::model::{
    parameter_count, seeded_init, ClassifierConfig, ImplicitClassifier, Mode,
};
use contractive_deq::Backend;
use contractive_deq::{DeqConfig, SolverConfig};

fn build(
    fast: bool,
    in_channels: usize,
    features: usize,
) -> (VarMap, ImplicitClassifier, ClassifierConfig) {
    let cfg = ClassifierConfig {
        in_channels,
        features,
        backend: if fast {
            Backend::Auto
        } else {
            Backend::TensorOps
        },
        deq: DeqConfig {
            solver: SolverConfig {
                tol: 1e-12,
                max_iter: 300,
                stall_patience: 0,
                ..Default::default()
            },
            init_scale: 0.3,
            backend: if fast {
                Backend::Auto
            } else {
                Backend::TensorOps
            },
            ..Default::default()
        },
        ..Default::default()
    };
    let vm = VarMap::new();
    let model = ImplicitClassifier::new(
        cfg.clone(),
        VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu),
    )
    .unwrap();
    seeded_init(&vm, 7, &cfg).unwrap();
    (vm, model, cfg)
}

#[test]
fn reference_parameter_counts() {
    let (vm, _, _) = build(true, 1, 24);
    assert_eq!(parameter_count(&vm), 89_474);
    let (vm, _, _) = build(true, 3, 64);
    assert_eq!(parameter_count(&vm), 134_250);
}

#[test]
fn fast_and_generic_paths_agree() {
    let (vf, mf, _) = build(true, 3, 16);
    let (vg, mg, _) = build(false, 3, 16);
    let x = randn(&mut rng(3), &[4, 3, 32, 32], 1.0);
    let labels = candle_core::Tensor::new(&[1u32, 0, 3, 9], &Device::Cpu).unwrap();
    for mode in [Mode::train(11), Mode::Eval] {
        let of = mf.forward_mode(&x, mode).unwrap();
        let og = mg.forward_mode(&x, mode).unwrap();
        let d = max_abs_diff(&of.logits, &og.logits);
        assert!(d < 1e-9, "{mode:?}: logits differ by {d}");
        if mode.is_train() {
            let gf = candle_nn::loss::cross_entropy(&of.logits, &labels)
                .unwrap()
                .backward()
                .unwrap();
            let gg = candle_nn::loss::cross_entropy(&og.logits, &labels)
                .unwrap()
                .backward()
                .unwrap();
            for ((name, a), (_, b)) in sorted_vars(&vf).iter().zip(sorted_vars(&vg).iter()) {
                match (gf.get(a.as_tensor()), gg.get(b.as_tensor())) {
                    (Some(ga), Some(gb)) => {
                        let scale = max_abs(gb).max(1e-12);
                        // Conv biases before batch norm have a zero gradient in exact arithmetic:
                        // compare those absolutely.
                        let d = max_abs_diff(ga, gb);
                        assert!(
                            d / scale < 1e-7 || d < 1e-12,
                            "gradient of {name} differs by {d} (scale {scale})"
                        );
                    }
                    (None, None) => assert!(name.contains("running_"), "no gradient for {name}"),
                    _ => panic!("{name}: gradient on one path only"),
                }
            }
        }
        // Running statistics move identically (train) and stay put (eval).
        for ((name, a), (_, b)) in sorted_vars(&vf).iter().zip(sorted_vars(&vg).iter()) {
            if name.contains("running_") {
                assert!(max_abs_diff(a.as_tensor(), b.as_tensor()) < 1e-12, "{name}");
            }
        }
    }
    let rv = sorted_vars(&vf)
        .into_iter()
        .find(|(n, _)| n.ends_with("bn1.running_var"))
        .unwrap()
        .1;
    assert!(
        rv.as_tensor()
            .to_vec1::<f64>()
            .unwrap()
            .iter()
            .any(|v| (v - 1.0).abs() > 1e-6),
        "the running variance was updated"
    );
}
