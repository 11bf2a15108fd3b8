#![no_main]
//! The IDX parser on arbitrary bytes: it may refuse them, never crash.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = contractive_deq_datasets::idx::parse_idx(data, std::path::Path::new("fuzz.idx"));
    // Through the gzip path too.
    let dir = std::env::temp_dir().join(format!("cdeq-fuzz-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let (im, lb) = (dir.join("i"), dir.join("l"));
    if std::fs::write(&im, data).is_ok() && std::fs::write(&lb, data).is_ok() {
        let _ = contractive_deq_datasets::idx::read_pair(&im, &lb);
    }
});
