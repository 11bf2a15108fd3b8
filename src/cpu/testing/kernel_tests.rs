//! The fast CPU kernels against candle's own ops: forward values and gradients, in f32 and
//! f64, on random shapes including odd sizes.

use std::sync::Arc;

use crate::cpu::{self as kernels, BatchNormRelu};
use candle_core::{DType, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn randn(rng: &mut ChaCha8Rng, shape: &[usize], scale: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|_| {
            let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
            scale * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        })
        .collect();
    Tensor::from_vec(v, shape, &candle_core::Device::Cpu).unwrap()
}

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn max_abs(t: &Tensor) -> f64 {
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

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    max_abs(&(a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap())
}

fn max_rel(a: &Tensor, b: &Tensor) -> f64 {
    max_abs_diff(a, b) / max_abs(b).max(1e-12)
}

/// Compares f(vars) of the fast path and of the reference: values and the gradients of
/// sum(out * r) with respect to every input.
fn check(
    name: &str,
    dtype: DType,
    inputs: Vec<Tensor>,
    fast: impl Fn(&[Tensor]) -> Tensor,
    reference: impl Fn(&[Tensor]) -> Tensor,
) {
    check_with(name, dtype, inputs, 0, fast, reference)
}

/// As [`check`], with the first `constants` inputs plain tensors (no gradient: the kernels
/// may then take another path, as the first trunk block does for the images).
fn check_with(
    name: &str,
    dtype: DType,
    inputs: Vec<Tensor>,
    constants: usize,
    fast: impl Fn(&[Tensor]) -> Tensor,
    reference: impl Fn(&[Tensor]) -> Tensor,
) {
    let tol = if dtype == DType::F64 { 1e-10 } else { 1e-4 };
    let ts: Vec<Tensor> = inputs.iter().map(|t| t.to_dtype(dtype).unwrap()).collect();
    let vars: Vec<Var> = ts[constants..]
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = ts[..constants]
        .iter()
        .cloned()
        .chain(vars.iter().map(|v| v.as_tensor().clone()))
        .collect();
    let (yf, yr) = (fast(&ts), reference(&ts));
    assert_eq!(yf.dims(), yr.dims(), "{name}: shapes");
    let e = max_rel(&yf, &yr);
    assert!(e < tol, "{name} {dtype:?}: forward relative error {e:e}");
    let r = randn(&mut rng(99), yf.dims(), 1.0).to_dtype(dtype).unwrap();
    let gf = (yf * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gr = (yr * &r).unwrap().sum_all().unwrap().backward().unwrap();
    for (i, v) in vars.iter().enumerate() {
        let (a, b) = (
            gf.get(v.as_tensor()).unwrap(),
            gr.get(v.as_tensor()).unwrap(),
        );
        let e = max_rel(a, b);
        assert!(
            e < tol * 10.0,
            "{name} {dtype:?}: gradient of input {}: relative error {e:e}",
            i + constants
        );
    }
}

const SHAPES: [(usize, usize, usize, usize); 4] =
    [(2, 1, 8, 8), (3, 3, 7, 5), (1, 4, 6, 9), (4, 2, 5, 5)];

#[test]
fn dense_convolutions_match_candle() {
    // Planes of one row or column too: the im2col's padding at both edges at once.
    let thin = [(2, 2, 1, 4), (1, 3, 3, 1), (2, 1, 1, 1), (1, 2, 2, 2)];
    for dtype in [DType::F64, DType::F32] {
        for (seed, &(b, ci, h, w)) in SHAPES.iter().chain(&thin).enumerate() {
            let mut r = rng(seed as u64);
            for k in [1usize, 3] {
                let co = 5;
                let inputs = vec![
                    randn(&mut r, &[b, ci, h, w], 1.0),
                    randn(&mut r, &[co, ci, k, k], 0.5),
                    randn(&mut r, &[co], 0.5),
                ];
                check(
                    &format!("conv{k}x{k} {b}x{ci}x{h}x{w}"),
                    dtype,
                    inputs,
                    |t| kernels::conv2d(&t[0], &t[1], &t[2]).unwrap(),
                    |t| {
                        t[0].conv2d(&t[1], k / 2, 1, 1, 1)
                            .unwrap()
                            .broadcast_add(&t[2].reshape((1, co, 1, 1)).unwrap())
                            .unwrap()
                    },
                );
            }
        }
    }
}

#[test]
fn depthwise_convolution_matches_candle() {
    // Also rows of whole 8-column runs and of runs plus a remainder (the f32 AVX2 weight
    // gradient works in runs of 8).
    let more = [(2, 3, 4, 19), (1, 2, 3, 16)];
    for dtype in [DType::F64, DType::F32] {
        for (seed, &(b, c, h, w)) in SHAPES.iter().chain(&more).enumerate() {
            let mut r = rng(10 + seed as u64);
            let inputs = vec![
                randn(&mut r, &[b, c, h, w], 1.0),
                randn(&mut r, &[c, 1, 3, 3], 0.5),
                randn(&mut r, &[c], 0.5),
            ];
            check(
                &format!("depthwise {b}x{c}x{h}x{w}"),
                dtype,
                inputs,
                |t| kernels::depthwise_conv3x3(&t[0], &t[1], &t[2]).unwrap(),
                |t| {
                    t[0].conv2d(&t[1], 1, 1, 1, c)
                        .unwrap()
                        .broadcast_add(&t[2].reshape((1, c, 1, 1)).unwrap())
                        .unwrap()
                },
            );
        }
    }
}

fn reference_bn_relu(
    x: &Tensor,
    g: &Tensor,
    b: &Tensor,
    stats: Option<(&Tensor, &Tensor)>,
) -> Tensor {
    let c = x.dims()[1];
    let (mean, var) = match stats {
        Some((m, v)) => (
            m.reshape((1, c, 1, 1)).unwrap(),
            v.reshape((1, c, 1, 1)).unwrap(),
        ),
        None => {
            let m = x
                .mean_keepdim(0)
                .unwrap()
                .mean_keepdim(2)
                .unwrap()
                .mean_keepdim(3)
                .unwrap();
            let d = x.broadcast_sub(&m).unwrap();
            let v = d
                .sqr()
                .unwrap()
                .mean_keepdim(0)
                .unwrap()
                .mean_keepdim(2)
                .unwrap()
                .mean_keepdim(3)
                .unwrap();
            (m, v)
        }
    };
    let xhat = x
        .broadcast_sub(&mean)
        .unwrap()
        .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
        .unwrap();
    xhat.broadcast_mul(&g.reshape((1, c, 1, 1)).unwrap())
        .unwrap()
        .broadcast_add(&b.reshape((1, c, 1, 1)).unwrap())
        .unwrap()
        .relu()
        .unwrap()
}

#[test]
fn batch_norm_relu_matches_the_formula_in_train_and_eval_modes() {
    for dtype in [DType::F64, DType::F32] {
        for (seed, &(b, c, h, w)) in SHAPES.iter().enumerate() {
            let mut r = rng(20 + seed as u64);
            let inputs = vec![
                (randn(&mut r, &[b, c, h, w], 2.0) + 0.5).unwrap(),
                (randn(&mut r, &[c], 0.3) + 1.0).unwrap(),
                randn(&mut r, &[c], 0.3),
            ];
            let stats: kernels::BatchStats = Arc::default();
            let op = BatchNormRelu {
                eps: 1e-5,
                running: None,
                batch_stats: stats.clone(),
                replicas: None,
            };
            check(
                &format!("bn-relu train {b}x{c}x{h}x{w}"),
                dtype,
                inputs.clone(),
                |t| kernels::batch_norm_relu(&t[0], &t[1], &t[2], op.clone()).unwrap(),
                |t| reference_bn_relu(&t[0], &t[1], &t[2], None),
            );
            // The batch statistics handed out for the running averages.
            let (m, _) = stats.lock().unwrap().clone().unwrap();
            let want = inputs[0]
                .mean_keepdim(0)
                .unwrap()
                .mean_keepdim(2)
                .unwrap()
                .mean_keepdim(3)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            let stol = if dtype == DType::F64 { 1e-9 } else { 1e-4 };
            assert!(
                m.iter().zip(&want).all(|(a, b)| (a - b).abs() < stol),
                "{m:?} vs {want:?}"
            );
            let rm: Vec<f64> = (0..c).map(|i| 0.1 * i as f64).collect();
            let rv: Vec<f64> = (0..c).map(|i| 1.0 + 0.2 * i as f64).collect();
            let (rmt, rvt) = (
                Tensor::new(rm.as_slice(), &candle_core::Device::Cpu).unwrap(),
                Tensor::new(rv.as_slice(), &candle_core::Device::Cpu).unwrap(),
            );
            let op = BatchNormRelu {
                eps: 1e-5,
                running: Some((rm.clone(), rv.clone())),
                batch_stats: Arc::default(),
                replicas: None,
            };
            check(
                &format!("bn-relu eval {b}x{c}x{h}x{w}"),
                dtype,
                inputs,
                |t| kernels::batch_norm_relu(&t[0], &t[1], &t[2], op.clone()).unwrap(),
                |t| {
                    reference_bn_relu(
                        &t[0],
                        &t[1],
                        &t[2],
                        Some((&rmt.to_dtype(dtype).unwrap(), &rvt.to_dtype(dtype).unwrap())),
                    )
                },
            );
        }
    }
}

/// 2x2 max-pooling from reshapes and a max reduction, whose gradient candle gets right.
/// (candle 0.11's own `max_pool2d` backward scales the gradient by the mean of the max mask,
/// 1/4 for a unique maximum, so it cannot serve as the reference for gradients.)
fn reference_pool(x: &Tensor) -> Tensor {
    let (b, c, h, w) = x.dims4().unwrap();
    let (oh, ow) = (h / 2, w / 2);
    let x = x
        .narrow(2, 0, 2 * oh)
        .unwrap()
        .narrow(3, 0, 2 * ow)
        .unwrap()
        .contiguous()
        .unwrap();
    x.reshape((b, c, oh, 2, ow, 2))
        .unwrap()
        .max(5)
        .unwrap()
        .max(3)
        .unwrap()
}

#[test]
fn max_pool_matches_candle() {
    for dtype in [DType::F64, DType::F32] {
        for (seed, &(b, c, h, w)) in SHAPES.iter().enumerate() {
            let mut r = rng(30 + seed as u64);
            check(
                &format!("max-pool {b}x{c}x{h}x{w}"),
                dtype,
                vec![randn(&mut r, &[b, c, h, w], 1.0)],
                |t| kernels::max_pool2(&t[0]).unwrap(),
                |t| reference_pool(&t[0]),
            );
            // Forward values also match candle's own max_pool2d.
            let x = randn(&mut r, &[b, c, h, w], 1.0).to_dtype(dtype).unwrap();
            assert_eq!(
                max_rel(&kernels::max_pool2(&x).unwrap(), &x.max_pool2d(2).unwrap()),
                0.0
            );
        }
    }
}

#[test]
fn fused_blocks_match_the_composition_of_candle_ops() {
    use crate::cpu::FusedBlock;
    for dtype in [DType::F64, DType::F32] {
        for (seed, (b, ci, co, h, w, k, depthwise)) in [
            (3usize, 2usize, 4usize, 6usize, 7usize, 3usize, false),
            (2, 3, 5, 5, 4, 1, true),
            (4, 1, 3, 8, 8, 3, false),
            (2, 4, 4, 6, 6, 1, true),
            // Row lengths the kernels specialize (8, 16, 32), with and without depthwise.
            (2, 3, 4, 8, 8, 1, true),
            (2, 2, 3, 6, 16, 1, true),
            (2, 2, 3, 4, 32, 3, false),
            // Odd sizes past the vector runs (9 windows a row, an unpooled last row and column).
            (2, 3, 4, 7, 19, 1, true),
            (3, 1, 3, 5, 21, 3, false),
            // Above GRAM_MAX_K inputs per output (ci k k = 36): the direct training forward.
            (2, 4, 3, 6, 8, 3, false),
        ]
        .into_iter()
        .enumerate()
        {
            for (train, image_input) in [(true, false), (true, true), (false, false), (false, true)]
            {
                let mut r = rng(40 + seed as u64);
                let (rm, rv): (Vec<f64>, Vec<f64>) = (
                    (0..co).map(|i| 0.1 * i as f64).collect(),
                    (0..co).map(|i| 0.5 + 0.3 * i as f64).collect(),
                );
                let blk = FusedBlock {
                    ci,
                    co,
                    k,
                    depthwise,
                    bn: BatchNormRelu {
                        eps: 1e-5,
                        running: (!train).then(|| (rm.clone(), rv.clone())),
                        batch_stats: Arc::default(),
                        replicas: None,
                    },
                    saved: Arc::default(),
                };
                let np = blk.packed_len();
                let mut params = randn(&mut r, &[np], 0.5);
                // gamma near 1 so that the ReLU keeps a fair share of the outputs.
                let goff = np - 2 * co;
                let mut pv = params.to_vec1::<f64>().unwrap();
                for g in &mut pv[goff..goff + co] {
                    *g += 1.0;
                }
                params = Tensor::new(pv.as_slice(), &candle_core::Device::Cpu).unwrap();
                let x = (randn(&mut r, &[b, ci, h, w], 1.0) + 0.2).unwrap();
                let (rmt, rvt) = (
                    Tensor::new(rm.as_slice(), &candle_core::Device::Cpu).unwrap(),
                    Tensor::new(rv.as_slice(), &candle_core::Device::Cpu).unwrap(),
                );
                check_with(
                    &format!("fused block {b}x{ci}x{h}x{w} -> {co}, k={k}, depthwise={depthwise}, train={train}, input without gradient={image_input}"),
                    dtype,
                    vec![x, params],
                    image_input as usize,
                    |t| kernels::fused_block(&t[0], &t[1], blk.clone()).unwrap(),
                    |t| {
                        let p = &t[1];
                        let mut off = 0;
                        let mut take = |n: usize| {
                            let v = p.narrow(0, off, n).unwrap();
                            off += n;
                            v
                        };
                        let mut hcur = t[0].clone();
                        if depthwise {
                            let dw = take(ci * 9).reshape((ci, 1, 3, 3)).unwrap();
                            let db = take(ci).reshape((1, ci, 1, 1)).unwrap();
                            hcur = hcur.conv2d(&dw, 1, 1, 1, ci).unwrap().broadcast_add(&db).unwrap();
                        }
                        let cw = take(co * ci * k * k).reshape((co, ci, k, k)).unwrap();
                        let cb = take(co).reshape((1, co, 1, 1)).unwrap();
                        let (gamma, beta) = (take(co), take(co));
                        let h2 = hcur.conv2d(&cw, k / 2, 1, 1, 1).unwrap().broadcast_add(&cb).unwrap();
                        let stats = (rmt.to_dtype(dtype).unwrap(), rvt.to_dtype(dtype).unwrap());
                        let y = reference_bn_relu(&h2, &gamma, &beta, if train { None } else { Some((&stats.0, &stats.1)) });
                        reference_pool(&y)
                    },
                );
            }
        }
    }
}

/// The blocks as one op against the same blocks as separate ops (each checked against
/// candle's ops above): values, the input's gradient, every parameter's gradient, and the
/// batch statistics each block reports.
#[test]
fn fused_trunk_matches_its_blocks_in_sequence() {
    use crate::cpu::{FusedBlock, FusedTrunk};
    let mk = |ci, co, k, depthwise, train: bool| FusedBlock {
        ci,
        co,
        k,
        depthwise,
        bn: BatchNormRelu {
            eps: 1e-5,
            running: (!train).then(|| {
                (
                    (0..co).map(|i| 0.05 * i as f64).collect(),
                    (0..co).map(|i| 0.7 + 0.2 * i as f64).collect(),
                )
            }),
            batch_stats: Arc::default(),
            replicas: None,
        },
        saved: Arc::default(),
    };
    for dtype in [DType::F64, DType::F32] {
        for train in [true, false] {
            for image_input in [false, true] {
                // 3 -> 4 (3x3) at 13x10, 4 -> 5 (depthwise + 1x1) at 6x5, 5 -> 3 at 3x2.
                let spec = [(3, 4, 3, false), (4, 5, 1, true), (5, 3, 1, true)];
                let fresh = || -> Vec<FusedBlock> {
                    spec.iter()
                        .map(|&(ci, co, k, dw)| mk(ci, co, k, dw, train))
                        .collect()
                };
                let (trunk, single) = (FusedTrunk::new(fresh()), fresh());
                let mut r = rng(7);
                let params = (randn(&mut r, &[trunk.packed_len()], 0.5) + 0.3).unwrap();
                let x = randn(&mut r, &[3, 3, 13, 10], 1.0);
                let lens: Vec<usize> = single.iter().map(FusedBlock::packed_len).collect();
                check_with(
                    &format!("fused trunk, train={train}, input without gradient={image_input}"),
                    dtype,
                    vec![x, params],
                    image_input as usize,
                    |t| kernels::fused_trunk(&t[0], &t[1], trunk.clone()).unwrap(),
                    |t| {
                        let (mut h, mut off) = (t[0].clone(), 0);
                        for (blk, &n) in single.iter().zip(&lens) {
                            let p = t[1].narrow(0, off, n).unwrap();
                            h = kernels::fused_block(&h, &p, blk.clone()).unwrap();
                            off += n;
                        }
                        h
                    },
                );
                if train {
                    for (a, b) in trunk.blocks.iter().zip(&single) {
                        let (sa, sb) = (
                            a.bn.batch_stats.lock().unwrap().clone().unwrap(),
                            b.bn.batch_stats.lock().unwrap().clone().unwrap(),
                        );
                        let tol = if dtype == DType::F64 { 1e-12 } else { 1e-5 };
                        for (u, v) in sa.0.iter().chain(&sa.1).zip(sb.0.iter().chain(&sb.1)) {
                            assert!(
                                (u - v).abs() <= tol * (1.0 + v.abs()),
                                "batch statistics {u} vs {v}"
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Blocks that do not chain (channels) or inputs too small for the pooling are errors.
#[test]
fn fused_trunk_rejects_mismatched_blocks() {
    use crate::cpu::{FusedBlock, FusedTrunk};
    let mk = |ci, co| FusedBlock {
        ci,
        co,
        k: 1,
        depthwise: false,
        bn: BatchNormRelu {
            eps: 1e-5,
            running: None,
            batch_stats: Arc::default(),
            replicas: None,
        },
        saved: Arc::default(),
    };
    let trunk = FusedTrunk::new(vec![mk(2, 3), mk(4, 2)]);
    let x = Tensor::zeros((1, 2, 8, 8), DType::F32, &candle_core::Device::Cpu).unwrap();
    let p = Tensor::zeros(trunk.packed_len(), DType::F32, &candle_core::Device::Cpu).unwrap();
    let e = kernels::fused_trunk(&x, &p, trunk).unwrap_err().to_string();
    assert!(e.contains("block 2 takes 4 channels"), "{e}");
    let trunk = FusedTrunk::new(vec![mk(2, 3), mk(3, 2)]);
    let x = Tensor::zeros((1, 2, 3, 3), DType::F32, &candle_core::Device::Cpu).unwrap();
    let e = kernels::fused_trunk(&x, &p.narrow(0, 0, trunk.packed_len()).unwrap(), trunk)
        .unwrap_err()
        .to_string();
    assert!(e.contains("smaller than the pooling window"), "{e}");
}

/// The feature layer (dropout -> linear -> ReLU as one op) against candle's ops on the same
/// dropout mask, with and without dropout; batches of one row, of fewer rows than threads and
/// of an odd number of rows split between threads.
#[test]
fn feature_layer_matches_candle() {
    use crate::layers::dropout::{seeded_dropout, SeededDropout};
    for dtype in [DType::F64, DType::F32] {
        for &(b, f, h) in &[(1, 8, 3), (3, 17, 5), (131, 33, 7)] {
            for dropout in [
                None,
                Some(SeededDropout {
                    p: 0.3,
                    seed: 5,
                    offset: 0,
                }),
            ] {
                let mut r = rng(11);
                let x = randn(&mut r, &[b, f], 1.0);
                let w = randn(&mut r, &[h, f], 0.5);
                let bias = randn(&mut r, &[h], 0.5);
                check(
                    &format!("feature layer {b}x{f} -> {h}, dropout {dropout:?}"),
                    dtype,
                    vec![x, w, bias],
                    |t| kernels::feature_layer(&t[0], &t[1], &t[2], dropout).unwrap(),
                    |t| {
                        let x = match dropout {
                            Some(d) => seeded_dropout(&t[0], d.p, d.seed).unwrap(),
                            None => t[0].clone(),
                        };
                        x.matmul(&t[1].t().unwrap())
                            .unwrap()
                            .broadcast_add(&t[2])
                            .unwrap()
                            .relu()
                            .unwrap()
                    },
                );
            }
        }
    }
    // Shapes that do not fit are errors that say what they got.
    let z = |s: &[usize]| Tensor::zeros(s, DType::F32, &candle_core::Device::Cpu).unwrap();
    let e = kernels::feature_layer(&z(&[2, 5]), &z(&[3, 4]), &z(&[3]), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("[2, 5]") && e.contains("[3, 4]"), "{e}");
    // So are empty feature sizes (no panic) and a rate outside [0, 1).
    assert!(kernels::feature_layer(&z(&[2, 0]), &z(&[3, 0]), &z(&[3]), None).is_err());
    assert!(kernels::feature_layer(&z(&[2, 4]), &z(&[0, 4]), &z(&[0]), None).is_err());
    let d = SeededDropout {
        p: 1.0,
        seed: 0,
        offset: 0,
    };
    let e = kernels::feature_layer(&z(&[2, 4]), &z(&[3, 4]), &z(&[3]), Some(d))
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside [0, 1)"), "{e}");
}
