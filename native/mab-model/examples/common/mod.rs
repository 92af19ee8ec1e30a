#![allow(dead_code)]
//! What the validation probes among the examples share: the 16 validation clips, the six
//! settings of protocols A and B (the masks `mab bench` draws), and the fill options.

use std::path::PathBuf;

use mab_model::data;
use mab_motion::fill::FillOptions;
use mab_motion::masks::{Setting, CMU_PARENTS};
use mab_motion::Positions;

/// The paper's settings: protocol A at 10/30/50%, protocol B at 40/80/120 frames.
pub const AB_SETTINGS: [Setting; 6] = [
    Setting::Random { rate: 0.1 },
    Setting::Random { rate: 0.3 },
    Setting::Random { rate: 0.5 },
    Setting::LongGap { gap: 40 },
    Setting::LongGap { gap: 80 },
    Setting::LongGap { gap: 120 },
];

/// The validation clips at 120 fps, read from the command line's argument `arg` (a data
/// folder) or the default data folder.
pub fn validation_clips(arg: usize) -> Vec<(String, Positions)> {
    let dir = std::env::args()
        .nth(arg)
        .map(PathBuf::from)
        .unwrap_or_else(|| data::data_dir(None));
    data::VALIDATION_CLIPS
        .iter()
        .map(|c| {
            (
                c.to_string(),
                data::load_clip(&dir, c, 120.0).expect("clip"),
            )
        })
        .collect()
}

/// Fill every gap, with CMU's parents for points never observed.
pub fn fill_options() -> FillOptions {
    FillOptions {
        max_gap: 0,
        parents: Some(CMU_PARENTS.to_vec()),
    }
}
