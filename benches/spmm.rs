//! A H for a sparse normalized adjacency A and node-major states H [nodes, m]: the CPU path
//! (`Adjacency::apply`, a row-parallel CSR kernel), faer's `sparse_dense_matmul` on the same
//! faer matrix, and candle's gather / scatter-add (the tensor-op path), best of `--reps`
//! (default 5), f32, m = 32, random graphs of about 10 edges a node:
//! `cargo bench --bench spmm -- [--reps N] [--nodes N]`.
mod common;
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use contractive_deq::graph::{Adjacency, Normalization};
use contractive_deq::Backend;
use contractive_deq_datasets::graph::random;

fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::MAX, f64::min)
}

fn main() {
    contractive_deq::configure_threads();
    let reps = common::reps(5);
    let nodes: Vec<usize> = match common::value("--nodes") {
        Some(n) => vec![n],
        None => vec![10_000, 100_000],
    };
    let m = 32;
    println!("nodes     nnz        ours (s)   faer (s)   tensor ops (s)   faer/ours  tensor/ours");
    for n in nodes {
        let g = random(n, 10, 1, 2, 1).unwrap();
        let adj = Arc::new(Adjacency::from_edges(n, &g.edges, Normalization::Gcn).unwrap());
        let h = Tensor::randn(0f32, 1.0, (n, m), &Device::Cpu).unwrap();
        let ours = best(reps, || {
            adj.apply(&h, Backend::Auto).unwrap();
        });
        let hv: Vec<f32> = h.flatten_all().unwrap().to_vec1().unwrap();
        let a32 = faer::sparse::SparseRowMat::<u32, f32>::new(
            adj.matrix().symbolic().to_owned().unwrap(),
            adj.matrix().val().iter().map(|&v| v as f32).collect(),
        );
        let hm = faer::MatRef::from_row_major_slice(&hv, n, m);
        let mut out = faer::Mat::<f32>::zeros(n, m);
        let faer_t = best(reps, || {
            faer::sparse::linalg::matmul::sparse_dense_matmul(
                out.as_mut(),
                faer::Accum::Replace,
                a32.as_ref(),
                hm,
                1.0,
                faer::Par::rayon(0),
            );
        });
        let tensor = best(reps.min(2), || {
            adj.apply(&h, Backend::TensorOps).unwrap();
        });
        println!(
            "{n:<9} {:<10} {ours:<10.4} {faer_t:<10.4} {tensor:<16.4} {:<10.2} {:.2}",
            adj.nnz(),
            faer_t / ours,
            tensor / ours
        );
    }
}
