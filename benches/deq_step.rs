//! Times the implicit layer alone (hypernetworks, parameterization, solve, adjoint) at the
//! MNIST model's sizes, batch 128: `cargo bench --bench deq_step -- [--reps N]`.
mod common;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use contractive_deq::{ContractiveDeq, DeqConfig};
use std::time::Instant;
fn main() -> anyhow::Result<()> {
    // As the `cdeq` binary: the thread settings the kernels are measured with.
    contractive_deq::configure_threads();
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let deq = ContractiveDeq::new(
        24,
        DeqConfig {
            init_scale: 0.3,
            ..Default::default()
        },
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
    )?;
    let u = Tensor::randn(0f32, 1.0, (128, 24), &dev)?;
    let mut best = (f64::MAX, f64::MAX);
    let reps: usize = common::reps(20);
    for _ in 0..reps {
        let t = Instant::now();
        let out = deq.forward_t(&u, true)?;
        let f = t.elapsed().as_secs_f64();
        let _ = out.x.sum_all()?.backward()?;
        best = (best.0.min(f), best.1.min(t.elapsed().as_secs_f64() - f));
    }
    println!(
        "implicit layer, batch 128: forward {:.2} ms, backward {:.2} ms",
        best.0 * 1e3,
        best.1 * 1e3
    );
    Ok(())
}
