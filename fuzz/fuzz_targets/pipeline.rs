#![no_main]
//! Parse -> transforms -> batcher on arbitrary bytes: the bytes are an IDX image file (the
//! labels derived from them); what parses is batched (resized, augmented) for a whole epoch.
//! Any input may be refused with an error; none may panic or end an epoch early unnoticed.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    contractive_deq_datasets::fuzzing::pipeline(data);
});
