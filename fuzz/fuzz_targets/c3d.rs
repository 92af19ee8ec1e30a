#![no_main]
//! Any bytes given to the C3D reader are a point set or an error, never a panic.

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = mab_motion::c3d::parse_c3d(data, Path::new("fuzz.c3d"));
});
