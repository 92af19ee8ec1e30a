//! The benchmark: PROTOCOL.md's accuracy protocols on a split of CMU clips, every filler on
//! the same masks. [`load_clips`] reads a split's clips as the protocols see them, [`run`]
//! fills and evaluates each clip under each setting with each filler and pools the error
//! sums and the seconds spent filling per (setting, category, method). `mab bench` prints
//! and writes the pooled figures.

use crate::fill::Filler;
use crate::{Error, Result};
use mab_motion::fill::FillOptions;
use mab_motion::masks::Setting;
use mab_motion::metrics::{self, ErrorSums};
use mab_motion::{amc, asf, cmu, kinematics, Positions};
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

/// A split: categories, each with its clip names (`NN_MM`).
pub type Split = [(&'static str, &'static [&'static str])];

/// The training run's validation clips as one category, on which every choice is made.
static VALIDATION: [(&str, &[&str]); 1] = [("validation", &mab_model::data::VALIDATION_CLIPS)];

/// The split called `name`: `test` (PROTOCOL.md's suggested test split) or `validation`.
pub fn split(name: &str) -> Result<&'static Split> {
    match name {
        "test" => Ok(&cmu::TEST_SPLIT),
        "validation" => Ok(&VALIDATION),
        other => Err(Error::Invalid(format!(
            "unknown split {other:?} (test or validation)"
        ))),
    }
}

/// A clip as the protocols see it: CMU's 31 world points per frame, blank frames dropped.
pub struct Clip {
    pub name: String,
    pub category: &'static str,
    pub truth: Positions,
    pub parents: Vec<Option<usize>>,
    pub bone_lengths: Vec<f64>,
}

/// The clips of `split` under the data folder `data` (which holds `cmu/subjects`).
pub fn load_clips(data: &Path, split: &Split) -> Result<Vec<Clip>> {
    let mut out = Vec::new();
    for &(category, names) in split {
        for name in names {
            let (asf_path, amc_path) = cmu::clip_paths(data, name);
            let skel = asf::read_asf(&asf_path)?;
            let clip = amc::read_amc(&amc_path, &skel)?.without_blank_frames();
            let truth = kinematics::forward(&skel, &clip)?;
            let points = skel.points();
            if points.len() != 31 {
                return Err(Error::Shape(format!(
                    "{}: expected the 31 CMU points, found {}",
                    asf_path.display(),
                    points.len()
                )));
            }
            out.push(Clip {
                name: name.to_string(),
                category,
                truth,
                parents: points.iter().map(|p| p.parent).collect(),
                bone_lengths: kinematics::rest_point_lengths(&skel)?,
            });
        }
    }
    Ok(out)
}

/// The fill about to run, for a progress display: `done` of `total` fills are finished.
pub struct Step<'a> {
    pub done: usize,
    pub total: usize,
    pub clip: &'a str,
    pub setting: &'a Setting,
    pub method: &'a str,
}

/// The error sums pooled over a category's clips, and the seconds spent filling them.
#[derive(Default)]
pub struct Pooled {
    pub sums: ErrorSums,
    pub seconds: f64,
}

/// The pooled figures of a run, per (setting, category, method).
#[derive(Default)]
pub struct BenchResult {
    /// Keyed by the setting's protocol and name (a setting holds an f64, so it is not a key).
    pooled: HashMap<(String, String, String), Pooled>,
}

impl BenchResult {
    /// The figures of `method` on the clips of `category` under `setting`, if it ran there.
    pub fn get(&self, setting: &Setting, category: &str, method: &str) -> Option<&Pooled> {
        self.pooled
            .get(&(key(setting), category.to_string(), method.to_string()))
    }
}

fn key(s: &Setting) -> String {
    format!("{}:{}", s.protocol(), s.name())
}

/// A fill or an evaluation that failed, with the clip, setting and method it was on.
#[derive(Debug, thiserror::Error)]
#[error("{at}: {error}")]
pub struct Failed {
    pub at: String,
    pub error: Error,
}

/// Fills every clip under every setting with every filler (no gap left open, the clip's
/// skeleton given), evaluates the fill against the clip and pools the sums per (setting,
/// category, method). `progress` is told of each fill before it runs.
pub fn run(
    clips: &[Clip],
    settings: &[Setting],
    fillers: &[Filler],
    progress: &mut dyn FnMut(&Step),
) -> Result<BenchResult, Failed> {
    let total = clips.len() * settings.len() * fillers.len();
    let mut done = 0;
    let mut result = BenchResult::default();
    for clip in clips {
        for setting in settings {
            let at = |method: &str| format!("{} {setting}{method}", clip.name);
            let failed = |at: String| {
                move |e: mab_motion::Error| Failed {
                    at,
                    error: e.into(),
                }
            };
            let mask = setting
                .mask(&clip.name, clip.truth.frames, clip.truth.points)
                .map_err(failed(at("")))?;
            let opts = FillOptions {
                max_gap: 0,
                parents: Some(clip.parents.clone()),
            };
            for filler in fillers {
                let name = filler.name();
                progress(&Step {
                    done,
                    total,
                    clip: &clip.name,
                    setting,
                    method: name,
                });
                let start = Instant::now();
                let filled = filler
                    .fill(&clip.truth, &mask, &opts, cmu::CMU_FPS)
                    .map_err(|error| Failed {
                        at: at(&format!(" {name}")),
                        error,
                    })?;
                let seconds = start.elapsed().as_secs_f64();
                let sums = metrics::evaluate(
                    &clip.truth,
                    &filled.positions,
                    &mask,
                    &clip.parents,
                    &clip.bone_lengths,
                )
                .map_err(failed(at(&format!(" {name}"))))?;
                let entry = result
                    .pooled
                    .entry((key(setting), clip.category.to_string(), name.to_string()))
                    .or_default();
                entry.sums.add(&sums);
                entry.seconds += seconds;
                done += 1;
            }
        }
    }
    Ok(result)
}
