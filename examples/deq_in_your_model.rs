//! A contracting DEQ layer inside your own candle model, trained with candle-nn's AdamW.
//!
//! The model: a linear encoding of 2-D points, the implicit layer x* = relu(W(u) x* + B(u))
//! with W(u) S-contracting by construction, a linear readout. The task: two interleaved
//! spirals. Run with `cargo run --release --example deq_in_your_model`.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{linear, Linear, Optimizer, VarBuilder, VarMap};
use contractive_deq::{ContractiveDeq, DeqConfig};

struct SpiralNet {
    encode: Linear,
    deq: ContractiveDeq,
    readout: Linear,
}

impl SpiralNet {
    fn new(vb: VarBuilder) -> contractive_deq::Result<Self> {
        let cfg = DeqConfig {
            n: 16,
            hidden: vec![32],
            ..Default::default()
        };
        Ok(SpiralNet {
            encode: linear(2, 32, vb.pp("encode"))?,
            deq: ContractiveDeq::new(32, cfg, vb.pp("deq"))?,
            readout: linear(16, 2, vb.pp("readout"))?,
        })
    }

    /// Logits, and the fraction of samples whose equilibrium converged.
    fn forward(&self, points: &Tensor, train: bool) -> contractive_deq::Result<(Tensor, f64)> {
        let u = self.encode.forward(points)?.tanh()?;
        let out = self.deq.forward_t(&u, train)?;
        Ok((
            self.readout.forward(&out.x)?,
            out.stats.converged_fraction(),
        ))
    }
}

/// Two spirals of `n` points each, labels 0 and 1.
fn spirals(n: usize, dev: &Device) -> candle_core::Result<(Tensor, Tensor)> {
    let (mut xy, mut labels) = (Vec::new(), Vec::new());
    for class in 0..2u32 {
        for i in 0..n {
            let r = i as f32 / n as f32;
            let t = 3.5 * r * std::f32::consts::PI + class as f32 * std::f32::consts::PI;
            xy.extend([r * t.cos(), r * t.sin()]);
            labels.push(class);
        }
    }
    Ok((
        Tensor::from_vec(xy, (2 * n, 2), dev)?,
        Tensor::from_vec(labels, 2 * n, dev)?,
    ))
}

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let net = SpiralNet::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    let mut opt = candle_nn::AdamW::new_lr(varmap.all_vars(), 1e-2)?;
    let (points, labels) = spirals(200, &dev)?;
    for epoch in 1..=300 {
        let (logits, converged) = net.forward(&points, true)?;
        let loss = candle_nn::loss::cross_entropy(&logits, &labels)?;
        opt.backward_step(&loss)?;
        if epoch % 50 == 0 {
            let (logits, _) = net.forward(&points, false)?;
            let acc = logits
                .argmax(D::Minus1)?
                .eq(&labels)?
                .to_dtype(DType::F32)?
                .mean_all()?
                .to_scalar::<f32>()?;
            println!(
                "epoch {epoch:>3}: loss {:.4}, accuracy {:.1}%, converged {:.0}%",
                loss.to_scalar::<f32>()?,
                100.0 * acc,
                100.0 * converged
            );
        }
    }
    Ok(())
}
