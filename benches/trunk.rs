//! Times the whole trunk (fused blocks, parameter packing, dropout, feature layer) at the
//! CIFAR-10 model's sizes, batch 128, forward and backward, against the fused blocks' own
//! backward span: `cargo bench --bench trunk -- [--reps N] [--mnist]`.
mod common;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use contractive_deq::model::{ClassifierConfig, Mode, Trunk};
use contractive_deq::profile;
use std::time::Instant;
// As the `cdeq` binary.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
fn main() -> anyhow::Result<()> {
    contractive_deq::configure_threads();
    let dev = Device::Cpu;
    let mnist = common::flag("--mnist");
    let cfg = ClassifierConfig {
        in_channels: if mnist { 1 } else { 3 },
        features: if mnist { 24 } else { 64 },
        ..Default::default()
    };
    let vm = VarMap::new();
    let trunk = Trunk::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    let x = Tensor::randn(0f32, 1.0, (128, cfg.in_channels, 32, 32), &dev)?;
    let reps: usize = common::reps(20);
    let (mut fwd, mut bwd, mut span) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..reps {
        profile::take();
        let t = Instant::now();
        let u = trunk.forward_mode(&x, Mode::train(k as u64))?;
        let loss = u.sum_all()?;
        fwd.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        let _ = loss.backward()?;
        bwd.push(t.elapsed().as_secs_f64() * 1e3);
        let s = profile::take();
        span.push(
            s.iter()
                .find(|(s, _)| *s == profile::Span::TrunkBackward)
                .map_or(0.0, |x| x.1 * 1e3),
        );
    }
    let rest: Vec<f64> = bwd.iter().zip(&span).map(|(b, s)| b - s).collect();
    let med = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        (v[0], v[v.len() / 2])
    };
    for (name, v) in [
        ("forward", fwd),
        ("backward", bwd),
        ("  fused blocks", span),
        ("  the rest", rest),
    ] {
        let (b, m) = med(v);
        println!("{name:<16} best {b:7.2} ms  median {m:7.2} ms");
    }
    Ok(())
}
