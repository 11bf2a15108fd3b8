//! Times the implicit layer alone (hypernetworks, parameterization, solve, adjoint) at the
//! MNIST model's sizes, batch 128: `cargo bench --bench deq_step -- [--reps N] [--discrete]`
//! (`--discrete`: the layer of `mnist-discrete.toml`, certified iteration and certified
//! adjoint), best of the reps, and each part's median and fastest over them (on a machine
//! whose neighbours take its cores, the fastest is the steadier figure).
mod common;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use contractive_deq::implicit::GradientMode;
use contractive_deq::parameterization::{ParamConfig, TimeDomain};
use contractive_deq::solver::{SolverConfig, SolverKind};
use contractive_deq::{profile, ContractiveDeq, DeqConfig, DiagonalMap, Fallback};
use std::time::Instant;
// As the `cdeq` binary (the system allocator returns the large buffers to the OS and faults
// them in again every step).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
fn main() -> anyhow::Result<()> {
    // As the `cdeq` binary: the thread settings the kernels are measured with.
    contractive_deq::configure_threads();
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let cfg = if common::flag("--discrete") {
        let certified = |tol: f64| SolverConfig {
            method: SolverKind::Certified,
            tol,
            max_iter: 300,
            fallback: Fallback::None,
            ..Default::default()
        };
        DeqConfig {
            n: 32,
            hidden: vec![16, 16],
            param: ParamConfig {
                time: TimeDomain::Discrete,
                rho: 0.9,
                margin: 1e-3,
                p_floor: 1e-3,
                diagonal: DiagonalMap::Exp { bound: 2.0 },
                ..Default::default()
            },
            solver: certified(1e-4),
            adjoint: certified(1e-5),
            gradient: GradientMode::ImplicitCertified,
            init_scale: 0.3,
            ..Default::default()
        }
    } else {
        DeqConfig {
            init_scale: 0.3,
            ..Default::default()
        }
    };
    let deq = ContractiveDeq::new(24, cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    let u = Tensor::randn(0f32, 1.0, (128, 24), &dev)?;
    let mut best = (f64::MAX, f64::MAX);
    let reps: usize = common::reps(20);
    let mut parts: Vec<(&'static str, Vec<f64>)> = vec![];
    let mut steps = 0.0;
    for _ in 0..reps {
        profile::take();
        let t = Instant::now();
        let out = deq.forward_t(&u, true)?;
        let f = t.elapsed().as_secs_f64();
        let _ = out.x.sum_all()?.backward()?;
        best = (best.0.min(f), best.1.min(t.elapsed().as_secs_f64() - f));
        steps = out.stats.mean_steps();
        for (span, secs) in profile::take() {
            match parts.iter_mut().find(|(n, _)| *n == span.name()) {
                Some((_, v)) => v.push(secs),
                None => parts.push((span.name(), vec![secs])),
            }
        }
    }
    println!(
        "implicit layer, batch 128: forward {:.2} ms, backward {:.2} ms ({steps:.1} solver iterations)",
        best.0 * 1e3,
        best.1 * 1e3
    );
    for (name, mut v) in parts {
        v.sort_by(f64::total_cmp);
        println!(
            "  {name:<28} {:.3} ms (median), {:.3} ms (fastest)",
            v[v.len() / 2] * 1e3,
            v[0] * 1e3
        );
    }
    Ok(())
}
