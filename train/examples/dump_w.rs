use std::sync::Arc;
fn main() {
    let dev = candle_core::Device::Cpu;
    let l =
        contractive_deq_train::checkpoint::load(std::path::Path::new("results/mnist/best"), &dev)
            .unwrap();
    let (_vm, model) = contractive_deq_train::checkpoint::to_f64(&l, &dev).unwrap();
    let split = contractive_deq_datasets::load(
        contractive_deq_datasets::Kind::Mnist,
        std::path::Path::new("../shared/data/mnist"),
    )
    .unwrap();
    let b = contractive_deq_train::data::batcher(&l.config, Arc::new(split.test), false).unwrap();
    let batch = b.epoch(0, 0, &dev).next().unwrap().unwrap();
    let images = batch
        .images
        .narrow(0, 0, 8)
        .unwrap()
        .to_dtype(candle_core::DType::F64)
        .unwrap();
    let out = model
        .forward_with_stats(&images, contractive_deq::model::Mode::Eval)
        .unwrap();
    let (syn, _) = model.deq().synaptic(&out.features).unwrap();
    syn.w.write_npy("/tmp/wdump/w8.npy").unwrap();
    syn.r.write_npy("/tmp/wdump/r8.npy").unwrap();
    syn.q.write_npy("/tmp/wdump/q8.npy").unwrap();
}
