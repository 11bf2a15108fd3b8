//! The discrete-time parameterization's fused CPU kernel (`Backend::Auto` on the CPU)
//! against its tensor-op composition (`Backend::TensorOps`): W, the metric factor r and q
//! agree to rounding for every diagonal map, with and without the metric floor, at the
//! kernel's fixed widths (8, 16, 32) and a general one (5); its gradient agrees with the
//! tensor ops' autograd and with central differences (f64).

mod common;

use candle_core::{DType, Tensor, Var};
use common::{check_gradient, max_abs, max_abs_diff, randn, rng};
use contractive_deq::parameterization::{for_layer, DiagonalMap, ParamConfig, TimeDomain};
use contractive_deq::Backend;

fn cfg(p_floor: f64, diagonal: DiagonalMap) -> ParamConfig {
    ParamConfig {
        time: TimeDomain::Discrete,
        rho: 0.9,
        margin: 1e-3,
        p_floor,
        diagonal,
        ..Default::default()
    }
}

fn maps() -> [DiagonalMap; 3] {
    [
        DiagonalMap::Exp { bound: 2.0 },
        DiagonalMap::Exp {
            bound: f64::INFINITY,
        },
        DiagonalMap::Clamped { floor: 0.3 },
    ]
}

/// d (shifted positive for the clamped map), K and L for `b` samples of size `n`.
fn free(seed: u64, b: usize, n: usize, map: DiagonalMap) -> (Tensor, Tensor, Tensor) {
    let mut r = rng(seed);
    let mut d = randn(&mut r, &[b, n], 0.7);
    if let DiagonalMap::Clamped { .. } = map {
        d = (d.abs().unwrap() + 0.2).unwrap();
    }
    (
        d,
        randn(&mut r, &[b, n, n], 0.6),
        randn(&mut r, &[b, n, n], 0.6),
    )
}

#[test]
fn the_kernel_gives_the_tensor_ops_w_r_and_q() {
    for n in [5usize, 8, 16, 32] {
        for p_floor in [0.0, 1e-3] {
            for map in maps() {
                let c = cfg(p_floor, map);
                let p = for_layer(&c);
                let (d, k, l) = free(n as u64, 4, n, map);
                let mats = [k, l];
                let ops = p.synaptic(Some(&d), &mats, Backend::TensorOps).unwrap();
                let fast = p.synaptic(Some(&d), &mats, Backend::Auto).unwrap();
                for (what, a, b) in [
                    ("W", &fast.w, &ops.w),
                    ("r", &fast.r, &ops.r),
                    ("q", &fast.q, &ops.q),
                ] {
                    let gap = max_abs_diff(a, b) / max_abs(b).max(1e-300);
                    assert!(
                        gap < 1e-11,
                        "{what}, n {n}, p_floor {p_floor}, {map:?}: {gap:e}"
                    );
                }
                // And in f32, where the kernel runs in training.
                let f32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
                let mats32 = [f32(&mats[0]), f32(&mats[1])];
                let fast32 = p.synaptic(Some(&f32(&d)), &mats32, Backend::Auto).unwrap();
                let gap =
                    max_abs_diff(&fast32.w.to_dtype(DType::F64).unwrap(), &ops.w) / max_abs(&ops.w);
                assert!(gap < 1e-4, "f32 W, n {n}: {gap:e}");
            }
        }
    }
}

#[test]
fn the_kernels_gradient_is_the_tensor_ops_and_central_differences() {
    for n in [5usize, 32] {
        for p_floor in [0.0, 1e-3] {
            for map in maps() {
                let c = cfg(p_floor, map);
                let p = for_layer(&c);
                let (d, k, l) = free(100 + n as u64, 3, n, map);
                let vars: Vec<Var> = [d, k, l]
                    .iter()
                    .map(|t| Var::from_tensor(t).unwrap())
                    .collect();
                // A fixed random weighting of W's entries: its gradient reaches every input.
                let weight = randn(&mut rng(7), &[3, n, n], 1.0);
                let loss = |backend: Backend| {
                    let (p, weight) = (&p, &weight);
                    move |t: &[Tensor]| {
                        let syn = p.synaptic(Some(&t[0]), &t[1..], backend).unwrap();
                        (syn.w * weight).unwrap().sum_all().unwrap()
                    }
                };
                let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
                let g_fast = loss(Backend::Auto)(&ts).backward().unwrap();
                let g_ops = loss(Backend::TensorOps)(&ts).backward().unwrap();
                for (i, v) in vars.iter().enumerate() {
                    let (a, b) = (g_fast.get(v).unwrap(), g_ops.get(v).unwrap());
                    let gap = max_abs_diff(a, b) / max_abs(b).max(1e-300);
                    assert!(
                        gap < 1e-10,
                        "input {i}, n {n}, p_floor {p_floor}, {map:?}: {gap:e}"
                    );
                }
                if n == 5 {
                    let e = check_gradient(&vars, loss(Backend::Auto), 12, 3);
                    assert!(
                        e < 1e-6,
                        "central differences, p_floor {p_floor}, {map:?}: {e:e}"
                    );
                }
            }
        }
    }
}

#[test]
fn non_finite_free_variables_are_an_error_not_a_w() {
    let c = cfg(1e-3, DiagonalMap::Exp { bound: 2.0 });
    let p = for_layer(&c);
    let (d, k, l) = free(1, 2, 8, DiagonalMap::Exp { bound: 2.0 });
    let bad = (k.clone() / 0.0).unwrap();
    let e = p
        .synaptic(Some(&d), &[bad, l], Backend::Auto)
        .unwrap_err()
        .to_string();
    assert!(e.contains("non-finite"), "{e}");
}
