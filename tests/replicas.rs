//! Data-parallel shards against the whole batch, with no MPI: two threads stand for two
//! replicas, each running the reference classifier on its contiguous rows of a batch, their
//! batch-norm statistics summed through [`ReplicaSum`]. Their logits, their gradients summed,
//! and their running statistics equal one model's on the whole batch (f64, to the order of
//! the additions); without the sum, or with each shard's dropout drawn as a whole batch's,
//! they do not.

mod common;

use std::sync::{Arc, Barrier, Mutex};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{max_abs, max_abs_diff, randn, rng, sorted_vars};
use contractive_deq::model::{seeded_init, ClassifierConfig, ImplicitClassifier, Mode};
use contractive_deq::replica::ReplicaSum;
use contractive_deq::{DeqConfig, SolverConfig};

/// Replicas as threads: each puts its values in its slot, waits for all, and every one adds
/// the slots up in the same order.
#[derive(Debug)]
struct Threads {
    barrier: Barrier,
    slots: Mutex<Vec<Vec<f64>>>,
}

#[derive(Debug)]
struct Replica {
    k: usize,
    all: Arc<Threads>,
}

impl ReplicaSum for Replica {
    fn sum(&self, values: &mut [f64]) {
        self.all.slots.lock().unwrap()[self.k] = values.to_vec();
        self.all.barrier.wait();
        {
            let slots = self.all.slots.lock().unwrap();
            for (i, v) in values.iter_mut().enumerate() {
                *v = slots.iter().map(|s| s[i]).sum();
            }
        }
        // Nobody writes the next sum's values before everyone has read this one's.
        self.all.barrier.wait();
    }
}

fn build() -> (VarMap, ImplicitClassifier) {
    let cfg = ClassifierConfig {
        in_channels: 1,
        features: 16,
        dropout: 0.3,
        deq: DeqConfig {
            solver: SolverConfig {
                tol: 1e-12,
                max_iter: 300,
                stall_patience: 0,
                ..Default::default()
            },
            init_scale: 0.3,
            ..Default::default()
        },
        ..Default::default()
    };
    let vm = VarMap::new();
    let model = ImplicitClassifier::new(
        cfg.clone(),
        VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu),
    )
    .unwrap();
    seeded_init(&vm, 5, &cfg).unwrap();
    (vm, model)
}

/// One replica's (or the whole batch's) step: logits, each variable's gradient of its share
/// of the whole batch's mean loss, and the variables after the running-statistics update.
struct Step {
    logits: Tensor,
    grads: Vec<(String, Option<Tensor>)>,
    vars: Vec<(String, Tensor)>,
}

fn step(
    x: &Tensor,
    labels: &Tensor,
    (lo, hi, whole): (usize, usize, usize),
    replica: Option<Arc<dyn ReplicaSum>>,
    first_row: usize,
) -> Step {
    let (vm, mut model) = build();
    model.set_replicas(replica);
    let (x, labels) = (
        x.narrow(0, lo, hi - lo).unwrap(),
        labels.narrow(0, lo, hi - lo).unwrap(),
    );
    let mode = Mode::Train {
        dropout_seed: 17,
        first_row,
    };
    let out = model.forward_mode(&x, mode).unwrap();
    let share = (hi - lo) as f64 / whole as f64;
    let loss = (candle_nn::loss::cross_entropy(&out.logits, &labels).unwrap() * share).unwrap();
    let g = loss.backward().unwrap();
    let vars = sorted_vars(&vm);
    Step {
        logits: out.logits,
        grads: vars
            .iter()
            .map(|(n, v)| (n.clone(), g.get(v.as_tensor()).cloned()))
            .collect(),
        vars: vars
            .iter()
            .map(|(n, v)| (n.clone(), v.as_tensor().copy().unwrap()))
            .collect(),
    }
}

/// Both shards of a batch of 7 (rows 0..3 and 3..7), on two threads; `synced`: with the
/// statistics summed, `offsets`: with each shard's dropout rows those of the whole batch.
fn shards(x: &Tensor, labels: &Tensor, synced: bool, offsets: bool) -> Vec<Step> {
    let all = Arc::new(Threads {
        barrier: Barrier::new(2),
        slots: Mutex::new(vec![Vec::new(); 2]),
    });
    let rows = [(0, 3), (3, 7)];
    std::thread::scope(|s| {
        let handles: Vec<_> = rows
            .iter()
            .enumerate()
            .map(|(k, &(lo, hi))| {
                let replica: Option<Arc<dyn ReplicaSum>> = synced.then(|| {
                    Arc::new(Replica {
                        k,
                        all: all.clone(),
                    }) as Arc<dyn ReplicaSum>
                });
                let first = if offsets { lo } else { 0 };
                s.spawn(move || step(x, labels, (lo, hi, 7), replica, first))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

fn logits_gap(whole: &Step, parts: &[Step]) -> f64 {
    let cat = Tensor::cat(&[&parts[0].logits, &parts[1].logits], 0).unwrap();
    max_abs_diff(&whole.logits, &cat) / max_abs(&whole.logits)
}

#[test]
fn shards_with_summed_statistics_take_the_whole_batch_step() {
    let x = randn(&mut rng(11), &[7, 1, 32, 32], 1.0);
    let labels = Tensor::new(&[1u32, 0, 3, 9, 4, 4, 7], &Device::Cpu).unwrap();
    let whole = step(&x, &labels, (0, 7, 7), None, 0);
    let parts = shards(&x, &labels, true, true);
    let gap = logits_gap(&whole, &parts);
    assert!(gap < 1e-10, "logits differ by {gap:e} (relative)");
    for (i, (name, g)) in whole.grads.iter().enumerate() {
        match (g, &parts[0].grads[i].1, &parts[1].grads[i].1) {
            (Some(g), Some(a), Some(b)) => {
                let summed = (a + b).unwrap();
                let d = max_abs_diff(g, &summed);
                let scale = max_abs(g);
                // Conv biases before batch norm have a zero gradient in exact arithmetic.
                assert!(
                    d <= 1e-9 * scale || d < 1e-13,
                    "gradient of {name} differs by {d:e} (scale {scale:e})"
                );
            }
            (None, None, None) => assert!(name.contains("running_"), "no gradient for {name}"),
            _ => panic!("{name}: a gradient on some of the steps only"),
        }
    }
    // The running statistics moved with the whole batch's mean and unbiased variance.
    for (i, (name, v)) in whole.vars.iter().enumerate() {
        if name.contains("running_") {
            for p in &parts {
                let d = max_abs_diff(v, &p.vars[i].1);
                assert!(d < 1e-12, "{name} differs by {d:e}");
            }
        }
    }
}

#[test]
fn shards_without_the_sums_or_the_row_offsets_differ_from_the_whole_batch() {
    let x = randn(&mut rng(11), &[7, 1, 32, 32], 1.0);
    let labels = Tensor::new(&[1u32, 0, 3, 9, 4, 4, 7], &Device::Cpu).unwrap();
    let whole = step(&x, &labels, (0, 7, 7), None, 0);
    // Each shard normalized with its own statistics.
    let gap = logits_gap(&whole, &shards(&x, &labels, false, true));
    assert!(
        gap > 1e-3,
        "per-shard batch norm gave the whole batch's logits ({gap:e})"
    );
    // The second shard's dropout masks drawn as rows 0.. of a batch.
    let gap = logits_gap(&whole, &shards(&x, &labels, true, false));
    assert!(
        gap > 1e-3,
        "dropout without row offsets gave the whole batch's logits ({gap:e})"
    );
}

#[test]
fn the_tensor_op_path_refuses_synchronized_batch_norm() {
    let cfg = ClassifierConfig {
        in_channels: 1,
        features: 16,
        backend: contractive_deq::Backend::TensorOps,
        ..Default::default()
    };
    let vm = VarMap::new();
    let mut model =
        ImplicitClassifier::new(cfg, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu))
            .unwrap();
    let all = Arc::new(Threads {
        barrier: Barrier::new(1),
        slots: Mutex::new(vec![Vec::new()]),
    });
    model.set_replicas(Some(Arc::new(Replica { k: 0, all })));
    let x = randn(&mut rng(1), &[2, 1, 32, 32], 1.0);
    let e = match model.forward_mode(&x, Mode::train(3)) {
        Ok(_) => panic!("the tensor-op path ran with replicas"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("CPU kernels only"), "{e}");
    // Evaluation uses the running statistics: nothing to synchronize.
    assert!(model.forward_mode(&x, Mode::Eval).is_ok());
}
