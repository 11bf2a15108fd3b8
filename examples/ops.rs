//! Micro-benchmark of the fast CPU kernels at the reference trunk's shapes (batch 128):
//! `cargo run --release --example ops`. `ONLY=<part of a block's name>` times the fused blocks
//! alone (`ONLY=@` all of them), `REPS=` sets the repetitions, `EVAL=1` times their evaluation
//! forward instead of the training one; `ONLY=feature` the feature layer alone.
use candle_core::{DType, Device, Tensor, Var};
use contractive_deq::kernels;
use std::time::Instant;
// As the `cdeq` binary: mimalloc keeps the large buffers' pages between steps.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
fn bench(name: &str, inputs: Vec<Tensor>, f: impl Fn(&[Tensor]) -> Tensor) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let mut best = (f64::MAX, f64::MAX);
    for _ in 0..5 {
        let t = Instant::now();
        let y = f(&ts);
        let t1 = t.elapsed().as_secs_f64();
        let _ = y.sum_all().unwrap().backward().unwrap();
        let t2 = t.elapsed().as_secs_f64() - t1;
        best = (best.0.min(t1), best.1.min(t2));
    }
    println!(
        "{name:<30} fwd {:7.2} ms  bwd {:7.2} ms",
        best.0 * 1e3,
        best.1 * 1e3
    );
}
fn r(s: &[usize]) -> Tensor {
    Tensor::randn(0f32, 1.0, s, &Device::Cpu).unwrap()
}
fn main() {
    contractive_deq::threads::configure_threads();
    let st: kernels::BatchStats = Default::default();
    let bn = |_c: usize| kernels::BatchNormRelu {
        eps: 1e-5,
        running: None,
        batch_stats: st.clone(),
    };
    let _ = bn(0);
    if let Ok(only) = std::env::var("ONLY") {
        if only == "feature" {
            feature();
        } else {
            fused();
        }
        return;
    }
    bench(
        "conv1 1->32 @32",
        vec![r(&[128, 1, 32, 32]), r(&[32, 1, 3, 3]), r(&[32])],
        |t| kernels::conv2d(&t[0], &t[1], &t[2]).unwrap(),
    );
    bench(
        "bnrelu 32@32",
        vec![r(&[128, 32, 32, 32]), r(&[32]), r(&[32])],
        |t| kernels::batch_norm_relu(&t[0], &t[1], &t[2], bn(0)).unwrap(),
    );
    bench("pool 32@32", vec![r(&[128, 32, 32, 32])], |t| {
        kernels::max_pool2(&t[0]).unwrap()
    });
    bench(
        "dw 32@16",
        vec![r(&[128, 32, 16, 16]), r(&[32, 1, 3, 3]), r(&[32])],
        |t| kernels::depthwise_conv3x3(&t[0], &t[1], &t[2]).unwrap(),
    );
    bench(
        "pw 32->64 @16",
        vec![r(&[128, 32, 16, 16]), r(&[64, 32, 1, 1]), r(&[64])],
        |t| kernels::conv2d(&t[0], &t[1], &t[2]).unwrap(),
    );
    bench(
        "bnrelu 64@16",
        vec![r(&[128, 64, 16, 16]), r(&[64]), r(&[64])],
        |t| kernels::batch_norm_relu(&t[0], &t[1], &t[2], bn(0)).unwrap(),
    );
    bench(
        "dw 64@8",
        vec![r(&[128, 64, 8, 8]), r(&[64, 1, 3, 3]), r(&[64])],
        |t| kernels::depthwise_conv3x3(&t[0], &t[1], &t[2]).unwrap(),
    );
    bench(
        "pw 64->64 @8",
        vec![r(&[128, 64, 8, 8]), r(&[64, 64, 1, 1]), r(&[64])],
        |t| kernels::conv2d(&t[0], &t[1], &t[2]).unwrap(),
    );
    bench("fc 1024->24", vec![r(&[128, 1024]), r(&[24, 1024])], |t| {
        t[0].matmul(&t[1].t().unwrap()).unwrap()
    });
    bench(
        "bmm 128x32x32",
        vec![r(&[128, 32, 32]), r(&[128, 32, 32])],
        |t| t[0].matmul(&t[1]).unwrap(),
    );
    let _ = DType::F32;
    fused();
    feature();
}
/// The feature layer at CIFAR-10's sizes, on candle's ops and as the fused op, alternated
/// (`ONLY=feature` alone): forward, and the backward of the whole graph.
fn feature() {
    use contractive_deq::dropout::{seeded_dropout, SeededDropout};
    let d = SeededDropout { p: 0.3, seed: 1 };
    let reps: usize = std::env::var("REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    for _ in 0..reps.div_ceil(5) {
        bench(
            "feature 1024->64 candle ops",
            vec![r(&[128, 1024]), r(&[64, 1024]), r(&[64])],
            |t| {
                seeded_dropout(&t[0], d.p, d.seed)
                    .unwrap()
                    .matmul(&t[1].t().unwrap())
                    .unwrap()
                    .broadcast_add(&t[2])
                    .unwrap()
                    .relu()
                    .unwrap()
            },
        );
        bench(
            "feature 1024->64 fused",
            vec![r(&[128, 1024]), r(&[64, 1024]), r(&[64])],
            |t| kernels::feature_layer(&t[0], &t[1], &t[2], Some(d)).unwrap(),
        );
    }
}
fn fused() {
    use candle_core::CustomOp2;
    use kernels::{BatchNormRelu, FusedBlock};
    let mk = |ci, co, k, dw| FusedBlock {
        ci,
        co,
        k,
        depthwise: dw,
        bn: BatchNormRelu {
            eps: 1e-5,
            // EVAL=1: the evaluation forward (running statistics), one pass per sample.
            running: std::env::var_os("EVAL").map(|_| (vec![0.0; co], vec![1.0; co])),
            batch_stats: Default::default(),
        },
        saved: Default::default(),
    };
    // The op's own forward and backward, without graph bookkeeping (REPS runs, 10 unless set).
    for (name, b, hw) in [
        ("block1 1->32 @32 (MNIST)", mk(1, 32, 3, false), 32),
        ("block1 3->32 @32 (CIFAR)", mk(3, 32, 3, false), 32),
        ("block2 32->64 @16", mk(32, 64, 1, true), 16),
        ("block3 64->64 @8", mk(64, 64, 1, true), 8),
    ] {
        if let Ok(only) = std::env::var("ONLY") {
            if !name.contains(&only) {
                continue;
            }
        }
        let x = r(&[128, b.ci, hw, hw]);
        let xv = Var::from_tensor(&x).unwrap();
        let x = if b.ci <= 3 { x } else { xv.as_tensor().clone() };
        let p = Var::from_tensor(&r(&[b.packed_len()])).unwrap();
        let reps: usize = std::env::var("REPS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(10);
        let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
        for _ in 0..reps {
            let t = Instant::now();
            let y = x.apply_op2(p.as_tensor(), b.clone()).unwrap();
            fwd.push(t.elapsed().as_secs_f64() * 1e3);
            let g = y.ones_like().unwrap();
            let t = Instant::now();
            let _ = b.bwd(&x, p.as_tensor(), &y, &g).unwrap();
            bwd.push(t.elapsed().as_secs_f64() * 1e3);
        }
        // Best and median: the best is the kernel's own speed, the median what a busy
        // machine gives.
        let stat = |v: &mut Vec<f64>| {
            v.sort_by(|a, b| a.total_cmp(b));
            (v[0], v[v.len() / 2])
        };
        let (f, b) = (stat(&mut fwd), stat(&mut bwd));
        println!(
            "{name:<30} fwd {:7.2} ms (median {:7.2})  bwd {:7.2} ms (median {:7.2})",
            f.0, f.1, b.0, b.1
        );
    }
}
