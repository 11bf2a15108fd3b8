use candle_core::{DType, Device, Tensor, ModuleT};
use candle_nn::{VarBuilder, VarMap};
use contractive_deq::model::{ClassifierConfig, ImplicitClassifier};
fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let m = ImplicitClassifier::new(ClassifierConfig::default(), vb)?;
    let x = Tensor::randn(0f32, 1.0, (128, 1, 32, 32), &dev)?;
    let y = Tensor::zeros(128, DType::U32, &dev)?;
    for it in 0..4 {
        let t = std::time::Instant::now();
        let f = m.features(&x, contractive_deq::model::Mode::Train{dropout_seed:1})?;
        let t1 = t.elapsed().as_secs_f64();
        let out = m.deq().forward_t(&f, true)?;
        let t2 = t.elapsed().as_secs_f64();
        let logits = out.x.sum_keepdim(1)?.broadcast_as((128,10))?;
        let loss = candle_nn::loss::cross_entropy(&logits, &y)?;
        let g = loss.backward()?;
        let t3 = t.elapsed().as_secs_f64();
        println!("it {it}: trunk fwd {t1:.3} deq fwd {:.3} bwd {:.3}  steps {:.1} ({} grads)", t2-t1, t3-t2, out.stats.mean_steps(), g.get_ids().count());
        let t = std::time::Instant::now();
        let _ = m.forward_t(&x, false)?;
        println!("  eval fwd {:.3}", t.elapsed().as_secs_f64());
    }
    Ok(())
}
