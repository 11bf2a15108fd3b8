//! The Jacobian-free and phantom gradients on the committed trained discrete-time model
//! (f64): the adjoint's true error against the implicit one, in the certificate's dual
//! norm, is never above the a-priori bound or the proven bound each sample reports.

mod common;

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use common::{mnist, root};
use contractive_deq::implicit::ImplicitGrad;
use contractive_deq::linalg::batched_solve;
use contractive_deq::model::Mode;
use contractive_deq::phantom::{apriori_bound, PhantomConfig};
use contractive_deq::solver::{solve, Equilibrium, SolverConfig, SolverKind};
use contractive_deq::{Activation, GradientMode};

fn dual_norms(r: &Tensor, v: &Tensor) -> Vec<f64> {
    let rt = r.transpose(1, 2).unwrap().contiguous().unwrap();
    let y = batched_solve(&rt, &v.unsqueeze(2).unwrap())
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

#[test]
fn the_trained_models_approximate_adjoints_stay_within_their_bounds() {
    let dev = Device::Cpu;
    let split =
        contractive_deq_datasets::load(contractive_deq_datasets::Kind::Mnist, &mnist()).unwrap();
    let l =
        contractive_deq_train::checkpoint::load(&root().join("results/mnist-discrete/best"), &dev)
            .unwrap();
    let (_vm, model) = contractive_deq_train::checkpoint::to_f64(&l, &dev).unwrap();
    let b = contractive_deq_train::data::batcher(&l.config, Arc::new(split.test.clone()), false)
        .unwrap();
    let batch = b.epoch(0, 0, &dev).next().unwrap().unwrap();
    let images = batch
        .images
        .narrow(0, 0, 32)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap();
    let out = model.forward_mode(&images, Mode::Eval).unwrap();
    let (syn, bias) = model.deq().synaptic(&out.features).unwrap();
    let cert =
        contractive_deq::layers::deq::contraction(&syn, &model.deq().config().param).unwrap();
    let (w, bias) = (syn.w.detach(), bias.detach());
    let act = Activation::Relu;
    let prob = Equilibrium::new(w.clone(), bias.clone(), act).unwrap();
    let tight = SolverConfig {
        method: SolverKind::Anderson,
        tol: 1e-13,
        max_iter: 3000,
        stall_patience: 0,
        ..Default::default()
    };
    let (x, st) = solve(&prob, &tight, None).unwrap();
    assert_eq!(st.converged_fraction(), 1.0);
    // The gradient of the cross-entropy at the equilibrium, through the head.
    let xv = candle_core::Var::from_tensor(&x).unwrap();
    let logits = model.head_forward(xv.as_tensor()).unwrap();
    let labels = batch.labels.narrow(0, 0, 32).unwrap();
    let loss = candle_nn::loss::cross_entropy(&logits, &labels).unwrap();
    let g = loss
        .backward()
        .unwrap()
        .get(xv.as_tensor())
        .unwrap()
        .clone();
    let exact =
        ImplicitGrad::new(act, GradientMode::ImplicitDirect, SolverConfig::default()).unwrap();
    let (ustar, _) = exact.adjoint(&w, &bias, &x, &g).unwrap();
    let size = dual_norms(&cert.metric, &ustar);
    let mut worst: f64 = 0.0;
    for cfg in [
        PhantomConfig::JACOBIAN_FREE,
        PhantomConfig {
            steps: 3,
            damping: 1.0,
        },
        PhantomConfig {
            steps: 10,
            damping: 0.7,
        },
    ] {
        let mode = if cfg == PhantomConfig::JACOBIAN_FREE {
            GradientMode::JacobianFree
        } else {
            GradientMode::Phantom
        };
        let op = ImplicitGrad::new(act, mode, SolverConfig::default())
            .unwrap()
            .with_phantom(cfg)
            .unwrap()
            .with_contraction(cert.clone());
        let (uk, _) = op.adjoint(&w, &bias, &x, &g).unwrap();
        let stats = op.report().stats().unwrap();
        let err = dual_norms(&cert.metric, &(&ustar - &uk).unwrap());
        let used = dual_norms(&cert.metric, &uk);
        for s in 0..err.len() {
            if size[s] == 0.0 {
                continue;
            }
            let apriori = apriori_bound(cert.step[s], cert.factor[s], &cfg);
            assert!(err[s] <= apriori * size[s], "{cfg:?} sample {s}: a priori");
            assert!(
                err[s] <= stats.error_bound[s] * used[s],
                "{cfg:?} sample {s}: proven"
            );
            worst = worst.max(err[s] / size[s] / apriori);
        }
    }
    // Measured: the trained W(u) contract faster than rho in the directions g takes.
    assert!(worst > 0.0 && worst <= 1.0, "{worst}");
}
