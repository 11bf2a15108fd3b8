#![no_main]
//! The CIFAR-10 record parser on arbitrary bytes: it may refuse them, never crash.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut set = contractive_deq_datasets::ImageSet {
        pixels: Vec::new(),
        labels: Vec::new(),
        channels: 3,
        height: 32,
        width: 32,
        classes: Vec::new(),
    };
    let _ = contractive_deq_datasets::cifar::parse_records(data, std::path::Path::new("fuzz.bin"), &mut set);
});
