//! How far into a gap the network's correction helps, on the validation clips under
//! `mab bench`'s own A/B masks.
//!
//! ```text
//! cargo run --release -p mab-model --example network_reach -- MODEL [DATA_DIR]
//! ```
//!
//! Per setting, RMSE (mm) after the bone-length projection of: the prior (blend), the network,
//! and the network within `D` frames of the joint's nearest observed frame with the prior
//! beyond, for several `D`. Chosen on validation only.

use std::path::PathBuf;

use mab_model::data;
use mab_model::infer::{self, InferOptions, LoadedModel};
use mab_motion::fill::{self, bones, FillOptions, Method};
use mab_motion::masks::{Setting, CMU_PARENTS};
use mab_motion::metrics::{self, ErrorSums};
use mab_motion::{Mask, Positions};

const REACH: [usize; 7] = [5, 10, 20, 30, 40, 60, 80];

fn main() {
    let model = LoadedModel::load(std::env::args().nth(1).expect("MODEL")).expect("model");
    let dir = std::env::args()
        .nth(2)
        .map(PathBuf::from)
        .unwrap_or_else(|| data::data_dir(None));
    let clips: Vec<(String, Positions)> = data::VALIDATION_CLIPS
        .iter()
        .map(|c| {
            (
                c.to_string(),
                data::load_clip(&dir, c, 120.0).expect("clip"),
            )
        })
        .collect();
    let parents = CMU_PARENTS.to_vec();
    let opts = FillOptions {
        max_gap: 0,
        parents: Some(parents.clone()),
    };
    let raw = InferOptions {
        keep_bone_lengths: false,
        prior_beyond_window: false,
        ..InferOptions::default()
    };
    let settings = [
        Setting::Random { rate: 0.1 },
        Setting::Random { rate: 0.3 },
        Setting::Random { rate: 0.5 },
        Setting::LongGap { gap: 40 },
        Setting::LongGap { gap: 80 },
        Setting::LongGap { gap: 120 },
    ];
    let mut header = String::from("setting   prior    mab");
    for d in REACH {
        header += &format!("  <={d:<3}");
    }
    println!("{header}   (RMSE mm after the projection; prior beyond D frames)");
    for setting in settings {
        let mut sums = vec![ErrorSums::default(); 2 + REACH.len()];
        for (name, pos) in &clips {
            let mask = setting.mask(name, pos.frames, pos.points).expect("mask");
            let full = Mask::all_observed(pos.frames, pos.points);
            let truth_lengths = metrics::median_bone_lengths(pos, &full, &parents).expect("len");
            let prior = fill::fill(Method::Blend, pos, &mask, &opts)
                .expect("fill")
                .positions;
            let (net, _) = infer::fill_with(&model, pos, &mask, 120.0, &raw).expect("mab");
            let dist = mask.frames_to_observed();
            let mut candidates = vec![prior.clone(), net.clone()];
            for reach in REACH {
                let mut c = net.clone();
                for (s, d) in dist.iter().enumerate() {
                    if *d > reach {
                        c.data[3 * s..3 * s + 3].copy_from_slice(&prior.data[3 * s..3 * s + 3]);
                    }
                }
                candidates.push(c);
            }
            for (k, mut c) in candidates.into_iter().enumerate() {
                bones::keep_observed_lengths(&mut c, &mask, &parents).expect("project");
                let e = metrics::evaluate(pos, &c, &mask, &parents, &truth_lengths).expect("score");
                sums[k].add(&e);
            }
        }
        let mut line = format!("{} {:>5}", setting.protocol().name(), setting.name());
        for s in &sums {
            line += &format!(" {:6.2}", s.rmse_mm());
        }
        println!("{line}");
    }
}
