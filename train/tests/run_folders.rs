//! Run folders and checkpoints: protection of existing runs, exact or refused resumes,
//! crash-safe checkpoint swaps, loading arbitrary bytes, and data checked against the model.

mod common;

use common::*;
use std::path::Path;

/// A fresh run never overwrites another run's files unless told to, a resume refuses a
/// different config and a corrupt optimizer file, and eval does not need the optimizer file.
#[test]
fn run_folders_are_protected_and_resume_is_exact_or_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_config(dir.path(), "");
    let data = mnist();
    let out = dir.path().join("run");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("metrics.jsonl"), "{\"epoch\": 1}\n").unwrap();
    let o = train_tiny(&cfg, &out);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("metrics.jsonl") && e.contains("--force"),
        "{e}"
    );
    let kept = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert_eq!(kept, "{\"epoch\": 1}\n");
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--data-dir",
        s(&data),
        "--out",
        s(&out),
        "--no-plots",
        "--max-steps",
        "3",
        "--force",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(out.join("last/state.json").is_file());
    // A best/ alone is protected too.
    let other = dir.path().join("other");
    std::fs::create_dir_all(other.join("best")).unwrap();
    let o = train_tiny(&cfg, &other);
    assert!(
        !o.status.success() && stderr(&o).contains("best"),
        "{}",
        stderr(&o)
    );
    // --resume with a different config is refused, naming the saved one; --set too.
    let changed = dir.path().join("changed.toml");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("lr = 1e-3", "lr = 2e-3");
    std::fs::write(&changed, text).unwrap();
    let o = cdeq(&[
        "train",
        "--resume",
        "--config",
        s(&changed),
        "--out",
        s(&out),
        "--data-dir",
        s(&data),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("config.toml"),
        "{}",
        stderr(&o)
    );
    let o = cdeq(&[
        "train",
        "--resume",
        "--out",
        s(&out),
        "--set",
        "optimizer.lr=2e-3",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--set"),
        "{}",
        stderr(&o)
    );
    let resume = [
        "train",
        "--resume",
        "--out",
        s(&out),
        "--data-dir",
        s(&data),
        "--no-plots",
    ];
    // The weight average of a run that keeps one: missing or short of a variable, refused.
    let ema = out.join("last/ema.safetensors");
    let saved = std::fs::read(&ema).unwrap();
    std::fs::remove_file(&ema).unwrap();
    let o = cdeq(&resume);
    assert!(
        !o.status.success() && stderr(&o).contains("ema.safetensors"),
        "{}",
        stderr(&o)
    );
    let mut partial = std::collections::HashMap::new();
    partial.insert(
        "head.bias".to_string(),
        candle_core::Tensor::zeros(10, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&partial, &ema).unwrap();
    let o = cdeq(&resume);
    assert!(
        !o.status.success() && stderr(&o).contains("no variable"),
        "{}",
        stderr(&o)
    );
    std::fs::write(&ema, saved).unwrap();
    // A corrupt optimizer file: resume refuses, eval does not care.
    std::fs::write(out.join("last/optimizer.safetensors"), b"not safetensors").unwrap();
    let o = cdeq(&resume);
    assert!(
        !o.status.success() && stderr(&o).contains("optimizer"),
        "{}",
        stderr(&o)
    );
    let o = cdeq(&[
        "eval",
        "--checkpoint",
        s(&out.join("last")),
        "--data-dir",
        s(&data),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // An optimizer file without the moments: refused, not reset to zero.
    let empty: std::collections::HashMap<String, candle_core::Tensor> = Default::default();
    candle_core::safetensors::save(&empty, out.join("last/optimizer.safetensors")).unwrap();
    let o = cdeq(&resume);
    assert!(
        !o.status.success() && stderr(&o).contains("missing"),
        "{}",
        stderr(&o)
    );
}

/// A data set whose class count differs from the model's is refused up front, naming both.
#[test]
fn a_class_count_mismatch_is_named_before_training() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("folder");
    for split in ["train", "test"] {
        for c in 0..12 {
            let d = data.join(split).join(format!("class{c:02}"));
            std::fs::create_dir_all(&d).unwrap();
            image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([x as u8, y as u8, c as u8]))
                .save(d.join("0.png"))
                .unwrap();
        }
    }
    let cfg = root().join("train/configs/cifar10-quick.toml");
    let out = dir.path().join("run");
    let o = cdeq(&[
        "train",
        "--config",
        s(&cfg),
        "--data-dir",
        s(&data),
        "--out",
        s(&out),
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("12 classes") && e.contains("model.classes is 10"),
        "{e}"
    );
    assert!(!out.join("last").exists());
}

/// Every state an interrupted checkpoint swap can leave on disk is recovered by `load`:
/// only the previous copy, only a complete new copy, an incomplete new copy beside the
/// previous one, and the normal state beside leftovers.
#[test]
fn an_interrupted_checkpoint_swap_is_recovered_at_every_point() {
    use contractive_deq_train::{checkpoint, config::TrainConfig};
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig::load(&root().join("train/configs/mnist-quick.toml")).unwrap();
    let (vm, _) = checkpoint::build(&cfg, &candle_core::Device::Cpu).unwrap();
    let state = |epoch: usize| run_state(epoch, 0);
    let last = dir.path().join("last");
    let (tmp, old) = (dir.path().join(".last.tmp"), dir.path().join(".last.old"));
    let opt = Default::default();
    let epoch = |p: &Path| {
        checkpoint::load(p, &candle_core::Device::Cpu)
            .unwrap()
            .state
            .epoch
    };
    checkpoint::save(&last, &vm, &opt, &cfg, &state(1), None, None).unwrap();
    checkpoint::save(&last, &vm, &opt, &cfg, &state(2), None, None).unwrap();
    assert_eq!(epoch(&last), 2);
    assert!(!tmp.exists() && !old.exists());
    // Crash after "last -> .last.old", before ".last.tmp -> last": the new copy is complete.
    checkpoint::save(
        &dir.path().join("scratch"),
        &vm,
        &opt,
        &cfg,
        &state(3),
        None,
        None,
    )
    .unwrap();
    std::fs::rename(&last, &old).unwrap();
    std::fs::rename(dir.path().join("scratch"), &tmp).unwrap();
    std::fs::write(tmp.join(".complete"), b"").unwrap();
    assert_eq!(epoch(&last), 3);
    // The same with the new copy not yet marked complete: the previous copy.
    std::fs::remove_file(tmp.join(".complete")).unwrap();
    assert_eq!(epoch(&last), 2);
    // Only the previous copy.
    std::fs::remove_dir_all(&tmp).unwrap();
    assert_eq!(epoch(&last), 2);
    // A save from that state keeps a checkpoint and ends clean.
    checkpoint::save(&last, &vm, &opt, &cfg, &state(4), None, None).unwrap();
    assert_eq!(epoch(&last), 4);
    assert!(!tmp.exists() && !old.exists());
    // The normal state beside leftovers: the final folder wins.
    checkpoint::save(
        &dir.path().join("scratch"),
        &vm,
        &opt,
        &cfg,
        &state(9),
        None,
        None,
    )
    .unwrap();
    std::fs::rename(dir.path().join("scratch"), &old).unwrap();
    assert_eq!(epoch(&last), 4);
    // And a fresh run refuses a folder holding only leftovers.
    std::fs::remove_dir_all(&last).unwrap();
    let o = train_tiny(&tiny_config(dir.path(), ""), dir.path());
    assert!(
        !o.status.success() && stderr(&o).contains(".last.old"),
        "{}",
        stderr(&o)
    );
}

#[cfg(unix)]
#[test]
fn every_file_of_a_checkpoint_has_one_mode() {
    use contractive_deq_train::{checkpoint, config::TrainConfig};
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig::load(&root().join("train/configs/mnist-quick.toml")).unwrap();
    let (vm, _) = checkpoint::build(&cfg, &candle_core::Device::Cpu).unwrap();
    let last = dir.path().join("last");
    let ema = std::collections::HashMap::new();
    checkpoint::save(
        &last,
        &vm,
        &Default::default(),
        &cfg,
        &run_state(1, 0),
        Some(&ema),
        None,
    )
    .unwrap();
    let mode = |f: &str| {
        std::fs::metadata(last.join(f))
            .unwrap()
            .permissions()
            .mode()
            & 0o777
    };
    let want = mode("config.toml");
    for f in [
        "weights.safetensors",
        "optimizer.safetensors",
        "ema.safetensors",
        "state.json",
    ] {
        assert_eq!(mode(f), want, "{f}: {:o}, config.toml {want:o}", mode(f));
    }
}

#[test]
fn a_reader_beside_a_writer_sees_the_old_or_the_new_checkpoint_never_the_swap() {
    use contractive_deq_train::{checkpoint, config::TrainConfig};
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig::load(&root().join("train/configs/mnist-quick.toml")).unwrap();
    let dev = candle_core::Device::Cpu;
    let (vm, _) = checkpoint::build(&cfg, &dev).unwrap();
    let last = dir.path().join("last");
    // Each save's weights carry its epoch (one variable filled with it), so that a mix of
    // one save's state and another's weights is seen.
    let marker = {
        let data = vm.data().lock().unwrap();
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        names[0].clone()
    };
    let stamp = |vm: &candle_nn::VarMap, epoch: usize| {
        let data = vm.data().lock().unwrap();
        let v = &data[&marker];
        v.set(&(v.ones_like().unwrap() * epoch as f64).unwrap())
            .unwrap();
    };
    let opt = Default::default();
    stamp(&vm, 1);
    checkpoint::save(&last, &vm, &opt, &cfg, &run_state(1, 0), None, None).unwrap();
    let stop = AtomicBool::new(false);
    let saves = AtomicUsize::new(0);
    // Stops the writer however the reads end (a failed read must fail the test, not hang it).
    struct StopOnDrop<'a>(&'a AtomicBool);
    impl Drop for StopOnDrop<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Relaxed);
        }
    }
    std::thread::scope(|scope| {
        let _stop = StopOnDrop(&stop);
        let writer = scope.spawn(|| {
            let mut epoch = 1;
            while !stop.load(Ordering::Relaxed) {
                epoch += 1;
                stamp(&vm, epoch);
                checkpoint::save(&last, &vm, &opt, &cfg, &run_state(epoch, 0), None, None).unwrap();
                saves.fetch_add(1, Ordering::Relaxed);
            }
        });
        // Reads go on until the folder was replaced many times during them (not vacuous),
        // however fast this machine's disk writes compared with its reads.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
        let mut i = 0;
        while i < 300 || saves.load(Ordering::Relaxed) < 30 {
            assert!(
                std::time::Instant::now() < deadline,
                "only {} saves during {i} reads in 120 s",
                saves.load(Ordering::Relaxed)
            );
            let l = checkpoint::load(&last, &dev)
                .unwrap_or_else(|e| panic!("read {i} beside the writer: {e:#}"));
            let data = l.varmap.data().lock().unwrap();
            let w: Vec<f32> = data[&marker]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(
                w[0] as usize, l.state.epoch,
                "read {i}: the weights of one save with the state of another"
            );
            i += 1;
        }
        stop.store(true, Ordering::Relaxed);
        writer.join().unwrap();
    });
}

/// The checkpoint fuzz target's entry point on mutations of a real checkpoint's files and on
/// random bytes: `load` refuses or loads, never panics.
#[test]
fn checkpoint_loading_survives_random_and_mutated_bytes() {
    use contractive_deq_train::{checkpoint, config::TrainConfig};
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let cfg = TrainConfig::load(&root().join("train/configs/mnist-quick.toml")).unwrap();
    let (vm, _) = checkpoint::build(&cfg, &candle_core::Device::Cpu).unwrap();
    let st = run_state(1, 3);
    let ck = dir.path().join("ck");
    checkpoint::save(&ck, &vm, &Default::default(), &cfg, &st, None, None).unwrap();
    let read = |f: &str| std::fs::read(ck.join(f)).unwrap();
    let (c, s, w) = (
        read("config.toml"),
        read("state.json"),
        read("weights.safetensors"),
    );
    let join = |c: &[u8], s: &[u8], w: &[u8]| [c, &[0xff], s, &[0xff], w].concat();
    checkpoint::fuzz_load(&join(&c, &s, &w));
    assert!(checkpoint::load(&ck, &candle_core::Device::Cpu).is_ok());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for k in 0..150 {
        let (mut c, mut s, mut w) = (c.clone(), s.clone(), w.clone());
        let target = match k % 3 {
            0 => &mut c,
            1 => &mut s,
            _ => &mut w,
        };
        // Header and small files get byte flips; the weights also get truncations.
        for _ in 0..rng.random_range(1..4) {
            let i = rng.random_range(0..target.len().min(4096));
            target[i] = rng.random();
        }
        if rng.random_bool(0.3) {
            let keep = rng.random_range(0..target.len());
            target.truncate(keep);
        }
        let c: Vec<u8> = c
            .into_iter()
            .map(|b| if b == 0xff { 0xfe } else { b })
            .collect();
        let s: Vec<u8> = s
            .into_iter()
            .map(|b| if b == 0xff { 0xfe } else { b })
            .collect();
        checkpoint::fuzz_load(&join(&c, &s, &w));
        let junk: Vec<u8> = (0..rng.random_range(0..200))
            .map(|_| rng.random())
            .collect();
        checkpoint::fuzz_load(&junk);
    }
}

/// `bench` on a training set that gives no batch is an error, not a remainder-by-zero panic
/// (the config refuses `train_limit = 0`; the library call is checked on its own here).
#[test]
fn bench_on_an_empty_training_set_is_an_error() {
    use contractive_deq_train::{bench, config::TrainConfig};
    let mut cfg = TrainConfig::load(&root().join("train/configs/mnist-quick.toml")).unwrap();
    cfg.data.train_limit = Some(0);
    let e = bench::bench(
        &cfg,
        Some(&mnist()),
        1,
        1,
        1,
        None,
        &candle_core::Device::Cpu,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no batch"), "{e}");
}
