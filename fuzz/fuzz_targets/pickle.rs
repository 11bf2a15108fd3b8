#![no_main]
//! The Planetoid pickle reader from arbitrary bytes: the pickle machine and every reading
//! of its result (numpy array, CSR matrix, adjacency dict) refuse or read, never panic.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    contractive_deq_datasets::fuzzing::planetoid_pickle(data);
});
