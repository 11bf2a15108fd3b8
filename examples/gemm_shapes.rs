//! Times the per-sample matrix products of the trunk's blocks through faer (the shapes the
//! fused kernels use): `cargo run --release --example gemm_shapes`.
use faer::{Accum, MatMut, MatRef, Par};
use std::time::Instant;
fn time(name: &str, m: usize, n: usize, k: usize, a_t: bool, b_t: bool) {
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut c = vec![0f32; m * n];
    let reps = 2000;
    let t = Instant::now();
    for _ in 0..reps {
        let am = if a_t {
            MatRef::from_row_major_slice(&a, k, m).transpose()
        } else {
            MatRef::from_row_major_slice(&a, m, k)
        };
        let bm = if b_t {
            MatRef::from_row_major_slice(&b, n, k).transpose()
        } else {
            MatRef::from_row_major_slice(&b, k, n)
        };
        let cm = MatMut::from_row_major_slice_mut(&mut c, m, n);
        faer::linalg::matmul::matmul(cm, Accum::Replace, am, bm, 1.0, Par::Seq);
    }
    let us = t.elapsed().as_secs_f64() / reps as f64 * 1e6;
    let gf = 2.0 * (m * n * k) as f64 / us * 1e-3;
    println!("{name:<34} {m}x{n}x{k} a_t={a_t} b_t={b_t}: {us:6.2} us ({gf:5.1} GFLOP/s)");
}
fn main() {
    // As the `cdeq` binary: the thread settings the kernels are measured with.
    contractive_deq::threads::configure_threads();
    time("block2 fwd W h1", 64, 256, 32, false, false);
    time("block2 dW = gh2 h1^T", 64, 32, 256, false, true);
    time("block2 dx = W^T gh2", 32, 256, 64, true, false);
    time("block3 fwd W h1", 64, 64, 64, false, false);
    time("block3 dW = gh2 h1^T", 64, 64, 64, false, true);
    time("block3 dx = W^T gh2", 64, 64, 64, true, false);
    time("block1 fwd W col (CIFAR)", 32, 1024, 27, false, false);
    time("block1 dW = gh2 col^T (CIFAR)", 32, 27, 1024, false, true);
    time("block1 dW^T = col gh2^T (CIFAR)", 27, 32, 1024, false, true);
    time("block1 dW = gh2 col^T (MNIST)", 32, 9, 1024, false, true);
    time("param 32^3", 32, 32, 32, false, false);
    time("param 32^3 a_t", 32, 32, 32, true, false);
}
