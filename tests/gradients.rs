//! Gradient checks in f64: the implicit gradient (both backward modes, every forward solver)
//! against central finite differences and against autograd through an unrolled iteration.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use common::{free_vars, randn, rel_err, rng};
use contractive_deq::implicit::ImplicitGrad;
use contractive_deq::linalg::batched_solve;
use contractive_deq::parameterization::{synaptic_matrix, FreeVariables, ParamConfig};
use contractive_deq::solver::{solve, Equilibrium, SolverConfig, SolverKind};
use contractive_deq::{Activation, ContractiveDeq, DeqConfig, GradientMode};

const PARAM: ParamConfig = ParamConfig {
    time: contractive_deq::parameterization::TimeDomain::Continuous,
    rho: 0.9,
    s_form: contractive_deq::parameterization::SForm::Cayley,
    p_form: contractive_deq::parameterization::PForm::Square,
    c: 0.3,
    eps: 1e-3,
    diagonal: contractive_deq::DiagonalMap::Exp { bound: 3.0 },
    r_max: 4.0,
    margin: 0.0,
    p_floor: 0.0,
};

fn tight(method: SolverKind) -> SolverConfig {
    SolverConfig {
        method,
        max_iter: 20000,
        tol: 1e-13,
        damping: if method == SolverKind::ForwardIteration {
            0.05
        } else {
            1.0
        },
        stall_patience: 0,
        ..Default::default()
    }
}

struct Problem {
    vars: Vec<Var>, // d, z, y, v, b
    weights: Tensor,
    activation: Activation,
}

impl Problem {
    fn new(seed: u64, b: usize, n: usize, activation: Activation) -> Self {
        let mut r = rng(seed);
        let f = free_vars(&mut r, b, n, 0.4);
        let bias = randn(&mut r, &[b, n], 1.0);
        let weights = randn(&mut r, &[b, n], 1.0);
        let vars = [f.d, f.z, f.y, f.v, bias]
            .iter()
            .map(|t| Var::from_tensor(t).unwrap())
            .collect();
        Problem {
            vars,
            weights,
            activation,
        }
    }

    fn free(&self) -> (FreeVariables, Tensor) {
        let t: Vec<Tensor> = self.vars.iter().map(|v| v.as_tensor().clone()).collect();
        (
            FreeVariables {
                d: t[0].clone(),
                z: t[1].clone(),
                y: t[2].clone(),
                v: t[3].clone(),
            },
            t[4].clone(),
        )
    }

    /// L = sum(weights * x*) with x* found by `solver` (no graph: for finite differences).
    fn loss_value(&self, solver: &SolverConfig) -> f64 {
        let (free, b) = self.free();
        let syn = synaptic_matrix(&free, &PARAM).unwrap();
        let prob = Equilibrium::new(syn.w.detach(), b.detach(), self.activation).unwrap();
        let (x, stats) = solve(&prob, solver, None).unwrap();
        assert_eq!(stats.converged_fraction(), 1.0, "{stats:?}");
        (x * &self.weights)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    }

    /// Analytic gradient of L with respect to all variables, flattened.
    fn implicit_grad(&self, solver: &SolverConfig, mode: GradientMode) -> Vec<f64> {
        let (free, b) = self.free();
        let syn = synaptic_matrix(&free, &PARAM).unwrap();
        let prob = Equilibrium::new(syn.w.detach(), b.detach(), self.activation).unwrap();
        let (xstar, st) = solve(&prob, solver, None).unwrap();
        assert_eq!(st.converged_fraction(), 1.0, "{solver:?}: {st:?}");
        let op = ImplicitGrad::new(
            self.activation,
            mode,
            SolverConfig {
                tol: 1e-14,
                ..tight(SolverKind::Anderson)
            },
        )
        .unwrap();
        let x = op.attach(&syn.w, &b, &xstar).unwrap();
        let loss = (x * &self.weights).unwrap().sum_all().unwrap();
        self.collect(&loss.backward().unwrap())
    }

    /// Autograd through `iters` damped forward iterations.
    fn unrolled_grad(&self, iters: usize, a: f64) -> Vec<f64> {
        let (free, b) = self.free();
        let syn = synaptic_matrix(&free, &PARAM).unwrap();
        let prob = Equilibrium {
            w: syn.w,
            b: b.clone(),
            activation: self.activation,
            contraction: None,
            backend: contractive_deq::Backend::Auto,
        };
        let mut x = b.zeros_like().unwrap();
        for _ in 0..iters {
            x = ((&x * (1.0 - a)).unwrap() + (prob.map(&x).unwrap() * a).unwrap()).unwrap();
        }
        let loss = (x * &self.weights).unwrap().sum_all().unwrap();
        self.collect(&loss.backward().unwrap())
    }

    fn collect(&self, grads: &candle_core::backprop::GradStore) -> Vec<f64> {
        self.vars
            .iter()
            .flat_map(|v| {
                grads
                    .get(v.as_tensor())
                    .expect("gradient reaches every variable")
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f64>()
                    .unwrap()
            })
            .collect()
    }

    fn finite_difference(&self, solver: &SolverConfig) -> Vec<f64> {
        let h = 1e-6;
        let mut g = Vec::new();
        for v in &self.vars {
            let base = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let shape = v.as_tensor().shape().clone();
            for i in 0..base.len() {
                let mut p = base.clone();
                p[i] += h;
                v.set(&Tensor::from_vec(p.clone(), &shape, &Device::Cpu).unwrap())
                    .unwrap();
                let lp = self.loss_value(solver);
                p[i] -= 2.0 * h;
                v.set(&Tensor::from_vec(p, &shape, &Device::Cpu).unwrap())
                    .unwrap();
                let lm = self.loss_value(solver);
                g.push((lp - lm) / (2.0 * h));
            }
            v.set(&Tensor::from_vec(base, &shape, &Device::Cpu).unwrap())
                .unwrap();
        }
        g
    }
}

#[test]
fn implicit_gradient_matches_finite_differences_for_every_solver_and_mode() {
    for (seed, act) in [
        (1u64, Activation::Relu),
        (2, Activation::Tanh),
        (3, Activation::LeakyRelu { slope: 0.1 }),
    ] {
        let p = Problem::new(seed, 2, 5, act);
        let fd = p.finite_difference(&tight(SolverKind::Anderson));
        assert!(
            fd.iter().map(|v| v.abs()).fold(0.0, f64::max) > 1e-3,
            "the loss must depend on the variables"
        );
        for method in [
            SolverKind::ForwardIteration,
            SolverKind::PeacemanRachford,
            SolverKind::Anderson,
        ] {
            if method == SolverKind::PeacemanRachford && act == Activation::Tanh {
                continue; // no closed-form prox for tanh: refused with an error (tested in solvers.rs)
            }
            for mode in [
                GradientMode::ImplicitDirect,
                GradientMode::ImplicitIterative,
            ] {
                let g = p.implicit_grad(&tight(method), mode);
                let e = rel_err(&g, &fd);
                assert!(
                    e < 1e-5,
                    "{act:?} {method:?} {mode:?}: relative error {e:e} against finite differences"
                );
            }
        }
    }
}

#[test]
fn implicit_gradient_matches_unrolled_autograd() {
    for (seed, act) in [(4u64, Activation::Relu), (5, Activation::Sigmoid)] {
        let p = Problem::new(seed, 3, 6, act);
        let unrolled = p.unrolled_grad(1500, 0.3);
        for mode in [
            GradientMode::ImplicitDirect,
            GradientMode::ImplicitIterative,
        ] {
            let g = p.implicit_grad(&tight(SolverKind::Anderson), mode);
            let e = rel_err(&g, &unrolled);
            assert!(
                e < 1e-6,
                "{act:?} {mode:?}: relative error {e:e} against unrolled autograd"
            );
        }
    }
}

#[test]
fn batched_solve_gradient_matches_finite_differences() {
    let mut r = rng(9);
    let a0 = (randn(&mut r, &[2, 4, 4], 1.0)
        + Tensor::eye(4, DType::F64, &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap()
            .broadcast_as((2, 4, 4))
            .unwrap()
            * 3.0)
        .unwrap();
    let r0 = randn(&mut r, &[2, 4, 3], 1.0);
    let wts = randn(&mut r, &[2, 4, 3], 1.0);
    let (a, rhs) = (
        Var::from_tensor(&a0).unwrap(),
        Var::from_tensor(&r0).unwrap(),
    );
    let loss = |a: &Tensor, r: &Tensor| {
        (batched_solve(a, r).unwrap() * &wts)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    let grads = loss(a.as_tensor(), rhs.as_tensor()).backward().unwrap();
    for v in [&a, &rhs] {
        let g = grads
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let base = v
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let shape = v.as_tensor().shape().clone();
        let mut fd = Vec::new();
        for i in 0..base.len() {
            let eval = |delta: f64| {
                let mut p = base.clone();
                p[i] += delta;
                let t = Tensor::from_vec(p, &shape, &Device::Cpu).unwrap();
                let (aa, rr) = if std::ptr::eq(v, &a) {
                    (t, r0.clone())
                } else {
                    (a0.clone(), t)
                };
                loss(&aa, &rr).to_scalar::<f64>().unwrap()
            };
            fd.push((eval(1e-6) - eval(-1e-6)) / 2e-6);
        }
        assert!(
            rel_err(&g, &fd) < 1e-7,
            "batched_solve gradient: {}",
            rel_err(&g, &fd)
        );
    }
}

#[test]
fn layer_gradients_reach_the_hypernetworks_and_agree_across_modes() {
    // The full layer: hypernetwork parameters get the same gradient from the implicit
    // (direct and iterative) and unrolled modes, and with Broyden as the forward and the
    // adjoint solver.
    let u = randn(&mut rng(21), &[4, 6], 1.0);
    let wts = randn(&mut rng(22), &[4, 5], 1.0);
    let mut grads: Vec<Vec<f64>> = Vec::new();
    for (gradient, broyden) in [
        (GradientMode::ImplicitDirect, false),
        (GradientMode::ImplicitIterative, false),
        (GradientMode::Unrolled, false),
        (GradientMode::ImplicitIterative, true),
    ] {
        let method = if broyden {
            SolverKind::Broyden
        } else {
            SolverKind::Anderson
        };
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
        let solver = SolverConfig {
            method: if gradient == GradientMode::Unrolled {
                SolverKind::ForwardIteration
            } else {
                method
            },
            max_iter: if gradient == GradientMode::Unrolled {
                4000
            } else {
                500
            },
            tol: 1e-13,
            damping: if gradient == GradientMode::Unrolled {
                0.05
            } else {
                1.0
            },
            stall_patience: 0,
            ..Default::default()
        };
        let cfg = DeqConfig {
            n: 5,
            init_scale: 0.5,
            param: ParamConfig {
                c: 0.3,
                ..Default::default()
            },
            solver,
            adjoint: SolverConfig {
                method,
                tol: 1e-13,
                max_iter: 500,
                stall_patience: 0,
                ..Default::default()
            },
            gradient,
            ..Default::default()
        };
        // Seeded init: VarMap init uses candle's RNG; overwrite every variable deterministically.
        let deq = ContractiveDeq::new(6, cfg, vb).unwrap();
        let names = common::sorted_vars(&vm);
        for (i, (_, v)) in names.iter().enumerate() {
            v.set(&randn(&mut rng(100 + i as u64), v.dims(), 0.25))
                .unwrap();
        }
        let out = deq.forward_t(&u, true).unwrap();
        assert_eq!(
            out.stats.converged_fraction(),
            1.0,
            "{gradient:?}: {:?}",
            out.stats
        );
        let loss = (out.x * &wts).unwrap().sum_all().unwrap();
        let g = loss.backward().unwrap();
        grads.push(
            names
                .iter()
                .flat_map(|(name, v)| {
                    g.get(v.as_tensor())
                        .unwrap_or_else(|| panic!("no gradient for {name}"))
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f64>()
                        .unwrap()
                })
                .collect(),
        );
    }
    assert!(grads[0].iter().any(|v| v.abs() > 1e-6));
    assert!(
        rel_err(&grads[1], &grads[0]) < 1e-7,
        "iterative vs direct: {}",
        rel_err(&grads[1], &grads[0])
    );
    assert!(
        rel_err(&grads[2], &grads[0]) < 1e-6,
        "unrolled vs direct: {}",
        rel_err(&grads[2], &grads[0])
    );
    assert!(
        rel_err(&grads[3], &grads[0]) < 1e-7,
        "Broyden forward and adjoint vs direct: {}",
        rel_err(&grads[3], &grads[0])
    );
}

#[test]
fn tensor_op_solve_matches_faer_in_values_and_gradients() {
    // The off-CPU path of batched_solve, on the Cayley system I + M of the parameterization.
    let mut r = rng(31);
    let f = free_vars(&mut r, 3, 6, 0.7);
    let eye = Tensor::eye(6, DType::F64, &Device::Cpu)
        .unwrap()
        .unsqueeze(0)
        .unwrap()
        .broadcast_as((3, 6, 6))
        .unwrap();
    let z = Var::from_tensor(&f.z).unwrap();
    let y = Var::from_tensor(&f.y).unwrap();
    let m = (z
        .as_tensor()
        .transpose(1, 2)
        .unwrap()
        .matmul(z.as_tensor())
        .unwrap()
        + (y.as_tensor() - y.as_tensor().transpose(1, 2).unwrap()).unwrap())
    .unwrap();
    let a = (&eye + &m).unwrap();
    let rhs = (&eye - &m).unwrap();
    let wts = randn(&mut r, &[3, 6, 6], 1.0);
    let s1 = batched_solve(&a, &rhs).unwrap();
    let s2 = contractive_deq::linalg::gauss_jordan(&a, &rhs).unwrap();
    let g1 = (&s1 * &wts).unwrap().sum_all().unwrap().backward().unwrap();
    let g2 = (&s2 * &wts).unwrap().sum_all().unwrap().backward().unwrap();
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    assert!(rel_err(&flat(&s2), &flat(&s1)) < 1e-12);
    for v in [&z, &y] {
        assert!(
            rel_err(
                &flat(g2.get(v.as_tensor()).unwrap()),
                &flat(g1.get(v.as_tensor()).unwrap())
            ) < 1e-10
        );
    }
}

#[test]
fn direct_backward_on_the_cpu_fast_path_matches_the_tensor_op_adjoint() {
    // The direct-mode backward runs per sample on host slices on the CPU; its dL/dW and
    // dL/db must be those of ImplicitGrad::adjoint (batched candle ops and an LU solve), for
    // every activation and both float types.
    for (ai, act) in [
        Activation::Relu,
        Activation::LeakyRelu { slope: 0.1 },
        Activation::Tanh,
        Activation::Sigmoid,
        Activation::Identity,
    ]
    .into_iter()
    .enumerate()
    {
        for dtype in [DType::F64, DType::F32] {
            let (bs, n) = (5, 9);
            let mut r = rng(500 + ai as u64);
            let w = synaptic_matrix(&free_vars(&mut r, bs, n, 0.9), &PARAM)
                .unwrap()
                .w
                .to_dtype(dtype)
                .unwrap();
            let b = randn(&mut r, &[bs, n], 1.0).to_dtype(dtype).unwrap();
            let prob = Equilibrium::new(w.clone(), b.clone(), act).unwrap();
            let (x, _) = solve(&prob, &tight(SolverKind::Anderson), None).unwrap();
            let g = randn(&mut r, &[bs, n], 1.0).to_dtype(dtype).unwrap();
            let op = ImplicitGrad::new(act, GradientMode::ImplicitDirect, SolverConfig::default())
                .unwrap();
            let (gap_w, gap_b, _) = common::fast_path_gradient_gaps(&op, &w, &b, &x, &g);
            let tol = if dtype == DType::F64 { 1e-10 } else { 1e-4 };
            let what = format!("{act:?}, {dtype:?}");
            assert!(gap_w < tol, "dL/dW: {what}: {gap_w}");
            assert!(gap_b < tol, "dL/db: {what}: {gap_b}");
        }
    }
}
