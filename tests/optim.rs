//! Optimizers and schedules against hand-computed references.

use candle_core::{DType, Device, Tensor, Var};
use contractive_deq::optim::schedule::Schedule;
use contractive_deq::optim::{clip_scale, Optimizer, OptimizerConfig};
use contractive_deq::Backend;

/// Runs `steps` updates of L = 0.5 * sum(w * x^2) from x0 and returns the trajectory of x[0].
fn run(cfg: OptimizerConfig, steps: usize, lr: f64) -> Vec<f64> {
    let x = Var::from_tensor(&Tensor::new(&[1.0f64, -2.0], &Device::Cpu).unwrap()).unwrap();
    let wts = Tensor::new(&[1.0f64, 3.0], &Device::Cpu).unwrap();
    let mut opt = Optimizer::new(cfg, vec![("x".into(), x.clone())]).unwrap();
    let mut out = Vec::new();
    for _ in 0..steps {
        let loss = (x.as_tensor().sqr().unwrap() * &wts)
            .unwrap()
            .sum_all()
            .unwrap()
            .affine(0.5, 0.0)
            .unwrap();
        let g = loss.backward().unwrap();
        opt.step(&g, lr, 1.0).unwrap();
        out.push(x.as_tensor().to_vec1::<f64>().unwrap()[0]);
    }
    out
}

#[test]
fn adam_matches_the_textbook_update() {
    let (b1, b2, eps, lr) = (0.9, 0.999, 1e-8, 0.1);
    let got = run(
        OptimizerConfig::Adam {
            lr,
            beta1: b1,
            beta2: b2,
            eps,
            weight_decay: 0.0,
        },
        5,
        lr,
    );
    // Scalar reference for x[0] with gradient x (weight 1).
    let (mut x, mut m, mut v) = (1.0f64, 0.0, 0.0);
    for (t, g_x) in got.iter().enumerate() {
        let g = x;
        m = b1 * m + (1.0 - b1) * g;
        v = b2 * v + (1.0 - b2) * g * g;
        let (mh, vh) = (
            m / (1.0 - b1.powi(t as i32 + 1)),
            v / (1.0 - b2.powi(t as i32 + 1)),
        );
        x -= lr * mh / (vh.sqrt() + eps);
        assert!((x - g_x).abs() < 1e-12, "step {t}: {x} vs {g_x}");
    }
}

#[test]
fn sgd_momentum_and_weight_decay_match_pytorch_convention() {
    let (lr, mu, wd) = (0.05, 0.9, 0.01);
    let got = run(
        OptimizerConfig::Sgd {
            lr,
            momentum: mu,
            weight_decay: wd,
            nesterov: false,
        },
        6,
        lr,
    );
    let (mut x, mut buf) = (1.0f64, None::<f64>);
    for (t, g_x) in got.iter().enumerate() {
        let g = x + wd * x;
        let b = match buf {
            Some(b) => mu * b + g,
            None => g,
        };
        buf = Some(b);
        x -= lr * b;
        assert!((x - g_x).abs() < 1e-12, "step {t}: {x} vs {g_x}");
    }
}

#[test]
fn optimizer_state_round_trips() {
    let cfg = OptimizerConfig::AdamW {
        lr: 0.01,
        beta1: 0.9,
        beta2: 0.99,
        eps: 1e-8,
        weight_decay: 0.1,
    };
    let x = Var::from_tensor(&Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap()).unwrap();
    let mut a = Optimizer::new(cfg, vec![("x".into(), x.clone())]).unwrap();
    let g = (x.as_tensor().sqr().unwrap().sum_all().unwrap())
        .backward()
        .unwrap();
    a.step(&g, 0.01, 1.0).unwrap();
    let mut b = Optimizer::new(cfg, vec![("x".into(), x.clone())]).unwrap();
    b.load_state(&a.state().unwrap(), a.step).unwrap();
    assert_eq!(b.step, 1);
    assert_eq!(
        b.state().unwrap()["m.x"].to_vec1::<f32>().unwrap(),
        a.state().unwrap()["m.x"].to_vec1::<f32>().unwrap()
    );
    let bad = [(
        "m.x".to_string(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    )]
    .into_iter()
    .collect();
    assert!(b.load_state(&bad, 1).is_err());
}

#[test]
fn schedules_hit_their_endpoints() {
    let oc = Schedule::OneCycle {
        max_lr: 1e-2,
        peak_fraction: 30.0 / 65.0,
        final_lr: 1e-3,
    };
    let total = 6500;
    assert!((oc.lr(1e-3, 0, 0, total) - 1e-3).abs() < 1e-15);
    let peak = ((total - 1) as f64 * 30.0 / 65.0).round() as usize;
    assert!((oc.lr(1e-3, peak, 0, total) - 1e-2).abs() < 1e-5);
    assert!((oc.lr(1e-3, total - 1, 0, total) - 1e-3).abs() < 1e-12);
    let st = Schedule::Step {
        step_size: 10,
        gamma: 0.5,
    };
    assert_eq!(st.lr(1e-3, 0, 9, 1), 1e-3);
    assert_eq!(st.lr(1e-3, 0, 10, 1), 5e-4);
    assert_eq!(st.lr(1e-3, 0, 20, 1), 2.5e-4);
    let cos = Schedule::Cosine { min_lr: 0.0 };
    assert!((cos.lr(1.0, 50, 0, 101) - 0.5).abs() < 1e-12);
    assert!(Schedule::OneCycle {
        max_lr: 1.0,
        peak_fraction: 1.5,
        final_lr: 1.0
    }
    .validate()
    .is_err());
    assert_eq!(clip_scale(0.5, Some(1.0)), 1.0);
    assert!((clip_scale(4.0, Some(1.0)) - 0.25).abs() < 1e-6);
}

#[test]
fn optimizer_state_holds_no_graph() {
    // A gradient computed through a variable carries that step's graph; the optimizer state
    // must not keep it (it did once, and a CIFAR-10 run grew to 24 GB and was OOM-killed).
    for cfg in [
        OptimizerConfig::Adam {
            lr: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        },
        OptimizerConfig::Sgd {
            lr: 0.01,
            momentum: 0.9,
            weight_decay: 5e-4,
            nesterov: false,
        },
    ] {
        let x = Var::from_tensor(&Tensor::new(&[1.0f64, -2.0], &Device::Cpu).unwrap()).unwrap();
        let y = Var::from_tensor(&Tensor::new(&[0.5f64, 0.5], &Device::Cpu).unwrap()).unwrap();
        let mut opt =
            Optimizer::new(cfg, vec![("x".into(), x.clone()), ("y".into(), y.clone())]).unwrap();
        for _ in 0..3 {
            // d/dx (x * y)^2 = 2 x y^2 is computed from y, which tracks gradients.
            let loss = (x.as_tensor() * y.as_tensor())
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap();
            let g = loss.backward().unwrap();
            assert!(
                g.get(x.as_tensor()).unwrap().track_op(),
                "the test needs a gradient that carries a graph"
            );
            opt.step(&g, 0.01, 0.5).unwrap();
        }
        for (name, t) in opt.state().unwrap() {
            assert!(!t.track_op(), "{name} keeps a graph");
        }
        assert!(!x.as_tensor().track_op() || x.as_tensor().is_variable());
    }
}

/// The CPU fast path (in-place updates) and candle's tensor ops (the general path) give the
/// same trajectory, for every optimizer, with clipping and weight decay, in f32 and f64,
/// and the same state; a state handed out is a copy that later steps do not change.
#[test]
fn host_kernels_match_the_tensor_path() {
    let cfgs = [
        OptimizerConfig::Adam {
            lr: 0.01,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
            weight_decay: 0.01,
        },
        OptimizerConfig::AdamW {
            lr: 0.01,
            beta1: 0.8,
            beta2: 0.999,
            eps: 1e-6,
            weight_decay: 0.1,
        },
        OptimizerConfig::Sgd {
            lr: 0.05,
            momentum: 0.9,
            weight_decay: 5e-4,
            nesterov: false,
        },
        OptimizerConfig::Sgd {
            lr: 0.05,
            momentum: 0.5,
            weight_decay: 0.0,
            nesterov: true,
        },
        OptimizerConfig::Sgd {
            lr: 0.05,
            momentum: 0.0,
            weight_decay: 1e-3,
            nesterov: false,
        },
    ];
    for cfg in cfgs {
        for dtype in [DType::F64, DType::F32] {
            let tol = if dtype == DType::F64 { 1e-14 } else { 1e-6 };
            let init = Tensor::new(&[[0.3f64, -1.2, 2.0], [0.7, -0.1, 0.05]], &Device::Cpu)
                .unwrap()
                .to_dtype(dtype)
                .unwrap();
            let mut runs = Vec::new();
            for host in [true, false] {
                let x = Var::from_tensor(&init).unwrap();
                let mut opt = Optimizer::new(cfg, vec![("x".into(), x.clone())])
                    .unwrap()
                    .with_backend(if host {
                        Backend::Auto
                    } else {
                        Backend::TensorOps
                    });
                let mut snapshot = None;
                for step in 0..6 {
                    // L = sum(x^3 + x^2 / 2): gradients of both signs and sizes.
                    let xt = x.as_tensor();
                    let loss = ((xt.powf(3.0).unwrap() + (xt.sqr().unwrap() * 0.5).unwrap())
                        .unwrap())
                    .sum_all()
                    .unwrap();
                    let g = loss.backward().unwrap();
                    let norm = opt.grad_norm(&g).unwrap();
                    opt.step(&g, 0.02, clip_scale(norm, Some(1.0))).unwrap();
                    if step == 2 {
                        snapshot = Some(opt.state().unwrap());
                    }
                }
                let flat = |t: &Tensor| -> Vec<f64> {
                    t.to_dtype(DType::F64)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1()
                        .unwrap()
                };
                let snap = snapshot.unwrap();
                let now = opt.state().unwrap();
                let mut keys: Vec<_> = now.keys().cloned().collect();
                keys.sort();
                for k in &keys {
                    assert_ne!(
                        flat(&snap[k]),
                        flat(&now[k]),
                        "{cfg:?}: {k} handed out, then changed"
                    );
                }
                runs.push((
                    flat(x.as_tensor()),
                    keys.clone(),
                    keys.iter().map(|k| flat(&now[k])).collect::<Vec<_>>(),
                ));
            }
            let (a, b) = (&runs[0], &runs[1]);
            assert_eq!(a.1, b.1, "{cfg:?}: state names");
            for (u, v) in
                a.0.iter()
                    .zip(&b.0)
                    .chain(a.2.iter().flatten().zip(b.2.iter().flatten()))
            {
                assert!(
                    (u - v).abs() <= tol * (1.0 + v.abs()),
                    "{cfg:?} {dtype:?}: {u} vs {v}"
                );
            }
        }
    }
}
