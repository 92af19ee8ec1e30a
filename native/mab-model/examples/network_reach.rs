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

#[path = "common/mod.rs"]
mod common;

use mab_model::infer::{self, InferOptions, LoadedModel};
use mab_motion::fill::{self, bones, Method};
use mab_motion::masks::CMU_PARENTS;
use mab_motion::metrics::{self, ErrorSums};
use mab_motion::Mask;

const REACH: [usize; 7] = [5, 10, 20, 30, 40, 60, 80];

fn main() {
    let model = LoadedModel::load(std::env::args().nth(1).expect("MODEL")).expect("model");
    let clips = common::validation_clips(2);
    let parents = CMU_PARENTS.to_vec();
    let opts = common::fill_options();
    let raw = InferOptions {
        keep_bone_lengths: false,
        prior_beyond_window: false,
        ..InferOptions::default()
    };
    let mut header = String::from("setting   prior    mab");
    for d in REACH {
        header += &format!("  <={d:<3}");
    }
    println!("{header}   (RMSE mm after the projection; prior beyond D frames)");
    for setting in common::AB_SETTINGS {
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
