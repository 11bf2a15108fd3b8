//! Loads a trained checkpoint and solves the equilibria of a few test images with certified
//! forward iteration: the proven error bound of each, against Anderson's answer.
//!
//! `cargo run --release -p contractive-deq-train --example load_and_solve -- CHECKPOINT [DATA]`
//! (for example `results/mnist-discrete/best ../shared/data/mnist`; without DATA the data
//! set is looked for in the cache).

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context};
use candle_core::Device;
use contractive_deq::model::Mode;
use contractive_deq::solver::{solve, Equilibrium};
use contractive_deq::{SolverConfig, SolverKind};
use contractive_deq_train::{checkpoint, data};

fn main() -> anyhow::Result<()> {
    contractive_deq::configure_threads();
    let mut args = std::env::args().skip(1);
    let Some(ck) = args.next() else {
        bail!("usage: load_and_solve CHECKPOINT [DATA_DIR]");
    };
    let data_dir = args.next().map(PathBuf::from);
    let dev = Device::Cpu;
    let l = checkpoint::load(ck.as_ref(), &dev).with_context(|| format!("loading {ck}"))?;
    let split = data::load_split(&l.config, data_dir.as_deref())?;
    let batch = data::batcher(&l.config, Arc::new(split.test), false)?.batch(0, 0, &dev)?;

    // The layer's problem for these images: W(u), b(u), and the certificate of W(u).
    let u = l.model.features(&batch.images, Mode::Eval)?;
    let deq = l.model.deq();
    let (syn, b) = deq.synaptic(&u)?;
    let cert = contractive_deq::layers::deq::contraction(&syn, &deq.config().param)?;
    let problem = Equilibrium::new(syn.w.clone(), b, deq.config().activation)?;

    let certified = SolverConfig {
        method: SolverKind::Certified,
        tol: 1e-6,
        max_iter: 10_000,
        ..Default::default()
    };
    let (x, stats) = solve(&problem.clone().with_contraction(cert)?, &certified, None)?;
    let anderson = SolverConfig {
        method: SolverKind::Anderson,
        tol: 1e-10,
        max_iter: 500,
        ..Default::default()
    };
    let (x_ref, _) = solve(&problem, &anderson, None)?;
    let x = x.to_dtype(candle_core::DType::F64)?.to_vec2::<f64>()?;
    let x_ref = x_ref.to_dtype(candle_core::DType::F64)?.to_vec2::<f64>()?;
    println!("sample  iterations  a-priori bound  certified error  |x - x_anderson| / |x|");
    for i in 0..8.min(x.len()) {
        let diff: f64 = x[i]
            .iter()
            .zip(&x_ref[i])
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        let norm: f64 = x_ref[i]
            .iter()
            .map(|a| a * a)
            .sum::<f64>()
            .sqrt()
            .max(1e-12);
        println!(
            "{i:>6}  {:>10}  {:>14.0}  {:>15.2e}  {:>22.2e}",
            stats.steps[i],
            stats.apriori_steps[i],
            stats.error_bound[i],
            diff / norm
        );
    }
    Ok(())
}
