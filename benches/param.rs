//! Times the parameterization W(d, Z, Y, V) alone at the reference models' sizes (batch 128,
//! n = 32, f32), forward and backward (best of `--reps`, default 20; `--forward-only` skips
//! the backward, e.g. under callgrind): `cargo bench --bench param -- [--reps N] [--forward-only]`.
mod common;
use candle_core::{Device, Tensor, Var};
use contractive_deq::parameterization::{synaptic_matrix, FreeVariables, ParamConfig};
use std::time::Instant;
fn main() {
    contractive_deq::configure_threads();
    let dev = Device::Cpu;
    let (b, n) = (128, 32);
    let mk = |s: &[usize], sd: f32| {
        Var::from_tensor(&Tensor::randn(0f32, sd, s, &dev).unwrap()).unwrap()
    };
    let d = mk(&[b, n], 0.1);
    let z = mk(&[b, n, n], 0.1);
    let y = mk(&[b, n, n], 0.1);
    let v = mk(&[b, n, n], 0.1);
    let cfg = ParamConfig {
        c: 0.01,
        eps: 1e-3,
        r_max: 8.0,
        ..Default::default()
    };
    let reps: usize = common::reps(20);
    let (mut bf, mut bb) = (f64::MAX, f64::MAX);
    for _ in 0..reps {
        let free = FreeVariables {
            d: d.as_tensor().clone(),
            z: z.as_tensor().clone(),
            y: y.as_tensor().clone(),
            v: v.as_tensor().clone(),
        };
        let t = Instant::now();
        let syn = synaptic_matrix(&free, &cfg).unwrap();
        let t1 = t.elapsed().as_secs_f64();
        if common::flag("--forward-only") {
            bf = bf.min(t1);
            continue;
        }
        let loss = syn.w.sqr().unwrap().sum_all().unwrap();
        let t = Instant::now();
        let _g = loss.backward().unwrap();
        bf = bf.min(t1);
        bb = bb.min(t.elapsed().as_secs_f64());
    }
    println!(
        "parameterization: forward {:.2} ms, backward {:.2} ms (with the loss sum(W^2))",
        bf * 1e3,
        bb * 1e3
    );
}
