//! On a CUDA device (a build with `--features cuda` and a GPU; `scripts/gpu_report.sh` runs
//! it): the layers' tensor-op path on the GPU agrees with the CPU's, forward and backward.
//! Without a device each test says it was skipped.
#![cfg(feature = "cuda")]

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use contractive_deq::graph::{Adjacency, Normalization};
use contractive_deq::layers::graph::{GraphContractiveDeq, GraphDeqConfig};
use contractive_deq::parameterization::{ParamConfig, TimeDomain};
use contractive_deq::solver::{SolverConfig, SolverKind};
use contractive_deq::{ContractiveDeq, DeqConfig, Fallback, GradientMode};

fn cuda(test: &str) -> Option<Device> {
    match Device::new_cuda(0) {
        Ok(d) => Some(d),
        Err(e) => {
            eprintln!("skipped: {test} needs a CUDA device ({e})");
            None
        }
    }
}

/// Copies every variable of `from` into the variable of the same name in `to`.
fn copy(from: &VarMap, to: &VarMap, device: &Device) {
    let src = from.data().lock().unwrap();
    for (name, var) in to.data().lock().unwrap().iter() {
        var.set(&src[name].as_tensor().to_device(device).unwrap())
            .unwrap();
    }
}

fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
    let a = a
        .to_device(&Device::Cpu)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap();
    let b = b
        .to_device(&Device::Cpu)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap();
    let d = (&a - &b).unwrap().abs().unwrap().max_all().unwrap();
    let s = b.abs().unwrap().max_all().unwrap();
    d.to_scalar::<f64>().unwrap() / s.to_scalar::<f64>().unwrap().max(1e-30)
}

#[test]
fn the_image_layer_on_cuda_agrees_with_the_cpu() {
    let Some(gpu) = cuda("the_image_layer_on_cuda_agrees_with_the_cpu") else {
        return;
    };
    for (time, gradient) in [
        (TimeDomain::Discrete, GradientMode::ImplicitCertified),
        (TimeDomain::Continuous, GradientMode::ImplicitDirect),
        (TimeDomain::Discrete, GradientMode::Phantom),
    ] {
        let cfg = DeqConfig {
            n: 16,
            hidden: vec![16],
            param: ParamConfig {
                time,
                rho: 0.9,
                margin: 1e-3,
                p_floor: 1e-3,
                ..Default::default()
            },
            solver: SolverConfig {
                method: if time == TimeDomain::Discrete {
                    SolverKind::Certified
                } else {
                    SolverKind::Anderson
                },
                tol: 1e-4,
                max_iter: 300,
                fallback: Fallback::None,
                ..Default::default()
            },
            adjoint: SolverConfig {
                method: SolverKind::Certified,
                tol: 1e-5,
                max_iter: 300,
                fallback: Fallback::None,
                ..Default::default()
            },
            gradient,
            init_scale: 0.3,
            ..Default::default()
        };
        let run = |device: &Device, vm: &VarMap| {
            let vb = VarBuilder::from_varmap(vm, DType::F32, device);
            let deq = ContractiveDeq::new(12, cfg.clone(), vb).unwrap();
            let u = Tensor::arange(0u32, 64 * 12, &Device::Cpu)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
                .reshape((64, 12))
                .unwrap()
                .affine(1.0 / 300.0, -1.0)
                .unwrap()
                .sin()
                .unwrap()
                .to_device(device)
                .unwrap();
            let out = deq.forward_t(&u, true).unwrap();
            assert_eq!(
                out.stats.converged_fraction(),
                1.0,
                "{time:?} on {device:?}"
            );
            let grads = out.x.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            (out.x, grads)
        };
        let cpu_vm = VarMap::new();
        let (x_cpu, g_cpu) = run(&Device::Cpu, &cpu_vm);
        let gpu_vm = VarMap::new();
        // Build once to create the variables, then give them the CPU's values.
        let _ = run(&gpu, &gpu_vm);
        copy(&cpu_vm, &gpu_vm, &gpu);
        let (x_gpu, g_gpu) = run(&gpu, &gpu_vm);
        assert!(
            max_rel(&x_gpu, &x_cpu) < 1e-3,
            "{time:?} {gradient:?}: equilibria differ"
        );
        let cpu_vars = cpu_vm.data().lock().unwrap();
        for (name, var) in gpu_vm.data().lock().unwrap().iter() {
            let (a, b) = (
                g_gpu.get(var.as_tensor()).unwrap(),
                g_cpu.get(cpu_vars[name].as_tensor()).unwrap(),
            );
            assert!(
                max_rel(a, b) < 1e-2,
                "{time:?} {gradient:?}: gradient of {name} differs"
            );
        }
    }
}

#[test]
fn the_graph_layer_on_cuda_agrees_with_the_cpu() {
    let Some(gpu) = cuda("the_graph_layer_on_cuda_agrees_with_the_cpu") else {
        return;
    };
    let cfg = GraphDeqConfig {
        m: 8,
        param: ParamConfig::discrete(0.9),
        ..Default::default()
    };
    let edges: Vec<(u32, u32)> = (0..200u32).map(|i| (i, (i * 13 + 5) % 200)).collect();
    let adj = Arc::new(Adjacency::from_edges(200, &edges, Normalization::Gcn).unwrap());
    let run = |device: &Device, vm: &VarMap| {
        let vb = VarBuilder::from_varmap(vm, DType::F32, device);
        let deq = GraphContractiveDeq::new(cfg.clone(), vb).unwrap();
        let f = Tensor::arange(0u32, 200 * 8, &Device::Cpu)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .reshape((200, 8))
            .unwrap()
            .affine(0.01, 0.0)
            .unwrap()
            .cos()
            .unwrap()
            .to_device(device)
            .unwrap();
        let out = deq.forward_from(&adj, &f, None).unwrap();
        assert_eq!(out.stats.converged_fraction(), 1.0);
        out.x
    };
    let cpu_vm = VarMap::new();
    let h_cpu = run(&Device::Cpu, &cpu_vm);
    let gpu_vm = VarMap::new();
    let _ = run(&gpu, &gpu_vm);
    copy(&cpu_vm, &gpu_vm, &gpu);
    let h_gpu = run(&gpu, &gpu_vm);
    assert!(max_rel(&h_gpu, &h_cpu) < 1e-3);
}
