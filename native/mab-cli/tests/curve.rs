//! `mab curve` end to end on small hand-written logs: the panels a log's columns call for,
//! the lines where the numbers put them (gaps included), x from `total_steps` or from the
//! running sum of `steps`, and the refusals, which name the file and line and write nothing.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("mab-curve-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn curve(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mab"))
        .current_dir(dir)
        .arg("curve")
        .args(args)
        .output()
        .unwrap()
}

fn files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// The text of every `<text>` element.
fn texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .map(|t| {
            let body = &t[t.find('>').unwrap() + 1..];
            body[..body.find("</text>").unwrap()].trim().to_string()
        })
        .collect()
}

/// The points of the 2-pixel polylines stroked `colour` (`#RRGGBB`) in the plots, in drawing
/// order (not the legends' samples, right of x = 790).
fn lines(svg: &str, colour: &str) -> Vec<Vec<(i32, i32)>> {
    svg.split("<polyline")
        .skip(1)
        .map(|p| &p[..p.find("/>").unwrap()])
        .filter(|p| p.contains(&format!("stroke=\"{colour}\"")) && p.contains("stroke-width=\"2\""))
        .map(|p| {
            let pts = p.split("points=\"").nth(1).unwrap();
            pts[..pts.find('"').unwrap()]
                .split_whitespace()
                .map(|xy| {
                    let (x, y) = xy.split_once(',').unwrap();
                    (x.parse().unwrap(), y.parse().unwrap())
                })
                .collect::<Vec<(i32, i32)>>()
        })
        .filter(|pts| pts.iter().all(|p| p.0 < 790))
        .collect()
}

const HEADER: &str = "epoch,steps,total_steps,train_loss,train_loss_p,train_loss_b,val_loss,val_loss_p,val_loss_b,val_rmse_mm,val_prior_rmse_mm,seconds";
const LAYERS: [&str; 3] = ["encoder.fc0", "bilstm.fwd", "decoder.fc2"];

/// Six epochs of 100 steps, the first from an older history (total_steps 0, no prior RMSE),
/// the third without validation (NaN), one update ratio missing.
fn full_log() -> String {
    let mut s = HEADER.to_string();
    for l in LAYERS {
        s.push_str(&format!(",grad_norm:{l}"));
    }
    for l in LAYERS {
        s.push_str(&format!(",update_ratio:{l}"));
    }
    s.push('\n');
    for e in 1..=6 {
        let train = 1.0 / (1.0 + 0.3 * e as f64);
        let val = if e == 3 {
            "NaN".to_string()
        } else {
            format!("{:.8e}", 1.1 / (1.0 + 0.2 * e as f64))
        };
        let total = if e == 1 { 0 } else { 100 * e };
        let prior = if e == 1 { 0.0 } else { 38.5 };
        s.push_str(&format!(
            "{e},100,{total},{train:.8e},{train:.8e},{:.8e},{val},{val},{val},{:.4},{prior:.4},1.50",
            train * 0.1,
            30.0 - e as f64
        ));
        for k in 0..3 {
            s.push_str(&format!(",{:.4e}", 0.1 / (k + e) as f64));
        }
        for k in 0..3 {
            if e == 4 && k == 2 {
                s.push(',');
            } else {
                s.push_str(&format!(",{:.4e}", 1e-3 / (k + e) as f64));
            }
        }
        s.push('\n');
    }
    s
}

#[test]
fn a_full_log_draws_every_panel_with_its_lines_where_the_numbers_put_them() {
    let dir = scratch("full");
    std::fs::write(dir.join("log.csv"), full_log()).unwrap();
    let out = curve(&dir, &["log.csv", "--out", "curve.svg"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Written by rename: no temporary left beside it.
    assert_eq!(files(&dir), ["curve.svg", "log.csv"]);
    let svg = std::fs::read_to_string(dir.join("curve.svg")).unwrap();
    assert!(svg.starts_with("<svg width=\"1000\""), "{}", &svg[..80]);
    assert!(svg.trim_end().ends_with("</svg>"));

    let t = texts(&svg);
    for want in [
        "log.csv", // the default title: the log's path as given
        "training and validation loss",
        "validation RMSE",
        "per-layer update / weight ratio",
        "per-layer gradient norm",
        "training",
        "validation",
        "prior",
        "network",
        "training steps",
        "loss (prior = 1)",
        "RMSE (mm)",
    ]
    .into_iter()
    .chain(LAYERS)
    {
        assert!(t.iter().any(|s| s == want), "no text {want:?} in {t:?}");
    }
    // The last epoch ends at 600 steps: the x axis reaches it.
    assert!(t.iter().any(|s| s == "600"), "{t:?}");
    assert!(t[1].contains("6 epochs"), "{}", t[1]);

    // The training loss: the first blue line, one point per epoch, evenly spaced in x (the
    // first epoch's x from `steps`, its total_steps being 0), falling (y grows downwards).
    let blue = lines(&svg, "#1F77B4");
    let train = &blue[0];
    assert_eq!(train.len(), 6, "{train:?}");
    let dx: Vec<i32> = train.windows(2).map(|w| w[1].0 - w[0].0).collect();
    assert!(
        dx.iter().all(|d| (d - dx[0]).abs() <= 1 && *d > 0),
        "{dx:?}"
    );
    assert!(train.windows(2).all(|w| w[1].1 > w[0].1), "{train:?}");
    // The validation loss breaks at the epoch without validation: two runs, 2 and 3 long.
    let orange = lines(&svg, "#FF7F0E");
    assert_eq!(orange[0].len(), 2, "{orange:?}");
    assert_eq!(orange[1].len(), 3, "{orange:?}");
    assert!(orange[1][0].0 - orange[0][1].0 > dx[0] + dx[0] / 2);
    // The update ratio of decoder.fc2 (green) misses epoch 4: two runs; its gradient norm, all.
    let green: Vec<usize> = lines(&svg, "#2CA02C").iter().map(Vec::len).collect();
    assert_eq!(green, [3, 2, 6]);
}

#[test]
fn an_old_log_takes_x_from_steps_and_leaves_out_the_panels_it_has_no_columns_for() {
    let dir = scratch("old");
    let mut s = String::from(
        "epoch,steps,train_loss,train_loss_p,train_loss_b,val_loss,val_loss_p,val_loss_b,val_rmse_mm,seconds\n",
    );
    for e in 1..=8 {
        let l = 1.0 - 0.05 * e as f64;
        s.push_str(&format!(
            "{e},250,{l},{l},{l},{l},{l},{l},{},3.00\n",
            30 - e
        ));
    }
    std::fs::write(dir.join("old.csv"), s).unwrap();
    let out = curve(
        &dir,
        &["old.csv", "--out", "old.svg", "--title", "run <2> & co"],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let svg = std::fs::read_to_string(dir.join("old.svg")).unwrap();
    let t = texts(&svg);
    assert_eq!(t[0], "run &lt;2&gt; &amp; co");
    assert!(t.iter().any(|s| s == "validation RMSE"));
    assert!(!t.iter().any(|s| s.starts_with("per-layer")), "{t:?}");
    // RMSE without the prior's column: no prior line in its legend (the loss panel has one).
    assert_eq!(t.iter().filter(|s| *s == "prior").count(), 2, "{t:?}");
    // 8 epochs of 250 steps: the axis runs to 2k, not to 8.
    assert!(t.iter().any(|s| s == "2k"), "{t:?}");
    let train = &lines(&svg, "#1F77B4")[0];
    assert_eq!(train.len(), 8);
    let dx: Vec<i32> = train.windows(2).map(|w| w[1].0 - w[0].0).collect();
    assert!(
        dx.iter().all(|d| (d - dx[0]).abs() <= 1 && *d > 0),
        "{dx:?}"
    );
    // The first epoch ends at 250 of 2000 steps: an eighth of the way from the y axis (the
    // first black polyline, at step 0) to the last point.
    let axis = svg.split("<polyline").nth(1).unwrap();
    assert!(axis.contains("stroke=\"#000000\""), "{axis}");
    let origin: i32 = axis
        .split("points=\"")
        .nth(1)
        .unwrap()
        .split(',')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let (x0, x1) = (train[0].0 - origin, train[7].0 - origin);
    assert!(x0 > 0 && (x0 * 8 - x1).abs() <= 8, "{origin} {x0} {x1}");
}

#[test]
fn refusals_name_the_file_and_line_and_leave_the_old_svg_alone() {
    let dir = scratch("bad");
    std::fs::write(dir.join("out.svg"), "old").unwrap();
    let cases = [
        (
            "cols.csv",
            "epoch,steps,loss\n1,100,0.5\n".to_string(),
            vec!["cols.csv:1:", "train_loss", "val_loss"],
        ),
        (
            "nosteps.csv",
            "epoch,train_loss,val_loss\n1,0.5,0.6\n".to_string(),
            vec!["nosteps.csv:1:", "steps (or total_steps)"],
        ),
        (
            "num.csv",
            format!("{HEADER}\n1,100,100,0.5,0,0,0.6,0,0,30,38,1\n\n2,100,200,0.4,0,0,0.5x,0,0,30,38,1\n"),
            vec!["num.csv:4:", "`val_loss`", "`0.5x`"],
        ),
        (
            "short.csv",
            format!("{HEADER}\n1,100,100,0.5\n"),
            vec!["short.csv:2:", "4 fields", "12"],
        ),
        ("empty.csv", format!("{HEADER}\n"), vec!["empty.csv:1:", "no epochs"]),
    ];
    for (name, text, wants) in cases {
        std::fs::write(dir.join(name), text).unwrap();
        let out = curve(&dir, &[name, "--out", "out.svg"]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name}: {err}");
        for w in wants {
            assert!(err.contains(w), "{name}: {w:?} not in {err:?}");
        }
    }
    assert_eq!(std::fs::read_to_string(dir.join("out.svg")).unwrap(), "old");
    assert!(
        files(&dir).iter().all(|f| !f.ends_with(".tmp")),
        "{:?}",
        files(&dir)
    );
}
