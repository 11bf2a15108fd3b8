#![no_main]
//! `certify --matrix`'s reader from arbitrary bytes as a `.npy` file: refuse or read,
//! never panic or allocate what the header claims before checking it against the file.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    contractive_deq_train::search::fuzz_matrices(data);
});
