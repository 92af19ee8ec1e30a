//! `mab bench`: PROTOCOL.md's accuracy protocols on the suggested test split, every method on
//! the same masks, printed as the paper's Tables 1–3 are laid out (one column per category ×
//! setting, one row per method).

use crate::filler::{self, Filler};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use mab_core::bench;
use mab_motion::cmu;
use mab_motion::masks::{Protocol, Setting};
use mab_motion::metrics::ErrorSums;
use serde::Serialize;
use std::path::PathBuf;

#[derive(Args)]
pub struct BenchArgs {
    /// The data folder holding cmu/subjects (default: ../shared/data beside the repository).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Protocols to run: A, B, C, or a comma-separated list.
    #[arg(long, default_value = "A,B")]
    protocol: String,
    /// Methods to compare, comma-separated: linear, spline, pca, blend (each also as
    /// NAME+bones, projected onto the bone lengths), mab, mab-raw (the network without the
    /// projection).
    #[arg(long, default_value = "linear,spline,pca,blend,mab")]
    methods: String,
    /// A model file for mab (default: the embedded model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Clips to run on: `test` (PROTOCOL.md's suggested test split) or `validation` (the
    /// training run's validation clips, on which every choice of ours is made).
    #[arg(long, default_value = "test")]
    split: String,
    /// Also write every figure to this JSON file.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Serialize)]
struct Row {
    protocol: String,
    setting: String,
    category: String,
    method: String,
    rmse_mm: f64,
    mpjpe_mm: f64,
    ble_mm: f64,
    rmse_normalised: f64,
    masked_points: usize,
    seconds: f64,
}

pub fn run(args: &BenchArgs) -> Result<(), String> {
    let data = args.data.clone().unwrap_or_else(cmu::data_dir);
    let protocols = args
        .protocol
        .split(',')
        .map(|p| p.trim().parse::<Protocol>().map_err(|e| e.to_string()))
        .collect::<Result<Vec<_>, _>>()?;
    let methods = args
        .methods
        .split(',')
        .map(|m| {
            // --model is the file for mab; the classical methods beside it take none.
            let m = m.trim();
            filler::parse(
                m,
                args.model
                    .as_deref()
                    .filter(|_| m == "mab" || m == "mab-raw"),
            )
        })
        .collect::<Result<Vec<_>, String>>()?;
    let split = bench::split(&args.split).map_err(|e| e.to_string())?;
    let clips = bench::load_clips(&data, split).map_err(|e| e.to_string())?;

    let settings: Vec<Setting> = protocols.iter().flat_map(|p| p.settings()).collect();
    let bar = ProgressBar::new((clips.len() * settings.len() * methods.len()) as u64);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} {msg}")
            .map_err(|e| e.to_string())?
            .progress_chars("=> "),
    );
    let pooled = bench::run(&clips, &settings, &methods, &mut |step| {
        bar.set_position(step.done as u64);
        bar.set_message(format!("{} {} {}", step.clip, step.setting, step.method));
    })
    .map_err(|e| e.to_string())?;
    bar.finish_and_clear();

    let mut rows = Vec::new();
    for protocol in &protocols {
        println!(
            "\nProtocol {protocol}: {} — {} split, {} clips, masks seeded per clip",
            protocol.description(),
            if args.split == "test" {
                "suggested test"
            } else {
                "validation"
            },
            clips.len()
        );
        let columns: Vec<(&str, Setting)> = split
            .iter()
            .flat_map(|(cat, _)| protocol.settings().into_iter().map(move |s| (*cat, s)))
            .collect();
        let metric_list: [(&str, Metric); 4] = [
            ("RMSE (mm)", ErrorSums::rmse_mm),
            ("BLE (mm)", ErrorSums::ble_mm),
            ("MPJPE (mm)", ErrorSums::mpjpe_mm),
            ("RMSE (normalised units)", ErrorSums::rmse_normalised),
        ];
        for (title, metric) in metric_list {
            println!("\n{title}");
            let header: Vec<String> = columns
                .iter()
                .map(|(cat, s)| format!("{} {}", short(cat), s))
                .collect();
            println!("| method | {} |", header.join(" | "));
            println!("| --- |{}", " --- |".repeat(columns.len()));
            for method in methods.iter().map(Filler::name) {
                let cells: Vec<String> = columns
                    .iter()
                    .map(|(cat, s)| match pooled.get(s, cat, method) {
                        Some(p) => format_figure(metric(&p.sums), title),
                        None => "-".into(),
                    })
                    .collect();
                println!("| {method} | {} |", cells.join(" | "));
            }
        }
        for (cat, s) in &columns {
            for method in methods.iter().map(Filler::name) {
                if let Some(bench::Pooled { sums, seconds }) = pooled.get(s, cat, method) {
                    rows.push(Row {
                        protocol: protocol.to_string(),
                        setting: s.name(),
                        category: cat.to_string(),
                        method: method.to_string(),
                        rmse_mm: sums.rmse_mm(),
                        mpjpe_mm: sums.mpjpe_mm(),
                        ble_mm: sums.ble_mm(),
                        rmse_normalised: sums.rmse_normalised(),
                        masked_points: sums.points,
                        seconds: *seconds,
                    });
                }
            }
        }
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&serde_json::json!({
            "data": data.display().to_string(),
            "clips": clips.iter().map(|c| (&c.name, c.category, c.truth.frames)).collect::<Vec<_>>(),
            "rows": rows,
        }))
        .map_err(|e| e.to_string())?;
        std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))?;
    }
    Ok(())
}

/// One figure drawn from pooled sums.
type Metric = fn(&ErrorSums) -> f64;

fn short(category: &str) -> &str {
    match category {
        "walking" => "walk",
        "basketball" => "bball",
        "everyday" => "every",
        other => other,
    }
}

fn format_figure(v: f64, title: &str) -> String {
    if title.contains("normalised") {
        format!("{v:.4}")
    } else {
        format!("{v:.1}")
    }
}
