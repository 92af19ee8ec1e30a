//! Fillers: a fill method made ready to fill, a classical one or the network with its model.
//! Their fill is `mab_model::methods::fill`, the one dispatch over the methods; the command
//! line parses method names into a [`Filler`] (`NAME+bones`, `mab-raw`), the C ABI makes one
//! from a `mab_method` value ([`Filler::of_kind`]).

use crate::{Error, Result};
use mab_model::infer::{InferOptions, LoadedModel};
use mab_model::methods::{self, Kind};
use mab_motion::fill::{self, FillOptions, Filled, Method};
use mab_motion::masks::CMU_PARENTS;
use mab_motion::{Mask, Positions};
use std::sync::Arc;

pub enum Filler {
    /// A classical fill; with `keep_bones`, projected onto the take's bone lengths after it
    /// (`NAME+bones`).
    Classical {
        method: Method,
        keep_bones: bool,
        /// The registry's name of `method`, with `+bones` when `keep_bones`.
        name: String,
    },
    /// The network; `raw` (`mab-raw`) is its own fill, without what `mab` adds to it (the
    /// prior past the network's reach, the bone-length projection).
    Mab { model: Arc<LoadedModel>, raw: bool },
}

/// What the bone-length projection is called on a method's name.
pub const BONES: &str = "+bones";

impl Filler {
    /// A classical filler, projected onto the take's bone lengths with `keep_bones`.
    pub fn classical(method: Method, keep_bones: bool) -> Filler {
        let base = methods::METHODS
            .iter()
            .find(|m| m.kind == Kind::Classical(method))
            .map_or(method.name(), |m| m.name);
        let name = match keep_bones {
            true => format!("{base}{BONES}"),
            false => base.to_string(),
        };
        Filler::Classical {
            method,
            keep_bones,
            name,
        }
    }

    /// The filler of a registry method: a classical one as it is, the network (as `mab`)
    /// with `model`, which it needs; a classical method ignores `model`.
    pub fn of_kind(kind: Kind, model: Option<Arc<LoadedModel>>) -> Result<Filler> {
        match kind {
            Kind::Classical(method) => Ok(Filler::classical(method, false)),
            Kind::Network => match model {
                Some(model) => Ok(Filler::Mab { model, raw: false }),
                None => Err(Error::ModelRequired(
                    "method MAB_METHOD_MAB needs a model; pass one".into(),
                )),
            },
        }
    }

    /// Its name: a registry name, a classical one with `+bones` when it projects, or
    /// `mab-raw`.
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
    ) -> Result<Filled> {
        match self {
            Filler::Classical {
                method, keep_bones, ..
            } => {
                let kind = Kind::Classical(*method);
                let none = InferOptions::default();
                let mut out = methods::fill(kind, None, positions, mask, opts, fps, &none)?;
                if *keep_bones {
                    let parents = match &opts.parents {
                        Some(p) => p.clone(),
                        None if positions.points == CMU_PARENTS.len() => CMU_PARENTS.to_vec(),
                        None => {
                            return Err(Error::Invalid(format!(
                                "{}: the bone-length projection needs a skeleton, and these \
                                 {} points have none",
                                self.name(),
                                positions.points
                            )))
                        }
                    };
                    // Gaps left open (NaN) stay open: only what the fill wrote moves.
                    let movable = unfilled(&out.filled);
                    fill::bones::keep_observed_lengths(&mut out.positions, &movable, &parents)?;
                }
                Ok(out)
            }
            Filler::Mab { model, raw } => {
                // mab-raw is the network alone: neither the projection nor the prior past
                // the network's reach.
                let infer = InferOptions {
                    keep_bone_lengths: !*raw,
                    prior_beyond_window: !*raw,
                    ..InferOptions::default()
                };
                let kind = Kind::Network;
                Ok(methods::fill(
                    kind,
                    Some(model),
                    positions,
                    mask,
                    opts,
                    fps,
                    &infer,
                )?)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_the_registry_s_with_the_projection_said() {
        for m in Method::ALL {
            let plain = Filler::classical(m, false);
            let info = methods::by_name(plain.name()).unwrap();
            assert_eq!(info.kind, Kind::Classical(m));
            let projected = Filler::classical(m, true);
            assert_eq!(projected.name(), format!("{}{BONES}", plain.name()));
            assert!(projected.model().is_none());
        }
    }

    #[test]
    fn the_projection_needs_a_skeleton_beyond_cmu() {
        let mut mask = Mask::all_observed(20, 3);
        mask.set(10, 1, false);
        let mut p = Positions::zeros(20, 3);
        p.data
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = i as f64 * 0.01);
        let f = Filler::classical(Method::Linear, true);
        let e = f
            .fill(&p, &mask, &FillOptions::default(), 120.0)
            .unwrap_err();
        assert!(e.to_string().contains("needs a skeleton"), "{e}");
        let opts = FillOptions {
            max_gap: 0,
            parents: Some(vec![None, Some(0), Some(1)]),
        };
        let out = f.fill(&p, &mask, &opts, 120.0).unwrap();
        assert!(out.filled.observed(10, 1));
        assert!(out.positions.get(10, 1).is_finite());
    }
}
