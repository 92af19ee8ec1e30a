//! What projecting a fill onto the take's bone lengths does to its RMSE and BLE on the
//! validation clips, under `mab bench`'s own A/B masks.
//!
//! ```text
//! cargo run --release -p mab-model --example bone_projection [-- MODEL [DATA_DIR]]
//! ```
//!
//! Per setting, RMSE and BLE (mm) of pca, blend and (with MODEL) the network, each as filled
//! and after `fill::bones::project` with the lengths measured on the masked take's own
//! observed frames. BLE is scored against the skeleton's lengths as `mab bench` does.

#[path = "common/mod.rs"]
mod common;

use mab_model::infer::{self, LoadedModel};
use mab_motion::fill::{self, bones, Method};
use mab_motion::masks::CMU_PARENTS;
use mab_motion::metrics::{self, ErrorSums};
use mab_motion::Positions;

fn main() {
    let model = std::env::args()
        .nth(1)
        .map(|p| LoadedModel::load(p).expect("model"));
    let clips = common::validation_clips(2);
    let parents = CMU_PARENTS.to_vec();
    let opts = common::fill_options();
    let names = ["pca", "blend", "mab"];
    println!("RMSE / BLE (mm), as filled -> projected onto the take's bone lengths");
    for setting in common::AB_SETTINGS {
        let mut sums = vec![[ErrorSums::default(), ErrorSums::default()]; names.len()];
        for (name, pos) in &clips {
            let mask = setting.mask(name, pos.frames, pos.points).expect("mask");
            let full = mab_motion::Mask::all_observed(pos.frames, pos.points);
            let truth_lengths =
                metrics::median_bone_lengths(pos, &full, &parents).expect("lengths");
            let lengths = metrics::median_bone_lengths(pos, &mask, &parents).expect("lengths");
            let mut fills = vec![
                fill::fill(Method::Pca, pos, &mask, &opts)
                    .expect("fill")
                    .positions,
                fill::fill(Method::Blend, pos, &mask, &opts)
                    .expect("fill")
                    .positions,
            ];
            if let Some(m) = &model {
                fills.push(infer::fill(m, pos, &mask, 120.0).expect("mab"));
            }
            for (k, f) in fills.into_iter().enumerate() {
                let score = |e: &Positions| {
                    metrics::evaluate(pos, e, &mask, &parents, &truth_lengths).expect("score")
                };
                sums[k][0].add(&score(&f));
                let mut p = f;
                bones::project(&mut p, &mask, &parents, &lengths, 20).expect("project");
                sums[k][1].add(&score(&p));
            }
        }
        let mut line = format!("{} {:>5}", setting.protocol().name(), setting.name());
        for (k, s) in sums.iter().enumerate() {
            if s[0].points == 0 {
                continue;
            }
            line += &format!(
                "  {} {:5.1}/{:4.1} -> {:5.1}/{:4.1}",
                names[k],
                s[0].rmse_mm(),
                s[0].ble_mm(),
                s[1].rmse_mm(),
                s[1].ble_mm()
            );
        }
        println!("{line}");
    }
}
