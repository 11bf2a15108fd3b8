//! The finite-depth baseline of the graph results: Kipf and Welling's 2-layer GCN,
//! softmax(A relu(A X W1) W2) with 16 hidden units, dropout 0.5, Adam at 0.01 with weight
//! decay 5e-4 (decoupled, candle-nn's AdamW), 200 epochs, on the data of a graph config
//! (the same graph, split and seed; the GCN normalization of A). Prints the test accuracy
//! at the best validation epoch.
//!
//! ```sh
//! cargo run --release -p contractive-deq-train --example gcn_baseline -- \
//!     train/configs/chains.toml --set data.length=50
//! cargo run --release -p contractive-deq-train --example gcn_baseline -- \
//!     train/configs/cora.toml --data-dir ../shared/data/planetoid
//! ```

use std::path::PathBuf;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Module};
use candle_nn::{linear, AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use contractive_deq::graph::Normalization;
use contractive_deq::Backend;
use contractive_deq_train::graph::config::GraphTrainConfig;
use contractive_deq_train::graph::{load_data, score};

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let config = args.next().map(PathBuf::from);
    let (mut sets, mut data_dir) = (Vec::new(), None);
    while let Some(a) = args.next() {
        match (a.as_str(), args.next()) {
            ("--set", Some(v)) => sets.push(v),
            ("--data-dir", Some(v)) => data_dir = Some(PathBuf::from(v)),
            _ => bail!("usage: gcn_baseline CONFIG [--set KEY=VALUE]... [--data-dir DIR]"),
        }
    }
    let Some(config) = config else {
        bail!("usage: gcn_baseline CONFIG [--set KEY=VALUE]... [--data-dir DIR]");
    };
    let mut cfg = GraphTrainConfig::load(&config)?.with_overrides(&sets)?;
    cfg.data.normalization = Normalization::Gcn;
    let dev = Device::Cpu;
    let data = load_data(&cfg, data_dir.as_deref(), &dev)?;
    let (features, classes) = (data.features.dims()[1], data.graph.classes);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let l1 = linear(features, 16, vb.pp("l1"))?;
    let l2 = linear(16, classes, vb.pp("l2"))?;
    let mut opt = AdamW::new(
        vm.all_vars(),
        ParamsAdamW {
            lr: 0.01,
            weight_decay: 5e-4,
            ..Default::default()
        },
    )?;
    let a = &data.adjacency;
    let forward = |train: bool| -> Result<candle_core::Tensor> {
        let x = candle_nn::ops::dropout(&data.features, if train { 0.5 } else { 0.0 })?;
        let h = a.apply(&l1.forward(&x)?, Backend::Auto)?.relu()?;
        let h = candle_nn::ops::dropout(&h, if train { 0.5 } else { 0.0 })?;
        Ok(a.apply(&l2.forward(&h)?, Backend::Auto)?)
    };
    let (mut best_val, mut at_best) = (f64::NEG_INFINITY, (0, 0.0));
    for epoch in 1..=200 {
        let (loss, _) = score(&forward(true)?, &data.labels, &data.train)?;
        opt.backward_step(&loss)?;
        let logits = forward(false)?;
        let (_, val) = score(&logits, &data.labels, &data.validation)?;
        let (_, test) = score(&logits, &data.labels, &data.test)?;
        if val.accuracy > best_val {
            best_val = val.accuracy;
            at_best = (epoch, test.accuracy);
        }
    }
    println!(
        "2-layer GCN on {}: test {:.1}% at the best validation epoch ({}, validation {:.1}%)",
        config.display(),
        100.0 * at_best.1,
        at_best.0,
        100.0 * best_val
    );
    Ok(())
}
