#![no_main]
//! Any bytes given to the AMC reader, against a fixed small skeleton, are a clip or an error,
//! never a panic.

use libfuzzer_sys::fuzz_target;
use mab_motion::skeleton::Skeleton;
use std::path::Path;
use std::sync::OnceLock;

// Bone names as in CMU's skeletons, so CMU-style frames in the seeds match them; a bone without
// degrees of freedom and one with a single axis cover the reader's per-bone channel counts.
const ASF: &str = "\
:version 1.10
:name fuzz
:units
  mass 1.0
  length 0.45
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name lhipjoint
     direction 0.5 -0.7 0.3
     length 2.4
     axis 0 0 0  XYZ
  end
  begin
     id 2
     name lfemur
     direction 0.34202 -0.939693 0
     length 7.1578
     axis 0 0 20  XYZ
    dof rx ry rz
    limits (-160.0 20.0)
           (-70.0 70.0)
           (-60.0 70.0)
  end
  begin
     id 3
     name ltibia
     direction 0.34202 -0.939693 0
     length 7.49137
     axis 0 0 20   XYZ
    dof rx
    limits (-10.0 170.0)
  end
:hierarchy
  begin
    root lhipjoint
    lhipjoint lfemur
    lfemur ltibia
  end
";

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
