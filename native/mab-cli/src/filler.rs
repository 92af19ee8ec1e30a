//! The fill methods the commands offer: the classical ones of mab-motion and the MAB network
//! (a model file, or the model embedded in the binary).

use mab_model::infer::{InferOptions, LoadedModel};
use mab_model::methods::{self, Kind};
use mab_motion::fill::{self, FillOptions, Filled, Method};
use mab_motion::masks::CMU_PARENTS;
use mab_motion::{Mask, Positions};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::SystemTime;

/// Models already loaded, so that `mab batch` reads each once for all its jobs. A model file
/// is read again when its size or modification time changes (a model retrained during a run).
#[derive(Default)]
pub struct Models {
    loaded: HashMap<Option<PathBuf>, Loaded>,
}

/// A loaded model and, for a file, the size and modification time it was read at.
struct Loaded {
    stamp: Option<(u64, SystemTime)>,
    model: Arc<LoadedModel>,
}

impl Models {
    /// The model file at `path`, or the embedded default model for `None`.
    pub fn get(&mut self, path: Option<&Path>) -> Result<Arc<LoadedModel>, String> {
        let stamp = match path {
            Some(p) => {
                let meta = std::fs::metadata(p).map_err(|e| format!("{}: {e}", p.display()))?;
                Some((meta.len(), meta.modified().map_err(|e| e.to_string())?))
            }
            None => None,
        };
        let key = path.map(Path::to_path_buf);
        if let Some(hit) = self.loaded.get(&key) {
            if hit.stamp == stamp {
                return Ok(hit.model.clone());
            }
        }
        let model = Arc::new(load_model(path)?);
        self.loaded.insert(
            key,
            Loaded {
                stamp,
                model: model.clone(),
            },
        );
        Ok(model)
    }
}

fn load_model(path: Option<&Path>) -> Result<LoadedModel, String> {
    match path {
        Some(path) => LoadedModel::load(path).map_err(|e| e.to_string()),
        None => {
            let bytes = mab_model::default_model_bytes().ok_or(
                "this build has no embedded default model (it embeds \
                 native/mab-model/weights/default.safetensors when that file exists at \
                 build time); pass --model FILE",
            )?;
            LoadedModel::from_bytes(bytes).map_err(|e| format!("the embedded default model: {e}"))
        }
    }
}

pub enum Filler {
    /// A classical fill; with `keep_bones`, projected onto the take's bone lengths after it
    /// (`NAME+bones`).
    Classical {
        method: Method,
        keep_bones: bool,
        /// `method`'s name, with `+bones` when `keep_bones`.
        name: String,
    },
    /// The network; `raw` (`mab-raw`) is its own fill, without what `mab` adds to it (the
    /// prior past the network's reach, the bone-length projection).
    Mab { model: Arc<LoadedModel>, raw: bool },
}

/// What the bone-length projection is called on a method's name.
const BONES: &str = "+bones";

impl Filler {
    /// `name` is a method of `mab_model::methods` (a classical one optionally with `+bones`), or
    /// mab-raw;
    /// `model` is a model file for mab (default: the embedded one).
    pub fn parse(name: &str, model: Option<&Path>) -> Result<Filler, String> {
        Filler::parse_with(name, model, &mut Models::default())
    }

    /// `parse`, taking the network's model from `models` (loading it there if it is not yet).
    pub fn parse_with(
        name: &str,
        model: Option<&Path>,
        models: &mut Models,
    ) -> Result<Filler, String> {
        // mab-raw is the network without what `mab` adds to it: a variant for comparisons.
        let (base, keep_bones) = match name.strip_suffix(BONES) {
            Some(base) => (base, true),
            None => (name, false),
        };
        let info = match base {
            "mab-raw" if !keep_bones => methods::by_name("mab"),
            _ => methods::by_name(base),
        };
        let unknown = || {
            format!(
                "unknown fill method {name:?}: {} (the classical ones also as NAME{BONES}), or mab-raw",
                methods::names_list()
            )
        };
        match info.map(|i| i.kind) {
            Some(Kind::Classical(method)) => {
                if model.is_some() {
                    return Err("--model only applies to --method mab".into());
                }
                Ok(Filler::Classical {
                    method,
                    keep_bones,
                    name: name.to_string(),
                })
            }
            Some(Kind::Network) if !keep_bones => Ok(Filler::Mab {
                model: models.get(model)?,
                raw: base == "mab-raw",
            }),
            _ => Err(unknown()),
        }
    }

    pub fn name(&self) -> &str {
        match self {
            Filler::Classical { name, .. } => name,
            Filler::Mab { raw: false, .. } => "mab",
            Filler::Mab { raw: true, .. } => "mab-raw",
        }
    }

    /// The network's model, for `mab` and `mab-raw`.
    pub fn model(&self) -> Option<&LoadedModel> {
        match self {
            Filler::Mab { model, .. } => Some(model),
            Filler::Classical { .. } => None,
        }
    }

    /// Fills the missing entries of `positions` captured at `fps`. The network needs its own
    /// joints (CMU's 31 points for the default model) in its order; a classical fill with
    /// `+bones` needs `opts.parents`, or CMU's 31 points.
    pub fn fill(
        &self,
        positions: &Positions,
        mask: &Mask,
        opts: &FillOptions,
        fps: f64,
    ) -> Result<Filled, String> {
        match self {
            Filler::Classical {
                method, keep_bones, ..
            } => {
                let kind = Kind::Classical(*method);
                let none = InferOptions::default();
                let mut out = methods::fill(kind, None, positions, mask, opts, fps, &none)
                    .map_err(|e| e.to_string())?;
                if *keep_bones {
                    let parents = match &opts.parents {
                        Some(p) => p.clone(),
                        None if positions.points == CMU_PARENTS.len() => CMU_PARENTS.to_vec(),
                        None => {
                            return Err(format!(
                                "{}: the bone-length projection needs a skeleton, and these \
                                 {} points have none",
                                self.name(),
                                positions.points
                            ))
                        }
                    };
                    // Gaps left open (NaN) stay open: only what the fill wrote moves.
                    let movable = unfilled(&out.filled);
                    fill::bones::keep_observed_lengths(&mut out.positions, &movable, &parents)
                        .map_err(|e| e.to_string())?;
                }
                Ok(out)
            }
            Filler::Mab { model, raw } => {
                // mab-raw is the network alone: neither the projection nor the prior past
                // the network's reach.
                let opts_infer = InferOptions {
                    keep_bone_lengths: !*raw,
                    prior_beyond_window: !*raw,
                    ..InferOptions::default()
                };
                methods::fill(
                    Kind::Network,
                    Some(model),
                    positions,
                    mask,
                    opts,
                    fps,
                    &opts_infer,
                )
                .map_err(|e| e.to_string())
            }
        }
    }
}

/// A mask for the projection that marks missing only what the fill wrote: observed entries
/// and gaps left open (NaN) stay as they are.
fn unfilled(filled: &Mask) -> Mask {
    let mut m = filled.clone();
    for o in m.data.iter_mut() {
        *o = !*o;
    }
    m
}
