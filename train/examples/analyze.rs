//! Looks inside a checkpoint's W(u) on a test batch: scales, conditioning, solver behaviour.
use candle_core::{DType, Device};
use contractive_deq::model::Mode;
use contractive_deq::{SolverConfig, SolverKind};
use contractive_deq_train::{checkpoint, data};
use std::sync::Arc;
fn main() -> anyhow::Result<()> {
    // As the `cdeq` binary: the thread settings the kernels are measured with.
    contractive_deq::configure_threads();
    let args: Vec<String> = std::env::args().collect();
    let dev = Device::Cpu;
    let l = checkpoint::load(std::path::Path::new(&args[1]), &dev)?;
    let split = data::load_split(&l.config, Some(std::path::Path::new(&args[2])))?;
    let b = data::batcher(&l.config, Arc::new(split.test), false)?;
    let batch = b.batch(0, 0, &dev)?;
    let u = l.model.features(&batch.images, Mode::Eval)?;
    let (syn, bias) = l.model.deq().synaptic(&u)?;
    let fro = |t: &candle_core::Tensor| -> anyhow::Result<Vec<f32>> {
        Ok(t.sqr()?.sum(2)?.sum(1)?.sqrt()?.to_vec1::<f32>()?)
    };
    let wn = fro(&syn.w)?;
    let rn = fro(&syn.r)?;
    let q = syn.q.flatten_all()?.to_vec1::<f32>()?;
    let mx = |v: &[f32]| v.iter().cloned().fold(f32::MIN, f32::max);
    let mn = |v: &[f32]| v.iter().cloned().fold(f32::MAX, f32::min);
    println!(
        "||W||_F max {:.1} median {:.1}; ||R||_F max {:.1}; q in [{:.3}, {:.3}]; ||B|| max {:.2}",
        mx(&wn),
        {
            let mut s = wn.clone();
            s.sort_by(|a, b| a.total_cmp(b));
            s[s.len() / 2]
        },
        mx(&rn),
        mn(&q),
        mx(&q),
        mx(&fro(&bias.unsqueeze(2)?)?)
    );
    let prob = contractive_deq::solver::Equilibrium::new(
        syn.w.detach(),
        bias.detach(),
        l.config.model.deq.activation,
    )?;
    for (name, cfg) in [
        (
            "anderson",
            SolverConfig {
                max_iter: 500,
                ..Default::default()
            },
        ),
        (
            "pr 0.5",
            SolverConfig {
                method: SolverKind::PeacemanRachford,
                max_iter: 500,
                ..Default::default()
            },
        ),
        (
            "pr 0.05",
            SolverConfig {
                method: SolverKind::PeacemanRachford,
                alpha: 0.05,
                max_iter: 500,
                ..Default::default()
            },
        ),
        (
            "fi 0.1",
            SolverConfig {
                method: SolverKind::ForwardIteration,
                damping: 0.1,
                max_iter: 500,
                ..Default::default()
            },
        ),
    ] {
        let (_, st) = contractive_deq::solver::solve(&prob, &cfg, None)?;
        println!(
            "{name:10} mean steps {:.1} max {} converged {:.3} max residual {:.2e}",
            st.mean_steps(),
            st.max_steps(),
            st.converged_fraction(),
            st.max_residual()
        );
    }
    let _ = DType::F32;
    Ok(())
}
