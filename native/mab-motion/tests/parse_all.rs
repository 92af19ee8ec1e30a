//! Every ASF, AMC and BVH file of the shared data parses, the counts agree with
//! `shared/data/README.md` and PROTOCOL.md, and BVH survives write → read exactly (CMU BVH and
//! foreign files as read, and `from_asf` conversions of AMC clips).
//!
//! The data folder is `$MAB_DATA`, else `<repo>/../shared/data`. Without it these tests fail,
//! unless `MAB_ALLOW_NO_DATA=1` says that is expected.

use mab_motion::rotation::{compose_inner_first, compose_outer_first};
use mab_motion::skeleton::{Axis, Channel, Clip, Skeleton, SourceFormat};
use mab_motion::{amc, asf, bvh, io};
use std::path::Path;

mod common;
use common::{data_dir, files_with, CMU_ORDER};

fn rel(dir: &Path, p: &Path) -> String {
    p.strip_prefix(dir).unwrap_or(p).display().to_string()
}

/// Lines of an AMC text that are neither blank, comment nor header (frame numbers and bone
/// lines), counted without the parser.
fn amc_body_lines(text: &str) -> usize {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#') && !l.starts_with(':'))
        .count()
}

#[test]
fn every_file_parses_and_counts_match_the_readme() {
    let Some(dir) = data_dir() else { return };
    let mut failures: Vec<String> = Vec::new();
    let mut fail = |what: String| failures.push(what);

    // Skeletons.
    let asfs = files_with(&dir, "asf");
    let subjects: Vec<_> = asfs
        .iter()
        .filter(|p| p.starts_with(dir.join("cmu/subjects")))
        .collect();
    if subjects.len() != 17 {
        fail(format!("{} CMU subjects, README says 17", subjects.len()));
    }
    for p in &asfs {
        match asf::read_asf(p) {
            Ok(s) => {
                let names: Vec<&str> = s.joints.iter().map(|j| j.name.as_str()).collect();
                if names != CMU_ORDER {
                    fail(format!(
                        "{}: joints {names:?}, not PROTOCOL.md's order",
                        rel(&dir, p)
                    ));
                }
                let with_dof = s.joints.iter().filter(|j| !j.channels.is_empty()).count();
                if with_dof != 29 {
                    fail(format!(
                        "{}: {with_dof} joints with dof, README says 29",
                        rel(&dir, p)
                    ));
                }
                if s.metres_per_unit != 0.0254 / 0.45 || !s.angles_in_degrees {
                    fail(format!(
                        "{}: units {} m, degrees {}",
                        rel(&dir, p),
                        s.metres_per_unit,
                        s.angles_in_degrees
                    ));
                }
                for j in &s.joints[1..] {
                    let parent_end = s.joints[j.parent.unwrap()].end.unwrap_or_default();
                    if j.offset != parent_end {
                        fail(format!(
                            "{}: {} does not start at its parent's end",
                            rel(&dir, p),
                            j.name
                        ));
                    }
                }
            }
            Err(e) => fail(format!("{}: {e}", rel(&dir, p))),
        }
    }

    // Motion clips, each with its subject's skeleton found by name.
    let amcs = files_with(&dir, "amc");
    if amcs.len() != 171 {
        fail(format!("{} AMC clips, README says 171", amcs.len()));
    }
    let mut amc_frames = 0;
    for p in &amcs {
        match io::read_motion(p, None) {
            Ok((s, c)) => {
                amc_frames += c.frames;
                if c.fps != 120.0 || c.channels != s.channel_count() || c.channels != 62 {
                    fail(format!(
                        "{}: {} channels at {} fps",
                        rel(&dir, p),
                        c.channels,
                        c.fps
                    ));
                }
                let text = std::fs::read_to_string(p).unwrap_or_default();
                let lines = amc_body_lines(&text);
                if lines != c.frames * 30 {
                    fail(format!(
                        "{}: {lines} body lines for {} frames; README says 29 bone lines + 1 number per frame",
                        rel(&dir, p),
                        c.frames
                    ));
                }
            }
            Err(e) => fail(format!("{}: {e}", rel(&dir, p))),
        }
    }
    if amc_frames != 167_281 {
        fail(format!(
            "{amc_frames} AMC frames in all, README says 167,281"
        ));
    }

    // BVH: CMU conversions and foreign rigs.
    let bvhs = files_with(&dir, "bvh");
    let cmu_bvh = dir.join("cmu/bvh");
    let (mut cmu_files, mut cmu_frames, mut mobu, mut max3ds) = (0, 0, 0, 0);
    let (mut bandai, mut daz) = (0, 0);
    for p in &bvhs {
        let (s, c) = match bvh::read_bvh(p) {
            Ok(x) => x,
            Err(e) => {
                fail(format!("{}: {e}", rel(&dir, p)));
                continue;
            }
        };
        let name = rel(&dir, p);
        if s.source != SourceFormat::Bvh || c.channels != s.channel_count() {
            fail(format!("{name}: inconsistent skeleton/clip"));
        }
        if p.starts_with(&cmu_bvh) {
            cmu_files += 1;
            cmu_frames += c.frames;
            if s.joints.len() != 31 || c.fps != 120.0 {
                fail(format!(
                    "{name}: {} joints at {} fps, README says 31 at 120",
                    s.joints.len(),
                    c.fps
                ));
            }
            if s.metres_per_unit != 0.0254 / 0.45 {
                fail(format!(
                    "{name}: guessed {} m/unit, expected CMU units",
                    s.metres_per_unit
                ));
            }
            match (s.joint_index("LeftUpLeg"), s.joint_index("LeftHip")) {
                (Some(_), None) => mobu += 1,
                (None, Some(_)) if s.joint_index("Chest2").is_some() => max3ds += 1,
                _ => fail(format!("{name}: neither cgspeed naming scheme")),
            }
        } else if p.starts_with(dir.join("foreign/bandai22")) {
            bandai += 1;
            let six = s.joints.iter().all(|j| j.channels.len() == 6);
            if s.joints.len() != 22 || c.fps != 30.0 || !six {
                fail(format!(
                    "{name}: {} joints at {} fps (six channels each: {six})",
                    s.joints.len(),
                    c.fps
                ));
            }
            if s.metres_per_unit != 0.01 {
                fail(format!(
                    "{name}: guessed {} m/unit, expected centimetres",
                    s.metres_per_unit
                ));
            }
            // Position channels replace OFFSET: for joints other than the root and Hips they
            // hold the OFFSET itself in every frame (see bvh.rs), which is what that reading needs.
            let offsets = s.channel_offsets();
            for (i, j) in s.joints.iter().enumerate().skip(2) {
                for f in 0..c.frames {
                    let at = offsets[i];
                    let o = j.local_origin(&c.frame(f)[at..at + j.channels.len()]);
                    if (o - j.offset).abs().max_element() > 1e-3 {
                        fail(format!(
                            "{name}: frame {f} moves {} to {o} from its OFFSET {}",
                            j.name, j.offset
                        ));
                        break;
                    }
                }
            }
        } else if p.ends_with("foreign/daz165_02_03.bvh") {
            daz += 1;
            if s.joints.len() != 165 || c.fps != 25.0 || s.metres_per_unit != 0.01 {
                fail(format!(
                    "{name}: {} joints at {} fps, {} m/unit",
                    s.joints.len(),
                    c.fps,
                    s.metres_per_unit
                ));
            }
        }
    }
    if (cmu_files, cmu_frames) != (47, 13_903) {
        fail(format!(
            "{cmu_files} CMU BVH files with {cmu_frames} frames, README says 47 with 13,903"
        ));
    }
    if (mobu, max3ds) != (44, 3) {
        fail(format!(
            "{mobu} MotionBuilder-style and {max3ds} 3dsMax-style files, README says 44 and 3"
        ));
    }
    if (bandai, daz) != (16, 1) {
        fail(format!(
            "{bandai} Bandai files and {daz} daz file, expected 16 and 1"
        ));
    }
    assert!(
        failures.is_empty(),
        "{} failures:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn blank_frames_are_kept() {
    let Some(dir) = data_dir() else { return };
    let (_, c) = io::read_motion(&dir.join("cmu/subjects/09/09_10.amc"), None).unwrap();
    let blank: Vec<bool> = (0..6).map(|f| c.is_blank_frame(f)).collect();
    assert_eq!(blank, [true, true, true, true, false, false]);
    assert_eq!(c.without_blank_frames().frames, c.frames - 4);
}

fn assert_same(a: &(Skeleton, Clip), b: &(Skeleton, Clip), what: &str) {
    let (sa, ca) = a;
    let (sb, cb) = b;
    assert_eq!(sa.joints, sb.joints, "{what}: joints differ");
    assert_eq!(sa.angles_in_degrees, sb.angles_in_degrees, "{what}");
    assert_eq!((ca.frames, ca.channels), (cb.frames, cb.channels), "{what}");
    assert!(
        (ca.fps - cb.fps).abs() <= 1e-9 * ca.fps,
        "{what}: fps {} vs {}",
        ca.fps,
        cb.fps
    );
    if let Some(i) = (0..ca.data.len()).find(|&i| ca.data[i] != cb.data[i]) {
        panic!(
            "{what}: value {i} (frame {}) {} came back as {}",
            i / ca.channels,
            ca.data[i],
            cb.data[i]
        );
    }
}

fn round_trip(skel: &Skeleton, clip: &Clip, what: &str) -> (Skeleton, Clip) {
    let mut text = Vec::new();
    bvh::write_bvh(&mut text, skel, clip).unwrap_or_else(|e| panic!("{what}: write: {e}"));
    let text = String::from_utf8(text).unwrap();
    let back =
        bvh::parse_bvh(&text, Path::new(what)).unwrap_or_else(|e| panic!("{what}: read back: {e}"));
    assert_same(&(skel.clone(), clip.clone()), &back, what);
    // Writing what was read gives the same text again.
    let mut again = Vec::new();
    bvh::write_bvh(&mut again, &back.0, &back.1).unwrap();
    assert!(again == text.as_bytes(), "{what}: second write differs");
    back
}

#[test]
fn every_bvh_round_trips_through_the_writer() {
    let Some(dir) = data_dir() else { return };
    let files = files_with(&dir, "bvh");
    assert!(files.len() >= 47 + 17, "only {} BVH files", files.len());
    for p in &files {
        let (s, c) = bvh::read_bvh(p).unwrap();
        round_trip(&s, &c, &rel(&dir, p));
    }
}

#[test]
fn file_round_trip_through_disk() {
    let Some(dir) = data_dir() else { return };
    let (s, c) = bvh::read_bvh(&dir.join("cmu/bvh/131_01.bvh")).unwrap();
    let out = std::env::temp_dir().join(format!("mab-motion-rt-{}.BVH", std::process::id()));
    bvh::write_bvh_file(&out, &s, &c).unwrap();
    let back = io::read_motion(&out, None).unwrap();
    std::fs::remove_file(&out).ok();
    assert_same(&(s, c), &back, "131_01 via disk");
}

/// The local rotation a joint's channels describe, as a quaternion.
fn local_rotation(s: &Skeleton, clip: &Clip, f: usize, i: usize) -> glam::DQuat {
    let j = &s.joints[i];
    let at = s.channel_offsets()[i];
    let mut axes = Vec::new();
    let mut angles = Vec::new();
    for (k, ch) in j.channels.iter().enumerate() {
        if let Channel::Rotation(a) = ch {
            axes.push(*a);
            let v = clip.frame(f)[at + k];
            angles.push(if s.angles_in_degrees {
                v.to_radians()
            } else {
                v
            });
        }
    }
    let r = if s.rotation_listed_outer_first() {
        compose_outer_first(&axes, &angles)
    } else {
        compose_inner_first(&axes, &angles)
    };
    j.axis * r * j.axis.inverse()
}

#[test]
fn asf_clips_convert_to_bvh_and_round_trip() {
    let Some(dir) = data_dir() else { return };
    for clip_name in [
        "02/02_01.amc",
        "09/09_10.amc",
        "131/131_04.amc",
        "86/86_01.amc",
    ] {
        let path = dir.join("cmu/subjects").join(clip_name);
        let path = if path.is_file() {
            path
        } else {
            // Subjects keep their clip numbering; take the folder's first clip instead.
            let folder = path.parent().unwrap();
            files_with(folder, "amc").into_iter().next().unwrap()
        };
        let what = path.file_name().unwrap().to_string_lossy().to_string();
        let (skel, clip) = io::read_motion(&path, None).unwrap();
        let (bs, bc) = bvh::from_asf(&skel, &clip).unwrap();

        assert_eq!(bs.source, SourceFormat::Bvh);
        assert_eq!(bs.joints.len(), skel.joints.len(), "{what}");
        assert_eq!(bc.frames, clip.frames);
        assert_eq!(bs.metres_per_unit, skel.metres_per_unit);
        let t = |a| Channel::Translation(a);
        let r = |a| Channel::Rotation(a);
        use Axis::*;
        assert_eq!(
            bs.joints[0].channels,
            [t(X), t(Y), t(Z), r(Z), r(Y), r(X)],
            "{what}"
        );
        let mut leaves = 0;
        for (i, (a, b)) in skel.joints.iter().zip(&bs.joints).enumerate() {
            assert_eq!(
                (&a.name, a.parent, a.offset),
                (&b.name, b.parent, b.offset),
                "{what}"
            );
            assert_eq!(b.axis, glam::DQuat::IDENTITY);
            if i > 0 {
                let want: &[Channel] = if a.channels.is_empty() {
                    &[]
                } else {
                    &[r(Z), r(Y), r(X)]
                };
                assert_eq!(b.channels, want, "{what}: {}", a.name);
            }
            let leaf = !skel.joints.iter().any(|c| c.parent == Some(i));
            assert_eq!(b.end, if leaf { a.end } else { None }, "{what}: {}", a.name);
            leaves += leaf as usize;
        }
        assert_eq!(leaves, 7, "{what}: CMU has 7 leaf bones");
        assert_eq!(bs.points().len(), 31 + 7);

        // Each joint's local rotation is the ASF one, and the root sits where the AMC says.
        for f in (0..clip.frames).step_by(37) {
            for i in 0..skel.joints.len() {
                let qa = local_rotation(&skel, &clip, f, i);
                let qb = local_rotation(&bs, &bc, f, i);
                let v = glam::DVec3::new(0.3, -0.5, 0.8);
                assert!(
                    (qa * v - qb * v).length() < 1e-9,
                    "{what}: frame {f}, {}",
                    skel.joints[i].name
                );
            }
            assert_eq!(&bc.frame(f)[..3], &clip.frame(f)[..3]);
        }
        // Curves stay continuous: no rotation channel jumps by more than half a turn.
        for f in 1..bc.frames {
            for k in 3..bc.channels {
                let d = (bc.frame(f)[k] - bc.frame(f - 1)[k]).abs();
                assert!(d <= 180.0, "{what}: channel {k} jumps {d}° at frame {f}");
            }
        }
        round_trip(&bs, &bc, &what);
        // The AMC reader is what `io` dispatches to.
        let direct = amc::read_amc(&path, &skel).unwrap();
        assert_eq!(direct, clip);
    }
}
