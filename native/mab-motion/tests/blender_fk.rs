//! Our forward kinematics against Blender's: CMU BVH files of both naming schemes are imported
//! with Blender's own importer (`tests/blender/bvh_heads.py`, run by a Python that has `bpy`),
//! and every pose bone's head in every frame must be our joint origin, to 1e-4 of the
//! skeleton's height.
//!
//! The Python is `$MAB_BPY_PYTHON`, else `<repo>/.venv-bpy50/bin/python` (made by
//! `scripts/setup_bpy.sh`). Without one the test says so and passes, unless `MAB_REQUIRE_BPY=1`
//! (CI) makes that a failure. The data folder is `$MAB_DATA`, else `<repo>/../shared/data`.

use mab_motion::kinematics::{joint_origins, pose_from_frame};
use mab_motion::{bvh, Skeleton};
use std::path::{Path, PathBuf};
use std::process::Command;

mod common;
use common::data_dir;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn bpy_python() -> Option<PathBuf> {
    let python = match std::env::var_os("MAB_BPY_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => repo_root().join(".venv-bpy50/bin/python"),
    };
    if python.exists() {
        return Some(python);
    }
    let why = format!(
        "no Python with bpy at {} (run scripts/setup_bpy.sh, or set MAB_BPY_PYTHON)",
        python.display()
    );
    if std::env::var("MAB_REQUIRE_BPY").as_deref() == Ok("1") {
        panic!("{why}; MAB_REQUIRE_BPY=1 requires it");
    }
    eprintln!("{why}: skipping the Blender cross-check");
    None
}

/// Largest extent of the rest pose along any axis, file units.
fn rest_height(skel: &Skeleton) -> f64 {
    let rest = mab_motion::kinematics::Pose::rest(skel);
    let points = mab_motion::kinematics::forward_pose(skel, &rest).unwrap();
    let lo = points.iter().fold(glam::DVec3::INFINITY, |a, p| a.min(*p));
    let hi = points
        .iter()
        .fold(glam::DVec3::NEG_INFINITY, |a, p| a.max(*p));
    (hi - lo).max_element() / skel.metres_per_unit
}

#[test]
fn forward_kinematics_matches_blender() {
    let Some(python) = bpy_python() else { return };
    let Some(dir) = data_dir() else { return };
    // MotionBuilder-style names (the generic skeleton) and 3dsMax-style names (131_*).
    let names = ["08_01_1", "12_03_2", "39_05_2", "131_01", "131_03"];
    let tmp = std::env::temp_dir().join(format!("mab-blender-fk-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let mut cmd = Command::new(&python);
    cmd.arg(repo_root().join("tests/blender/bvh_heads.py"))
        .env("BLENDER_USER_RESOURCES", tmp.join("blender-user"));
    for name in names {
        cmd.arg(dir.join("cmu/bvh").join(format!("{name}.bvh")))
            .arg(tmp.join(format!("{name}.json")));
    }
    let out = cmd.output().expect("running the bpy Python");
    assert!(
        out.status.success(),
        "{} failed: {}",
        python.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let mut report = Vec::new();
    let mut version = String::new();
    for name in names {
        let (skel, clip) = bvh::read_bvh(&dir.join("cmu/bvh").join(format!("{name}.bvh"))).unwrap();
        let text = std::fs::read_to_string(tmp.join(format!("{name}.json"))).unwrap();
        let json: serde_json::Value = serde_json::from_str(&text).unwrap();
        version = json["blender"].as_str().unwrap_or("?").to_string();
        let bones: Vec<&str> = json["bones"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b.as_str().unwrap())
            .collect();
        assert_eq!(bones.len(), skel.joints.len(), "{name}: bone count");
        let column: Vec<usize> = skel
            .joints
            .iter()
            .map(|j| {
                bones
                    .iter()
                    .position(|b| *b == j.name)
                    .unwrap_or_else(|| panic!("{name}: no bone {:?} in Blender", j.name))
            })
            .collect();
        let heads = json["heads"].as_array().unwrap();
        // Blender's importer keys one frame more than the file holds (it repeats the last).
        assert!(
            heads.len() >= clip.frames,
            "{name}: {} frames in Blender",
            heads.len()
        );
        let height = rest_height(&skel);
        let mut worst: f64 = 0.0;
        for (f, row) in heads.iter().take(clip.frames).enumerate() {
            let pose = pose_from_frame(&skel, clip.frame(f)).unwrap();
            let ours = joint_origins(&skel, &pose).unwrap();
            let row = row.as_array().unwrap();
            for (j, &c) in column.iter().enumerate() {
                let h: Vec<f64> = row[c]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap())
                    .collect();
                let theirs = glam::DVec3::new(h[0], h[1], h[2]);
                let d = (ours[j] / skel.metres_per_unit).distance(theirs);
                worst = worst.max(d);
                assert!(
                    d < 1e-4 * height,
                    "{name} frame {f} joint {:?}: ours {:?}, Blender {theirs:?} ({d} units, height {height})",
                    skel.joints[j].name,
                    ours[j] / skel.metres_per_unit
                );
            }
        }
        report.push(format!(
            "{name}: {} frames, worst {worst:.2e} units = {:.2e} of height {height:.2}",
            clip.frames,
            worst / height
        ));
    }
    std::fs::remove_dir_all(&tmp).ok();
    eprintln!("FK vs Blender {version}:\n  {}", report.join("\n  "));
}
