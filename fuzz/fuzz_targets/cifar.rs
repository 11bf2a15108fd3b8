#![no_main]
//! The CIFAR-10 record parser on arbitrary bytes: it may refuse them, never crash.
//! Half the inputs are cut to a whole number of records (the fuzzer would rarely hit a
//! multiple of 3073 bytes by itself), so that the record loop and the label checks run too.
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
    let bytes: Vec<u8> = match data.split_first() {
        Some((flag, rest)) if flag % 2 == 0 => {
            // Repeat the input up to one or two whole records.
            let records = 1 + (*flag as usize / 2) % 2;
            rest.iter().copied().cycle().take(if rest.is_empty() { 0 } else { records * contractive_deq_datasets::cifar::RECORD }).collect()
        }
        _ => data.to_vec(),
    };
    let path = std::path::Path::new("fuzz.bin");
    if contractive_deq_datasets::cifar::parse_records(&bytes, path, &mut set).is_ok() {
        assert_eq!(set.pixels.len(), set.labels.len() * 3072);
        assert!(set.labels.iter().all(|&l| l < 10));
    }
});
