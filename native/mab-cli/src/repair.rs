//! `mab repair`: the repair of DESIGN.md on a take file, with no Blender: the masked bones'
//! rotations over the given (or detected) ranges are rebuilt from filled positions. The repair
//! is `mab_core::repair::Repair`, the one the C ABI's `mab_repair` runs (for `--method mab`
//! the network's windowed fill, the rig mapped by the same built-in rules); this module reads
//! the take and its ranges and writes the repaired take and the report.

use crate::filler::{self, Models};
use clap::Args;
use mab_core::detect::{self, DetectOptions};
use mab_core::repair::Repair;
use mab_motion::kinematics::{self, Pose};
use mab_motion::repair::{self as rep, EdgePolicy, RepairOptions};
use mab_motion::skeleton::{Clip, Skeleton, SourceFormat};
use mab_motion::{bvh, io, Mask};
use serde_json::{json, Value};
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct RepairArgs {
    /// The take: a .bvh file, or an .amc file with its skeleton.
    input: PathBuf,
    /// The ASF skeleton of an .amc take (default: NN.asf beside NN_MM.amc).
    #[arg(long)]
    asf: Option<PathBuf>,
    /// Ranges to repair, DESIGN.md's JSON form: {"ranges": [{"bone", "frame_start",
    /// "frame_end", ...}]}, frames 0-based and inclusive, bones named as in the take.
    #[arg(long, conflicts_with = "detect", required_unless_present = "detect")]
    ranges: Option<PathBuf>,
    /// Find the ranges with the detectors (spikes, frozen joints, bone-length jumps).
    #[arg(long)]
    detect: bool,
    /// The repaired take, BVH (an .amc take is written as the equivalent BVH).
    #[arg(short, long)]
    output: PathBuf,
    /// Write the report (ranges, per-bone length deviations, unmapped bones) as JSON here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// A method of `mab methods` (a classical one also as NAME+bones, projected onto the
    /// take's bone lengths), or mab-raw (the network without that projection). For the network
    /// the rig is mapped onto the model's joints by the built-in rules (CMU ASF names or either
    /// cgspeed BVH naming).
    #[arg(long, default_value = "spline")]
    method: String,
    /// A model file for --method mab (default: the model embedded in this build).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Leave gaps longer than N frames as they are; 0 repairs every range.
    #[arg(long, default_value_t = 0)]
    max_gap: usize,
    /// fill (default) or leave: what to do with ranges that touch the first or last frame.
    #[arg(long, default_value = "fill")]
    edge: String,
    /// Mask only the marked bones' own end points, not every point below them.
    #[arg(long)]
    no_descendants: bool,
}

/// One range in DESIGN.md's form.
struct Marked {
    bone: String,
    first: usize,
    last: usize,
    kind: String,
    score: f64,
}

fn read_ranges(path: &Path, skel: &Skeleton, frames: usize) -> Result<Vec<Marked>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let doc: Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: not JSON: {e}", path.display()))?;
    let list = doc
        .get("ranges")
        .and_then(Value::as_array)
        .ok_or_else(|| format!("{}: expected {{\"ranges\": [...]}}", path.display()))?;
    let mut out = Vec::new();
    for (i, r) in list.iter().enumerate() {
        let at = || format!("{}: ranges[{i}]", path.display());
        let bone = r
            .get("bone")
            .and_then(Value::as_str)
            .ok_or_else(|| format!("{}: no \"bone\" name", at()))?;
        if skel.joint_index(bone).is_none() {
            let names: Vec<&str> = skel.joints.iter().map(|j| j.name.as_str()).collect();
            return Err(format!(
                "{}: unknown bone {bone:?}; the take's bones are {}",
                at(),
                names.join(", ")
            ));
        }
        let frame = |key: &str| -> Result<usize, String> {
            r.get(key)
                .and_then(Value::as_u64)
                .map(|v| v as usize)
                .ok_or_else(|| format!("{}: \"{key}\" must be a frame index (0-based)", at()))
        };
        let (first, last) = (frame("frame_start")?, frame("frame_end")?);
        if first > last || last >= frames {
            return Err(format!(
                "{}: frames {first}..={last} are not inside the take's 0..={}",
                at(),
                frames.saturating_sub(1)
            ));
        }
        out.push(Marked {
            bone: bone.to_string(),
            first,
            last,
            kind: r
                .get("kind")
                .and_then(Value::as_str)
                .unwrap_or("manual")
                .to_string(),
            score: r.get("score").and_then(Value::as_f64).unwrap_or(1.0),
        });
    }
    Ok(out)
}

/// Detected ranges: `mab_core::detect::detect_take` (the detection libmab's
/// `mab_detect_poses` runs for the Blender add-on), every key of a take file present.
fn detected(skel: &Skeleton, poses: &[Pose], fps: f64) -> Result<Vec<Marked>, String> {
    let found = detect::detect_take(skel, poses, None, fps, &DetectOptions::default())
        .map_err(|e| e.to_string())?;
    Ok(found
        .into_iter()
        .map(|r| Marked {
            bone: skel.joints[r.joint].name.clone(),
            first: r.first,
            last: r.last,
            kind: r.kind.name().to_string(),
            score: r.score,
        })
        .collect())
}

/// Channel values of the repaired poses: frames and joints the repair did not touch keep the
/// input's values exactly; rewritten ones are chosen near the previous frame's angles.
fn repaired_clip(
    skel: &Skeleton,
    original: &Clip,
    poses: &[Pose],
    changed: &Mask,
) -> Result<Clip, String> {
    let offsets = skel.channel_offsets();
    let mut out = Clip::new(original.channels, original.fps);
    let mut previous: Option<Vec<f64>> = None;
    for (f, pose) in poses.iter().enumerate() {
        let source = original.frame(f);
        let any = (0..skel.joints.len()).any(|j| changed.observed(f, j));
        let values = if any {
            let mut v = kinematics::pose_to_frame_near(skel, pose, previous.as_deref())
                .map_err(|e| format!("frame {f}: {e}"))?;
            for (j, joint) in skel.joints.iter().enumerate() {
                if !changed.observed(f, j) {
                    let at = offsets[j];
                    let n = joint.channels.len();
                    v[at..at + n].copy_from_slice(&source[at..at + n]);
                }
            }
            v
        } else {
            source.to_vec()
        };
        out.push_frame(&values);
        previous = Some(values);
    }
    Ok(out)
}

/// The take in BVH form: an ASF/AMC take is repaired and written as its BVH equivalent (same
/// joints and points).
fn as_bvh(skel: Skeleton, clip: Clip) -> mab_motion::Result<(Skeleton, Clip)> {
    match skel.source {
        SourceFormat::Asf => bvh::from_asf(&skel, &clip),
        _ => Ok((skel, clip)),
    }
}

pub fn run(args: &RepairArgs) -> Result<(), String> {
    run_with(args, &mut Models::default(), &mut std::io::stdout().lock())
}

/// `run`, with the network's model from `models` and the summary for a person written to `out`.
pub fn run_with(args: &RepairArgs, models: &mut Models, out: &mut dyn Write) -> Result<(), String> {
    let method = filler::parse_with(&args.method, args.model.as_deref(), models)?;
    let edge = match args.edge.as_str() {
        "fill" => EdgePolicy::Fill,
        "leave" => EdgePolicy::Leave,
        other => return Err(format!("--edge must be fill or leave, not {other:?}")),
    };
    let (skel, clip) =
        io::read_motion(&args.input, args.asf.as_deref()).map_err(|e| e.to_string())?;
    let (skel, clip) = as_bvh(skel, clip).map_err(|e| e.to_string())?;
    let poses = kinematics::poses_from_clip(&skel, &clip).map_err(|e| e.to_string())?;
    let marked = match &args.ranges {
        Some(path) => read_ranges(path, &skel, clip.frames)?,
        None => detected(&skel, &poses, clip.fps)?,
    };
    let mut trusted = Mask::all_observed(clip.frames, skel.joints.len());
    for m in &marked {
        if let Some(j) = skel.joint_index(&m.bone) {
            for f in m.first..=m.last {
                trusted.set(f, j, false);
            }
        }
    }
    let opts = RepairOptions {
        mask_descendants: !args.no_descendants,
        max_gap: args.max_gap,
        edge,
    };
    let repair = Repair::new(&skel, &method, None, opts, clip.fps).map_err(|e| match e {
        mab_core::Error::NothingMapped { .. } => {
            format!("{}: {e}; use a classical method", args.input.display())
        }
        e => e.to_string(),
    })?;
    let outcome = repair
        .run(&skel, &poses, &trusted)
        .map_err(|e| format!("{}: {e}", args.input.display()))?;
    let out_clip = repaired_clip(&skel, &clip, &outcome.poses, &outcome.report.changed)?;
    bvh::write_bvh_file(&args.output, &skel, &out_clip).map_err(|e| e.to_string())?;

    let ranges: Vec<Value> = marked
        .iter()
        .map(|m| {
            json!({"bone": m.bone, "frame_start": m.first, "frame_end": m.last, "kind": m.kind, "score": m.score})
        })
        .collect();
    let changed = outcome.report.changed.data.iter().filter(|c| **c).count();
    let frames = (0..clip.frames)
        .filter(|&f| (0..skel.joints.len()).any(|j| outcome.report.changed.observed(f, j)))
        .count();
    if let Some(path) = &args.report {
        let report = json!({
            "input": args.input.display().to_string(),
            "output": args.output.display().to_string(),
            "method": method.name(),
            "ranges": ranges,
            "rotations_rewritten": changed,
            "frames_rewritten": frames,
            "repair": rep::report_json(&outcome.report),
        });
        let text = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())?;
        std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    // The summary is for a person; a reader that stops early (`| head`) is not an error, and
    // everything is already written.
    let _ = writeln!(
        out,
        "{}: {} range(s), {changed} rotation(s) rewritten over {frames} frames; written to {}",
        args.input.display(),
        marked.len(),
        args.output.display()
    );
    for b in &outcome.report.bones {
        let _ = writeln!(
            out,
            "  {:<20} {:>5} frames  mean {:>7.2} mm ({:.2}%)  max {:>7.2} mm ({:.2}%)",
            b.name, b.frames_filled, b.mean_mm, b.mean_percent, b.max_mm, b.max_percent
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(
        input: PathBuf,
        ranges: Option<PathBuf>,
        output: PathBuf,
        report: PathBuf,
    ) -> RepairArgs {
        RepairArgs {
            input,
            asf: None,
            detect: ranges.is_none(),
            ranges,
            output,
            report: Some(report),
            method: "spline".into(),
            model: None,
            max_gap: 0,
            edge: "fill".into(),
            no_descendants: false,
        }
    }

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("mab-cli-repair-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d.join(name)
    }

    /// A ranges file `name` marking `bone` over frames `first..=last`, with `more` (further
    /// fields of the range, each with its leading comma).
    fn ranges_file(name: &str, bone: &str, first: usize, last: usize, more: &str) -> PathBuf {
        let path = temp(name);
        let range =
            format!(r#"{{"bone": "{bone}", "frame_start": {first}, "frame_end": {last}{more}}}"#);
        std::fs::write(&path, format!(r#"{{"ranges": [{range}]}}"#)).unwrap();
        path
    }

    fn read_json(path: &Path) -> Value {
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
    }

    /// Whether every value of `a` is within `tolerance` of `b`'s.
    fn near(a: &[f64], b: &[f64], tolerance: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tolerance)
    }

    #[test]
    fn ranges_repair_only_their_frames_and_bones() {
        let input = mab_motion::cmu::data_dir().join("cmu/bvh/08_01_1.bvh");
        let more = r#", "kind": "manual", "score": 1"#;
        let ranges = ranges_file("ranges.json", "LeftForeArm", 50, 89, more);
        let (out, report) = (temp("out.bvh"), temp("report.json"));
        run(&args(
            input.clone(),
            Some(ranges),
            out.clone(),
            report.clone(),
        ))
        .unwrap();
        let (skel, before) = bvh::read_bvh(&input).unwrap();
        let (_, after) = bvh::read_bvh(&out).unwrap();
        assert_eq!(before.frames, after.frames);
        let offsets = skel.channel_offsets();
        let arm = skel.joint_index("LeftForeArm").unwrap();
        let mut moved = false;
        for f in 0..before.frames {
            for (j, joint) in skel.joints.iter().enumerate() {
                let r = offsets[j]..offsets[j] + joint.channels.len();
                let same = near(&before.frame(f)[r.clone()], &after.frame(f)[r], 1e-4);
                if !(50..90).contains(&f) {
                    assert!(
                        same,
                        "frame {f} joint {} changed outside the range",
                        joint.name
                    );
                } else if j == arm && !same {
                    moved = true;
                }
            }
        }
        assert!(moved, "the masked forearm was rewritten");
        let doc = read_json(&report);
        assert_eq!(doc["ranges"][0]["bone"], "LeftForeArm");
        // The range covers frames 50..=89; the forearm's rewrite is inside it.
        let frames = doc["frames_rewritten"].as_u64().unwrap();
        assert!((1..=40).contains(&frames), "{frames} frames rewritten");
        assert!(doc["rotations_rewritten"].as_u64().unwrap() >= frames);
        assert!(doc["repair"]["bones"]
            .as_array()
            .unwrap()
            .iter()
            .any(|b| b["frames_filled"] == 40));
    }

    #[test]
    fn detect_on_an_asf_take_writes_bvh() {
        let input = mab_motion::cmu::data_dir().join("cmu/subjects/02/02_01.amc");
        let (out, report) = (temp("det.bvh"), temp("det.json"));
        run(&args(input, None, out.clone(), report.clone())).unwrap();
        let (skel, clip) = bvh::read_bvh(&out).unwrap();
        assert_eq!(skel.joints.len(), 31);
        assert_eq!(clip.frames, 343);
        let doc = read_json(&report);
        assert!(doc["ranges"].is_array());
    }

    #[test]
    fn bad_ranges_are_clear_errors() {
        let input = mab_motion::cmu::data_dir().join("cmu/bvh/08_01_1.bvh");
        let (out, report) = (temp("bad.bvh"), temp("bad.json"));
        let ranges = temp("bad-ranges.json");
        // Bad range files, and what the error must name.
        #[rustfmt::skip]
        let cases: [(&str, &[&str]); 3] = [
            (r#"{"ranges": [{"bone": "Tail", "frame_start": 1, "frame_end": 2}]}"#, &["unknown bone \"Tail\"", "LeftForeArm"]),
            (r#"{"ranges": [{"bone": "Head", "frame_start": 10, "frame_end": 9999}]}"#, &["9999", "ranges[0]"]),
            ("not json", &["not JSON"]),
        ];
        for (text, says) in cases {
            std::fs::write(&ranges, text).unwrap();
            let a = args(
                input.clone(),
                Some(ranges.clone()),
                out.clone(),
                report.clone(),
            );
            let e = run(&a).unwrap_err();
            for s in says {
                assert!(e.contains(s), "{text}: the error {e:?} does not name {s:?}");
            }
        }
        let mut a = args(input, Some(ranges), out, report);
        a.method = "mab".into();
        a.model = Some(temp("no-such-model.safetensors"));
        let e = run(&a).unwrap_err();
        assert!(e.contains("no-such-model"), "{e}");
        a.method = "spline".into();
        let e = run(&a).unwrap_err();
        assert!(e.contains("--model only applies to --method mab"), "{e}");
    }

    /// A small seeded (untrained) network of CMU's 31 joints with statistics from a real
    /// clip: the same code path as the trained default, in a fraction of the time.
    fn tiny_model() -> PathBuf {
        use mab_model::{config::Config, modelfile, network, preprocess};
        use mab_motion::masks::{CMU_JOINTS, CMU_PARENTS};
        let cfg = Config {
            encoder_hidden: vec![32, 32],
            attention_heads: 2,
            head_dim: 16,
            lstm_hidden: 16,
            decoder_hidden: vec![32],
            window: 32,
            ..Default::default()
        };
        let (vm, _) = network::init_varmap(&cfg, 5).unwrap();
        let (skel, clip) = io::read_motion(
            &mab_motion::cmu::data_dir().join("cmu/subjects/02/02_02.amc"),
            None,
        )
        .unwrap();
        let pos = kinematics::forward(&skel, &clip).unwrap();
        let joints: Vec<String> = CMU_JOINTS.iter().map(|s| s.to_string()).collect();
        let norm =
            preprocess::Normalisation::from_training(&preprocess::Layout::cmu(), &joints, &[&pos])
                .unwrap();
        let mut file = modelfile::ModelFile::new(cfg, joints, CMU_PARENTS.to_vec());
        file.normalisation = norm.to_json();
        let path = temp("tiny.safetensors");
        modelfile::save(&path, &file, &vm).unwrap();
        path
    }

    #[test]
    fn the_network_repairs_both_cgspeed_namings_and_asf() {
        let model = tiny_model();
        for (file, bone, scheme) in [
            (
                "cmu/bvh/08_01_1.bvh",
                "LeftForeArm",
                "cgspeed-motionbuilder",
            ),
            ("cmu/bvh/131_01.bvh", "LeftElbow", "cgspeed-3dsmax"),
            ("cmu/subjects/02/02_01.amc", "lradius", "cmu-bone-names"),
        ] {
            let input = mab_motion::cmu::data_dir().join(file);
            let ranges = ranges_file(&format!("mab-ranges-{bone}.json"), bone, 40, 79, "");
            let (out, report) = (temp("mab-out.bvh"), temp("mab-report.json"));
            let mut a = args(input.clone(), Some(ranges), out.clone(), report.clone());
            a.method = "mab".into();
            a.model = Some(model.clone());
            run(&a).unwrap_or_else(|e| panic!("{file}: {e}"));
            let doc = read_json(&report);
            assert_eq!(doc["method"], "mab", "{file}");
            assert_eq!(doc["repair"]["joint_map"], scheme, "{file}");
            assert_eq!(doc["repair"]["mapped_joints"], 31, "{file}");
            let (skel, after) = bvh::read_bvh(&out).unwrap();
            let (before_skel, before) = io::read_motion(&input, None).unwrap();
            let (_, before) = as_bvh(before_skel, before).unwrap();
            assert_eq!(before.frames, after.frames, "{file}");
            let offsets = skel.channel_offsets();
            let j = skel.joint_index(bone).unwrap();
            let r = offsets[j]..offsets[j] + skel.joints[j].channels.len();
            let moved = (40..80).any(|f| {
                before.frame(f)[r.clone()]
                    .iter()
                    .zip(&after.frame(f)[r.clone()])
                    .any(|(x, y)| (x - y).abs() > 1e-3)
            });
            assert!(moved, "{file}: the masked {bone} was not rewritten");
            for f in (0..40).chain(80..before.frames) {
                let same = near(before.frame(f), after.frame(f), 1e-4);
                assert!(same, "{file}: frame {f} changed outside the range");
            }
        }
    }

    #[test]
    fn the_embedded_model_or_a_clear_error() {
        let input = mab_motion::cmu::data_dir().join("cmu/bvh/08_01_1.bvh");
        let ranges = ranges_file("emb-ranges.json", "LeftForeArm", 50, 59, "");
        let mut a = args(input, Some(ranges), temp("emb.bvh"), temp("emb.json"));
        a.method = "mab".into();
        match mab_model::default_model_bytes() {
            Some(_) => run(&a).unwrap(),
            None => {
                let e = run(&a).unwrap_err();
                assert!(
                    e.contains("no embedded default model") && e.contains("--model"),
                    "{e}"
                );
            }
        }
    }
}
