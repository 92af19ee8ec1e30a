//! The `mab` binary end to end: the fill interchange on a real CMU clip, its errors and exit
//! statuses, and `inspect` on each file kind.

use mab_motion::{amc, asf, cmu, kinematics, masks};
use std::path::{Path, PathBuf};
use std::process::Command;

#[path = "../src/npy.rs"]
#[allow(dead_code)]
mod npy;

fn mab() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mab"))
}

fn data() -> PathBuf {
    let d = cmu::data_dir();
    assert!(
        d.join("cmu").exists(),
        "shared data not found at {} (set MAB_DATA)",
        d.display()
    );
    d
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mab-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A real validation-side clip as (T, 31, 3) positions, with protocol-B gaps.
fn real_inputs(dir: &Path) -> (PathBuf, PathBuf, Vec<f64>, Vec<bool>, usize) {
    let (asf_path, amc_path) = cmu::clip_paths(&data(), "01_01");
    let skel = asf::read_asf(&asf_path).unwrap();
    let clip = amc::read_amc(&amc_path, &skel)
        .unwrap()
        .without_blank_frames();
    let pos = kinematics::forward(&skel, &clip).unwrap();
    let mask = masks::protocol_b(pos.frames, pos.points, 40, 7);
    // Poison everything under the mask: it must not influence the result.
    let mut x = pos.data.clone();
    for f in 0..pos.frames {
        for j in 0..pos.points {
            if !mask.observed(f, j) {
                for a in 0..3 {
                    x[(f * pos.points + j) * 3 + a] = f64::NAN;
                }
            }
        }
    }
    let xp = dir.join("x.npy");
    let mp = dir.join("m.npy");
    let x32: Vec<f32> = x.iter().map(|v| *v as f32).collect();
    npy::write_f32(&xp, &[pos.frames, pos.points, 3], &x32).unwrap();
    let m8: Vec<u8> = mask.data.iter().map(|b| *b as u8).collect();
    npy::write_u8(&mp, &[pos.frames, pos.points], &m8).unwrap();
    (xp, mp, pos.data, mask.data, pos.frames)
}

#[test]
fn fill_interchange_on_a_real_clip() {
    let dir = scratch("fill");
    let (xp, mp, truth, mask, frames) = real_inputs(&dir);
    // `mab` is the network embedded in this build, `mab-raw` the same without the steps
    // after it; `blend+bones` is blend projected onto the bone lengths.
    for method in [
        "linear",
        "spline",
        "pca",
        "blend",
        "blend+bones",
        "mab",
        "mab-raw",
    ] {
        let out = dir.join(format!("y-{method}.npy"));
        let filled = dir.join(format!("f-{method}.npy"));
        let status = fill_command(&["--method", method], &xp, &mp, &out)
            .arg("--filled")
            .arg(&filled)
            .status()
            .unwrap();
        assert!(status.success(), "{method}");
        let y = npy::read(&out).unwrap();
        assert_eq!(y.shape, vec![frames, 31, 3]);
        let npy::NpyData::F32(y) = y.data else {
            panic!("output must be float32")
        };
        let f = npy::read(&filled).unwrap();
        assert_eq!(f.shape, vec![frames, 31]);
        let f = f.to_bool().unwrap();
        let mut err2 = 0.0;
        let mut n = 0;
        for (i, observed) in mask.iter().enumerate() {
            assert_eq!(f[i], !observed, "{method}: filled mask at {i}");
            for a in 0..3 {
                let k = i * 3 + a;
                assert!(y[k].is_finite(), "{method}: non-finite output at {k}");
                if *observed {
                    assert_eq!(y[k], truth[k] as f32, "{method}: observed entry changed");
                } else {
                    err2 += (y[k] as f64 - truth[k]).powi(2);
                    n += 1;
                }
            }
        }
        let rmse_mm = 1000.0 * (err2 / n as f64).sqrt();
        // 40-frame gaps of a walk: a working filler is within a few centimetres.
        assert!(rmse_mm < 80.0, "{method}: RMSE {rmse_mm} mm");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn max_gap_leaves_long_gaps_open() {
    let dir = scratch("maxgap");
    let (xp, mp, _, mask, _) = real_inputs(&dir);
    let out = dir.join("y.npy");
    let y = filled_positions(&["--method", "spline", "--max-gap", "10"], &xp, &mp, &out);
    // Protocol B's gaps are 40 frames: all of them stay NaN.
    for (i, observed) in mask.iter().enumerate() {
        assert_eq!(y[i * 3].is_nan(), !observed);
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `mab fill ARGS --input X --mask M --output OUT`.
fn fill_command(args: &[&str], x: &Path, m: &Path, out: &Path) -> Command {
    let mut cmd = mab();
    cmd.arg("fill").args(args).arg("--input").arg(x);
    cmd.arg("--mask").arg(m).arg("--output").arg(out);
    cmd
}

/// [`fill_command`], which must succeed: the positions it wrote (float32).
fn filled_positions(args: &[&str], x: &Path, m: &Path, out: &Path) -> Vec<f32> {
    let status = fill_command(args, x, m, out).status().unwrap();
    assert!(status.success(), "mab fill {args:?} failed");
    let npy::NpyData::F32(y) = npy::read(out).unwrap().data else {
        panic!("float32 expected")
    };
    y
}

fn fill_error(args: &[&str], x: &Path, m: &Path, dir: &Path) -> String {
    let out = fill_command(args, x, m, &dir.join("never.npy"))
        .output()
        .unwrap();
    assert!(!out.status.success(), "expected failure for {args:?}");
    assert!(!dir.join("never.npy").exists(), "no output on failure");
    let text = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(text.trim().lines().count(), 1, "one-line reason: {text}");
    text
}

#[test]
fn repair_into_a_closed_pipe_still_writes_and_succeeds() {
    // `mab repair … | head -c 0`: the summary's reader is gone before it is printed.
    let dir = scratch("pipe");
    let input = mab_motion::cmu::data_dir().join("cmu/bvh/08_01_1.bvh");
    let (out, report) = (dir.join("out.bvh"), dir.join("report.json"));
    let mut child = mab()
        .args(["repair"])
        .arg(&input)
        .args(["--detect", "--method", "spline", "--output"])
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let done = child.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&done.stderr);
    assert!(done.status.success(), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    assert!(out.exists() && report.exists());
}

#[test]
fn bench_gives_its_model_to_mab_only() {
    // The classical methods beside mab take no model: the run gets as far as reading the
    // model file (which does not exist) instead of refusing --model.
    let out = mab()
        .args([
            "bench",
            "--methods",
            "blend,mab",
            "--model",
            "/nonexistent/b.safetensors",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("/nonexistent/b.safetensors"), "{e}");
}

#[test]
fn fill_rejects_bad_input_with_a_reason() {
    let dir = scratch("bad");
    let (xp, mp, _, _, _) = real_inputs(&dir);
    // Bad method arguments, and what the one-line reason must name.
    #[rustfmt::skip]
    let cases: [(&[&str], &[&str]); 4] = [
        (&["--method", "mab", "--model", "/nonexistent/m.safetensors"], &["/nonexistent/m.safetensors"]),
        (&["--method", "spline", "--model", "m.safetensors"], &["--model"]),
        (&["--method", "cubic"], &["cubic"]),
        (&["--method", "cubic+bones"], &["cubic", "+bones"]),
    ];
    for (args, says) in cases {
        let e = fill_error(args, &xp, &mp, &dir);
        for s in says {
            assert!(
                e.contains(s),
                "{args:?}: the reason {e:?} does not name {s:?}"
            );
        }
    }

    // Mask of the wrong shape.
    let small = dir.join("small.npy");
    npy::write_u8(&small, &[3, 31], &[1; 93]).unwrap();
    let e = fill_error(&[], &xp, &small, &dir);
    assert!(e.contains("shape"), "{e}");

    // A NaN in an observed entry.
    let nan = dir.join("nan.npy");
    let mut v = vec![0.0f32; 4 * 2 * 3];
    v[7] = f32::NAN;
    npy::write_f32(&nan, &[4, 2, 3], &v).unwrap();
    let ones = dir.join("ones.npy");
    npy::write_u8(&ones, &[4, 2], &[1; 8]).unwrap();
    let e = fill_error(&[], &nan, &ones, &dir);
    assert!(e.contains("frame 1, joint 0"), "{e}");

    // Not a .npy at all, and positions of the wrong rank.
    let junk = dir.join("junk.npy");
    std::fs::write(&junk, b"not numpy").unwrap();
    let e = fill_error(&[], &junk, &ones, &dir);
    assert!(e.contains("junk.npy"), "{e}");
    let flat = dir.join("flat.npy");
    npy::write_f32(&flat, &[24], &v).unwrap();
    let e = fill_error(&[], &flat, &ones, &dir);
    assert!(e.contains("(T, J, 3)"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn fill_of_other_joint_counts_needs_no_skeleton_for_interpolators() {
    let dir = scratch("j2");
    // Two points on straight lines, one gap each.
    let frames = 20;
    let mut v = Vec::new();
    let mut m = Vec::new();
    for f in 0..frames {
        for j in 0..2 {
            v.extend_from_slice(&[f as f32 * 0.1, j as f32, 0.5]);
            m.push(u8::from(!(5..9).contains(&f) || j == 0));
        }
    }
    let (x, mk, out) = (dir.join("x.npy"), dir.join("m.npy"), dir.join("y.npy"));
    npy::write_f32(&x, &[frames, 2, 3], &v).unwrap();
    npy::write_u8(&mk, &[frames, 2], &m).unwrap();
    let y = filled_positions(&["--method", "linear"], &x, &mk, &out);
    for (a, b) in y.iter().zip(&v) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
    // Keeping bone lengths needs bones.
    let e = fill_error(&["--method", "linear+bones"], &x, &mk, &dir);
    assert!(e.contains("skeleton") && e.contains("2 points"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

fn inspect(args: &[&str], file: &Path) -> String {
    let out = mab().arg("inspect").arg(file).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

#[test]
fn inspect_describes_each_file_kind() {
    let d = data();
    let amc = inspect(&["--joints"], &d.join("cmu/subjects/02/02_01.amc"));
    assert!(amc.contains("31 points"), "{amc}");
    assert!(amc.contains("120 fps"), "{amc}");
    assert!(amc.contains("lfemur"), "{amc}");
    let blank = inspect(&[], &d.join("cmu/subjects/09/09_10.amc"));
    assert!(blank.contains("4 all-zero frames"), "{blank}");
    let asf = inspect(&[], &d.join("cmu/subjects/02/02.asf"));
    assert!(asf.contains("Asf"), "{asf}");
    let bvh = inspect(&["--joints"], &d.join("cmu/bvh/131_01.bvh"));
    assert!(bvh.contains("Bvh") && bvh.contains("Hips"), "{bvh}");
    let c3d = inspect(&[], &d.join("c3d/Vicon.c3d"));
    assert!(c3d.contains("305 of"), "{c3d}");
    assert!(
        c3d.contains("71"),
        "longest gap of Vicon.c3d is 71 frames: {c3d}"
    );

    let out = mab()
        .args(["inspect", "/nonexistent/file.bvh"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/file.bvh"));
}

/// The real gaps of kinematics_tennis_serve_nan.c3d, whose complete original is in the same
/// folder: every method fills them, and spline/pca land within a few centimetres.
#[test]
fn fill_real_c3d_gaps_against_their_truth() {
    let d = data().join("c3d");
    let dir = scratch("c3d");
    let truth = mab_motion::c3d::read_c3d(&d.join("kinematics_tennis_serve.c3d")).unwrap();
    let gappy = mab_motion::c3d::read_c3d(&d.join("kinematics_tennis_serve_nan.c3d")).unwrap();
    for method in ["linear", "spline", "pca"] {
        let out = dir.join(format!("{method}.npy"));
        let run = mab()
            .args(["fill", "--method", method, "--input"])
            .arg(d.join("kinematics_tennis_serve_nan.c3d"))
            .arg("--output")
            .arg(&out)
            .output()
            .unwrap();
        assert!(
            run.status.success(),
            "{}",
            String::from_utf8_lossy(&run.stderr)
        );
        let text = String::from_utf8_lossy(&run.stdout);
        assert!(text.contains("filled 145 of 145"), "{text}");
        let npy::NpyData::F32(y) = npy::read(&out).unwrap().data else {
            panic!("float32 expected")
        };
        let (mut sq, mut n) = (0.0, 0);
        for f in 0..truth.frames() {
            for j in 0..truth.points() {
                if !gappy.mask.observed(f, j) {
                    let t = truth.positions.get(f, j);
                    let i = (f * truth.points() + j) * 3;
                    sq += (y[i] as f64 - t.x).powi(2)
                        + (y[i + 1] as f64 - t.y).powi(2)
                        + (y[i + 2] as f64 - t.z).powi(2);
                    n += 3;
                }
            }
        }
        let rmse_mm = 1000.0 * (sq / n as f64).sqrt();
        println!("tennis serve real gaps, {method}: RMSE {rmse_mm:.1} mm");
        assert!(rmse_mm < 100.0, "{method}: {rmse_mm} mm");
    }
    std::fs::remove_dir_all(&dir).ok();
}
