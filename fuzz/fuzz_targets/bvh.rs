#![no_main]
//! Any bytes given to the BVH reader are a skeleton and clip or an error, never a panic.

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = mab_motion::bvh::parse_bvh(text, Path::new("fuzz.bvh"));
    }
});
