//! How much a per-entry mix of the classical fills could gain over `blend` on the validation
//! clips: the first-order signal a network with the priors stacked as input channels can pick
//! up (issue 11, item 5).
//!
//! ```text
//! cargo run --release -p mab-model --example prior_mix [-- DATA_DIR]
//! ```
//!
//! For every validation clip and every protocol A/B setting (the masks `mab bench` draws),
//! the fills linear, spline, pca and blend. Printed per setting, RMSE (mm) over
//! the masked entries:
//! - each fill;
//! - `oracle`: per entry the better of spline and pca (a bound, not a method);
//! - `mix`: blend + Σ_k w_k (fill_k − blend), k ∈ {linear, spline, pca}, with one least-squares
//!   `w` per setting;
//! - `mix/gap`: the same with one `w` per (setting, distance to the nearest observed frame of
//!   the joint) bucket. Both are fitted on the odd clips and scored on the even ones, so they
//!   are what a learned mix could reach, not a fit to the scored data.

// Index loops over 3×3 systems read as the algebra they are.
#![allow(clippy::needless_range_loop)]

#[path = "common/mod.rs"]
mod common;

use mab_motion::fill::{self, Method};
use mab_motion::Mask;

const BUCKETS: [usize; 6] = [2, 5, 10, 20, 40, usize::MAX];

fn bucket(d: usize) -> usize {
    BUCKETS
        .iter()
        .position(|b| d <= *b)
        .unwrap_or(BUCKETS.len() - 1)
}

/// Frames from (f, p) to the nearest frame where p is observed.
fn distance(mask: &Mask, f: usize, p: usize) -> usize {
    let t = mask.frames;
    (1..t)
        .find(|k| (f >= *k && mask.observed(f - k, p)) || (f + k < t && mask.observed(f + k, p)))
        .unwrap_or(t)
}

/// One masked coordinate: the truth, blend, and the other fills minus blend.
struct Entry {
    half: usize,
    bucket: usize,
    truth: f64,
    blend: f64,
    d: [f64; 3],
}

fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> [f64; 3] {
    // Ridge-stabilised Gaussian elimination.
    let mut m = [[0.0; 4]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = a[i][j] + if i == j { 1e-9 } else { 0.0 };
        }
        m[i][3] = b[i];
    }
    for c in 0..3 {
        let p = (c..3)
            .max_by(|x, y| m[*x][c].abs().total_cmp(&m[*y][c].abs()))
            .unwrap_or(c);
        m.swap(c, p);
        for r in 0..3 {
            if r != c && m[c][c] != 0.0 {
                let f = m[r][c] / m[c][c];
                for k in 0..4 {
                    m[r][k] -= f * m[c][k];
                }
            }
        }
    }
    [0, 1, 2].map(|i| {
        if m[i][i] != 0.0 {
            m[i][3] / m[i][i]
        } else {
            0.0
        }
    })
}

fn fit(entries: &[&Entry]) -> [f64; 3] {
    let (mut a, mut b) = ([[0.0; 3]; 3], [0.0; 3]);
    for e in entries {
        let r = e.truth - e.blend;
        for i in 0..3 {
            b[i] += e.d[i] * r;
            for j in 0..3 {
                a[i][j] += e.d[i] * e.d[j];
            }
        }
    }
    solve3(a, b)
}

fn rmse_mm(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0f64, 0.0f64);
    for x in v {
        s += x * x;
        n += 1.0;
    }
    (s / n.max(1.0)).sqrt() * 1000.0
}

fn main() {
    let clips = common::validation_clips(1);
    let opts = common::fill_options();
    println!("setting  linear  spline     pca   blend  oracle     mix  mix/gap  (mm, even clips; mix fitted on odd)");
    for setting in common::AB_SETTINGS {
        let (proto, label) = (setting.protocol().name(), setting.name());
        let mut entries = Vec::new();
        for (k, (name, pos)) in clips.iter().enumerate() {
            let mask = setting.mask(name, pos.frames, pos.points).expect("mask");
            let f = |m| fill::fill(m, pos, &mask, &opts).expect("fill").positions;
            let (lin, spl, pca, bl) = (
                f(Method::Linear),
                f(Method::Spline),
                f(Method::Pca),
                f(Method::Blend),
            );
            for fr in 0..pos.frames {
                for p in 0..pos.points {
                    if mask.observed(fr, p) {
                        continue;
                    }
                    let b = bucket(distance(&mask, fr, p));
                    for a in 0..3 {
                        let i = (fr * pos.points + p) * 3 + a;
                        let base = bl.data[i];
                        entries.push(Entry {
                            half: k % 2,
                            bucket: b,
                            truth: pos.data[i],
                            blend: base,
                            d: [lin.data[i] - base, spl.data[i] - base, pca.data[i] - base],
                        });
                    }
                }
            }
        }
        let train: Vec<&Entry> = entries.iter().filter(|e| e.half == 1).collect();
        let w = fit(&train);
        let wb: Vec<[f64; 3]> = (0..BUCKETS.len())
            .map(|b| {
                fit(&train
                    .iter()
                    .copied()
                    .filter(|e| e.bucket == b)
                    .collect::<Vec<_>>())
            })
            .collect();
        let test: Vec<&Entry> = entries.iter().filter(|e| e.half == 0).collect();
        let mix = |e: &Entry, w: &[f64; 3]| e.blend + (0..3).map(|i| w[i] * e.d[i]).sum::<f64>();
        println!(
            "{proto} {label:>5} {:7.2} {:7.2} {:7.2} {:7.2} {:7.2} {:7.2} {:8.2}   w={:.2?}",
            rmse_mm(test.iter().map(|e| e.blend + e.d[0] - e.truth)),
            rmse_mm(test.iter().map(|e| e.blend + e.d[1] - e.truth)),
            rmse_mm(test.iter().map(|e| e.blend + e.d[2] - e.truth)),
            rmse_mm(test.iter().map(|e| e.blend - e.truth)),
            rmse_mm(test.iter().map(|e| {
                let (s, p) = (e.blend + e.d[1] - e.truth, e.blend + e.d[2] - e.truth);
                if s.abs() < p.abs() {
                    s
                } else {
                    p
                }
            })),
            rmse_mm(test.iter().map(|e| mix(e, &w) - e.truth)),
            rmse_mm(test.iter().map(|e| mix(e, &wb[e.bucket]) - e.truth)),
            w,
        );
    }
}
