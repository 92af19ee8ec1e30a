#![no_main]
//! Any bytes given to the AMC reader, against a fixed small skeleton, are a clip or an error,
//! never a panic.

use libfuzzer_sys::fuzz_target;
use mab_motion::skeleton::Skeleton;
use std::path::Path;
use std::sync::OnceLock;

// Bone names as in CMU's skeletons, so CMU-style frames in the seeds match them; a bone without
// degrees of freedom and one with a single axis cover the reader's per-bone channel counts. The
// same file is the ASF target's seed and the skeleton the regression replay
// (tests/abi/tests/hostile.rs) reads AMC inputs against.
const ASF: &str = include_str!("../seeds/asf/tiny.asf");

fn skeleton() -> &'static Skeleton {
    static SKEL: OnceLock<Skeleton> = OnceLock::new();
    SKEL.get_or_init(|| {
        mab_motion::asf::parse_asf(ASF, Path::new("fuzz-skeleton.asf"))
            .expect("the embedded skeleton parses")
    })
}

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = mab_motion::amc::parse_amc(text, Path::new("fuzz.amc"), skeleton());
    }
});
