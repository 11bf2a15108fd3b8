#![no_main]
//! Checkpoint loading from arbitrary bytes: the bytes are split into config.toml, state.json
//! and weights.safetensors of a checkpoint folder, which `load` must refuse with an error or
//! load, never panic on.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    contractive_deq_train::checkpoint::fuzz_load(data);
});
