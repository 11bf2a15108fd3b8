#![allow(dead_code)]
//! Helpers shared by the integration tests.

pub mod graph;

use candle_core::{DType, Device, Tensor, Var};
use contractive_deq::parameterization::FreeVariables;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A seeded tensor of normal values times `scale`, in f64.
pub fn randn(rng: &mut ChaCha8Rng, shape: &[usize], scale: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|_| {
            // Box-Muller from two uniforms.
            let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
            scale * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Random free variables for a batch of `b` matrices of size n.
pub fn free_vars(rng: &mut ChaCha8Rng, b: usize, n: usize, scale: f64) -> FreeVariables {
    FreeVariables {
        d: randn(rng, &[b, n], scale.min(1.0)),
        z: randn(rng, &[b, n, n], scale),
        y: randn(rng, &[b, n, n], scale),
        v: randn(rng, &[b, n, n], scale),
    }
}

pub fn to_f64(t: &Tensor) -> Tensor {
    t.to_dtype(DType::F64).unwrap()
}

/// The largest absolute entry, in f64.
pub fn max_abs(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// The largest absolute difference, in f64.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    max_abs(&(a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap())
}

/// The variables of a VarMap, sorted by name.
pub fn sorted_vars(vm: &candle_nn::VarMap) -> Vec<(String, candle_core::Var)> {
    let mut v: Vec<_> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// ||a - b|| / ||b||.
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    num / den.max(1e-300)
}

/// The relative error of autograd's gradient of `loss` against central differences (f64,
/// step 1e-6) on `coords` coordinates of each variable drawn from `seed`; a variable the
/// loss does not reach has gradient zero.
pub fn check_gradient(
    vars: &[Var],
    loss: impl Fn(&[Tensor]) -> Tensor,
    coords: usize,
    seed: u64,
) -> f64 {
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let grads = loss(&ts).backward().unwrap();
    let mut auto = Vec::new();
    let mut fd = Vec::new();
    let h = 1e-6;
    let mut r = rng(seed);
    for (vi, v) in vars.iter().enumerate() {
        let g = match grads.get(v) {
            Some(t) => t.flatten_all().unwrap().to_vec1::<f64>().unwrap(),
            None => vec![0.0; v.elem_count()],
        };
        let base = v
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        for _ in 0..coords {
            let e = (rand::Rng::random::<u64>(&mut r) as usize) % base.len();
            let eval = |delta: f64| {
                let mut p = base.clone();
                p[e] += delta;
                let mut t = ts.clone();
                t[vi] = Tensor::from_vec(p, v.dims(), &Device::Cpu).unwrap();
                loss(&t).to_scalar::<f64>().unwrap()
            };
            fd.push((eval(h) - eval(-h)) / (2.0 * h));
            auto.push(g[e]);
        }
    }
    rel_err(&auto, &fd)
}

/// The implicit-gradient backward of `op` at (W, b, x*) for the loss sum(g . x*) as the
/// layer runs it (the CPU fast path for f32 / f64 on the CPU), against the tensor-op
/// reference built from `ImplicitGrad::adjoint` (dL/db = J u, dL/dW = (J u) x*^T): the
/// relative gaps of dL/dW and dL/db, and the adjoint statistics the backward left.
pub fn fast_path_gradient_gaps(
    op: &contractive_deq::ImplicitGrad,
    w: &Tensor,
    b: &Tensor,
    x: &Tensor,
    g: &Tensor,
) -> (f64, f64, Option<contractive_deq::SolveStats>) {
    let (wv, bv) = (Var::from_tensor(w).unwrap(), Var::from_tensor(b).unwrap());
    let out = op.attach(wv.as_tensor(), bv.as_tensor(), x).unwrap();
    let grads = (out * g).unwrap().sum_all().unwrap().backward().unwrap();
    let stats = op.report().stats();
    let (u, j) = op.adjoint(w, b, x, g).unwrap();
    let v = (j * u).unwrap();
    let dw = v
        .unsqueeze(2)
        .unwrap()
        .matmul(&x.unsqueeze(1).unwrap())
        .unwrap();
    let rel = |a: &Tensor, e: &Tensor| max_abs_diff(a, e) / max_abs(e).max(1e-12);
    let (gw, gb) = (
        grads.get(wv.as_tensor()).unwrap(),
        grads.get(bv.as_tensor()).unwrap(),
    );
    (rel(gw, &dw), rel(gb, &v), stats)
}
