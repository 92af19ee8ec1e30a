//! The fill methods the commands offer: the classical ones of mab-motion and the MAB network
//! (a model file, or the model embedded in the binary).

use mab_model::infer::LoadedModel;
use mab_motion::fill::{self, FillOptions, Filled, Method};
use mab_motion::{Mask, Positions};
use std::path::Path;

pub enum Filler {
    Classical(Method),
    Mab(Box<LoadedModel>),
}

impl Filler {
    /// `name` is linear, spline, pca, blend or mab; `model` is a model file for mab (default:
    /// the embedded one).
    pub fn parse(name: &str, model: Option<&Path>) -> Result<Filler, String> {
        if name != "mab" {
            if model.is_some() {
                return Err("--model only applies to --method mab".into());
            }
            return name
                .parse::<Method>()
                .map(Filler::Classical)
                .map_err(|e| format!("{e}, or mab"));
        }
        let loaded = match model {
            Some(path) => LoadedModel::load(path).map_err(|e| e.to_string())?,
            None => {
                let bytes = mab_model::default_model_bytes().ok_or(
                    "this build has no embedded default model (it embeds \
                     native/mab-model/weights/default.safetensors when that file exists at \
                     build time); pass --model FILE",
                )?;
                LoadedModel::from_bytes(bytes)
                    .map_err(|e| format!("the embedded default model: {e}"))?
            }
        };
        Ok(Filler::Mab(Box::new(loaded)))
    }

    pub fn name(&self) -> &'static str {
        match self {
            Filler::Classical(m) => m.name(),
            Filler::Mab(_) => "mab",
        }
    }

    /// Fills the missing entries of `positions` captured at `fps`. The network needs its own
    /// joints (CMU's 31 points for the default model) in its order.
    pub fn fill(
        &self,
        positions: &Positions,
        mask: &Mask,
        opts: &FillOptions,
        fps: f64,
    ) -> Result<Filled, String> {
        match self {
            Filler::Classical(m) => {
                fill::fill(*m, positions, mask, opts).map_err(|e| e.to_string())
            }
            Filler::Mab(model) => {
                let out = mab_model::infer::fill(model, positions, mask, fps)
                    .map_err(|e| e.to_string())?;
                Ok(open_long_gaps(out, mask, opts.max_gap))
            }
        }
    }
}

/// The classical fillers' rule for the network's output: gaps longer than `max_gap` (when it
/// is not 0) are left open (NaN, unmarked).
fn open_long_gaps(mut positions: Positions, mask: &Mask, max_gap: usize) -> Filled {
    let mut filled = mask.clone();
    filled.data.fill(false);
    for p in 0..mask.points {
        for (first, last) in mask.gaps(p) {
            let open = max_gap > 0 && last - first + 1 > max_gap;
            for f in first..=last {
                if open {
                    let i = (f * positions.points + p) * 3;
                    positions.data[i..i + 3].fill(f64::NAN);
                } else {
                    filled.set(f, p, true);
                }
            }
        }
    }
    Filled { positions, filled }
}
