#![no_main]
//! Any bytes given to the model loader are a model or an error, never a panic.

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = mab_model::modelfile::load_bytes(data);
});
