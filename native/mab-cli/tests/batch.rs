//! `mab batch` end to end: jobs on real takes give the files the same commands give alone,
//! one answer line per job in order, and a failed or malformed job does not stop the rest.

use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn mab() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mab"))
}

fn scratch() -> PathBuf {
    let d = std::env::temp_dir().join(format!("mab-cli-batch-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn data(rel: &str) -> String {
    let p = mab_motion::cmu::data_dir().join(rel);
    assert!(
        p.is_file(),
        "real data missing: {} (set MAB_DATA)",
        p.display()
    );
    p.display().to_string()
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

/// The same arguments run alone: (success, stdout, stderr).
fn alone(args: &[String]) -> (bool, String, String) {
    let out = mab().args(args).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn batch_jobs_write_what_the_lone_commands_write() {
    let dir = scratch();
    let ranges = dir.join("ranges.json");
    std::fs::write(
        &ranges,
        r#"{"ranges": [{"bone": "LeftForeArm", "frame_start": 50, "frame_end": 89},
                       {"bone": "RightLeg", "frame_start": 100, "frame_end": 160}]}"#,
    )
    .unwrap();
    // Each job names its outputs with a tag, so the lone run writes beside it ("b" / "a").
    let jobs = |tag: &str| -> Vec<Vec<String>> {
        let o = |name: &str| path(&dir.join(format!("{tag}-{name}")));
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<String>>();
        vec![
            // the network twice (the model is loaded once), a classical fill, a C3D fill
            [
                s(&[
                    "repair",
                    &data("cmu/bvh/08_01_1.bvh"),
                    "--ranges",
                    &path(&ranges),
                ]),
                s(&[
                    "--method",
                    "mab",
                    "--output",
                    &o("1.bvh"),
                    "--report",
                    &o("1.json"),
                ]),
            ]
            .concat(),
            s(&[
                "repair",
                &data("cmu/bvh/39_05_1.bvh"),
                "--detect",
                "--method",
                "mab",
                "--output",
                &o("2.bvh"),
            ]),
            s(&[
                "repair",
                &data("cmu/bvh/131_01.bvh"),
                "--detect",
                "--method",
                "spline",
                "--output",
                &o("3.bvh"),
            ]),
            s(&[
                "fill",
                "--input",
                &data("c3d/Vicon.c3d"),
                "--method",
                "linear",
                "--output",
                &o("4.npy"),
            ]),
            // a job that fails: its message, and the next job still runs
            s(&[
                "repair",
                &o("missing.bvh"),
                "--detect",
                "--output",
                &o("5.bvh"),
            ]),
        ]
    };
    let batch = jobs("b");
    let mut input: String = batch
        .iter()
        .map(|j| serde_json::to_string(j).unwrap() + "\n")
        .collect();
    input.push_str("\n   \nnot json\n[\"inspect\", \"x\"]\n");
    let mut child = mab()
        .arg("batch")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let done = child.wait_with_output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let answers: Vec<Value> = String::from_utf8_lossy(&done.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // blank lines give no answer; the malformed and the unknown command do
    assert_eq!(answers.len(), batch.len() + 2, "{answers:?}");

    for (k, (b, a)) in batch.iter().zip(jobs("a")).enumerate() {
        let (ok, stdout, stderr) = alone(&a);
        let answer = &answers[k];
        assert_eq!(
            answer["ok"].as_bool(),
            Some(ok),
            "job {k}: {answer} vs {stderr}"
        );
        assert!(answer["seconds"].as_f64().unwrap() >= 0.0);
        if ok {
            // the summary is the lone run's, with the batch's own output names
            assert_eq!(
                answer["output"].as_str().unwrap(),
                stdout.replace("/a-", "/b-"),
                "job {k}"
            );
        } else {
            assert_eq!(
                format!("mab: {}\n", answer["error"].as_str().unwrap()),
                stderr.replace("/a-", "/b-"),
                "job {k}"
            );
        }
        // every file the lone run wrote, the batch job wrote byte for byte
        for (wa, wb) in a.iter().zip(b).filter(|(w, _)| w.contains("/a-")) {
            let lone = std::fs::read(wa);
            let batched = std::fs::read(wb);
            match lone {
                Ok(bytes) => {
                    let batched = batched.unwrap_or_else(|e| panic!("job {k}: {wb}: {e}"));
                    if wa.ends_with(".json") {
                        // the report names the files it was given
                        assert_eq!(
                            String::from_utf8(batched).unwrap(),
                            String::from_utf8(bytes).unwrap().replace("/a-", "/b-"),
                            "job {k}: {wb}"
                        );
                    } else {
                        assert!(batched == bytes, "job {k}: {wb} differs from {wa}");
                    }
                }
                Err(_) => assert!(batched.is_err(), "job {k}: {wb} written, {wa} not"),
            }
        }
    }
    let malformed = &answers[batch.len()];
    assert_eq!(malformed["ok"], false);
    assert!(
        malformed["error"].as_str().unwrap().contains("JSON array"),
        "{malformed}"
    );
    let unknown = &answers[batch.len() + 1];
    assert_eq!(unknown["ok"], false);
    assert!(
        unknown["error"].as_str().unwrap().contains("inspect"),
        "{unknown}"
    );
}

#[test]
fn batch_answers_each_job_before_reading_the_next() {
    // A farm worker sends a job, waits for its line, then sends the next: the answer must
    // come while standard input is still open.
    let dir = scratch();
    let mut child = mab()
        .arg("batch")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut answers = BufReader::new(child.stdout.take().unwrap());
    for k in 0..2 {
        let job = serde_json::json!([
            "repair",
            data("cmu/bvh/08_02_1.bvh"),
            "--detect",
            "--output",
            path(&dir.join(format!("live{k}.bvh")))
        ]);
        writeln!(stdin, "{job}").unwrap();
        stdin.flush().unwrap();
        let mut line = String::new();
        answers.read_line(&mut line).unwrap();
        let v: Value = serde_json::from_str(&line).unwrap();
        assert_eq!(v["ok"], true, "{v}");
        assert!(dir.join(format!("live{k}.bvh")).is_file());
    }
    drop(stdin);
    assert!(child.wait().unwrap().success());
}
