use candle_core::Device;
use contractive_deq::model::Mode;
use contractive_deq_train::{checkpoint, data};
use std::sync::Arc;
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dev = Device::Cpu;
    let l = checkpoint::load(std::path::Path::new(&args[1]), &dev)?;
    let split = data::load_split(&l.config, Some(std::path::Path::new(&args[2])))?;
    let b = data::batcher(&l.config, Arc::new(split.test), false)?;
    let batch = b.batch(0, 0, &dev)?;
    let u = l.model.features(&batch.images, Mode::Eval)?;
    let (syn, _) = l.model.deq().synaptic(&u)?;
    let c = contractive_deq::deq::contraction(&syn, &l.model.deq().config().param)?;
    let mut s = c.step.clone(); s.sort_by(|a,b| a.total_cmp(b));
    let mut f = c.factor.clone(); f.sort_by(|a,b| a.total_cmp(b));
    println!("step min {:e} med {:e} max {:e}; factor min {} med {} max {}", s[0], s[s.len()/2], s[s.len()-1], f[0], f[f.len()/2], f[f.len()-1]);
    Ok(())
}
