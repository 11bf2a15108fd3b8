//! The Lipschitz bounds of `cdeq certify --lipschitz` on the committed trained checkpoints:
//! random perturbations of each sample's bias B(u) never move its equilibrium by more than
//! the bound allows, and the report carries the bounds.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{cdeq, mnist, root, s, stderr};
use contractive_deq::model::Mode;
use contractive_deq::solver::{solve, Equilibrium, SolverConfig, SolverKind};
use rand::{Rng, SeedableRng};
use std::sync::Arc;

/// A standard normal draw (Box-Muller).
fn rand_distr_normal(g: &mut impl Rng) -> f64 {
    let (u1, u2): (f64, f64) = (g.random_range(f64::EPSILON..1.0), g.random());
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn norm(t: &Tensor) -> f64 {
    t.sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
        .sqrt()
}

#[test]
fn perturbations_of_trained_models_stay_within_their_bounds() {
    let dev = Device::Cpu;
    let split =
        contractive_deq_datasets::load(contractive_deq_datasets::Kind::Mnist, &mnist()).unwrap();
    for ck in ["results/mnist/best", "results/mnist-discrete/best"] {
        let l = contractive_deq_train::checkpoint::load(&root().join(ck), &dev).unwrap();
        let (_vm, model) = contractive_deq_train::checkpoint::to_f64(&l, &dev).unwrap();
        let b =
            contractive_deq_train::data::batcher(&l.config, Arc::new(split.test.clone()), false)
                .unwrap();
        let batch = b.epoch(0, 0, &dev).next().unwrap().unwrap();
        let images = batch
            .images
            .narrow(0, 0, 4)
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap();
        let out = model.forward_mode(&images, Mode::Eval).unwrap();
        let (syn, bias) = model.deq().synaptic(&out.features).unwrap();
        let cert =
            contractive_deq::layers::deq::contraction(&syn, &model.deq().config().param).unwrap();
        let n = syn.w.dims()[1];
        let cfg = SolverConfig {
            method: SolverKind::Anderson,
            tol: 1e-12,
            max_iter: 3000,
            stall_patience: 0,
            ..Default::default()
        };
        let mut worst_ratio: f64 = 0.0;
        for i in 0..4 {
            let w: Vec<f64> = syn
                .w
                .get(i)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let r: Vec<f64> = cert
                .metric
                .get(i)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let bound = contractive_deq::lipschitz::bound(&w, &r, n, cert.step[i], cert.factor[i])
                .unwrap()
                .bound();
            let wi = syn.w.narrow(0, i, 1).unwrap();
            let bi = bias.narrow(0, i, 1).unwrap();
            let (x, st) = solve(
                &Equilibrium::new(wi.clone(), bi.clone(), contractive_deq::Activation::Relu)
                    .unwrap(),
                &cfg,
                None,
            )
            .unwrap();
            assert_eq!(st.converged_fraction(), 1.0);
            for (k, scale) in [1e-3, 1e-2, 0.1, 1.0].into_iter().enumerate() {
                // Seeded per sample and scale, so that a failure can be replayed.
                let mut g = rand::rngs::StdRng::seed_from_u64((i * 4 + k) as u64);
                let v: Vec<f64> = (0..n).map(|_| scale * rand_distr_normal(&mut g)).collect();
                let db = Tensor::from_vec(v, (1, n), &dev).unwrap();
                let (x2, st) = solve(
                    &Equilibrium::new(
                        wi.clone(),
                        (&bi + &db).unwrap(),
                        contractive_deq::Activation::Relu,
                    )
                    .unwrap(),
                    &cfg,
                    None,
                )
                .unwrap();
                assert_eq!(st.converged_fraction(), 1.0);
                let ratio = norm(&(x2 - &x).unwrap()) / norm(&db);
                assert!(
                    ratio <= bound * (1.0 + 1e-6),
                    "{ck} sample {i} perturbation {k}: {ratio} > {bound}"
                );
                worst_ratio = worst_ratio.max(ratio / bound);
            }
        }
        eprintln!("{ck}: largest measured / bound {worst_ratio:.3}");
    }
}

#[test]
fn certify_reports_the_bounds() {
    let o = cdeq(&[
        "certify",
        "--checkpoint",
        s(&root().join("results/mnist-discrete/best")),
        "--data-dir",
        s(&mnist()),
        "--limit",
        "8",
        "--lipschitz",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let l = &v["lipschitz"];
    assert_eq!(l["diagonally_stable"], 8);
    let (lo, hi) = (
        l["bound"]["min"].as_f64().unwrap(),
        l["bound"]["max"].as_f64().unwrap(),
    );
    assert!(lo >= 1.0 && hi.is_finite() && lo <= hi, "{l}");
    assert!(l["bound"]["median"].as_f64().unwrap() <= l["contraction"]["median"].as_f64().unwrap());
}
