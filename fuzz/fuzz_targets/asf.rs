#![no_main]
//! Any bytes given to the ASF reader are a skeleton or an error, never a panic.

use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    // The reader takes text; invalid UTF-8 is rejected before it by `read_asf`.
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = mab_motion::asf::parse_asf(text, Path::new("fuzz.asf"));
    }
});
