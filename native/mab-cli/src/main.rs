//! `mab`: inspect mocap files, fill gaps in position arrays, and benchmark the fillers.

#![forbid(unsafe_code)]

mod batch;
mod bench;
mod curve;
mod fill;
mod filler;
mod inspect;
mod npy;
mod repair;
mod train;

/// mimalloc keeps the network's large buffers between calls where glibc returns and refaults
/// them (bench/speed/README.md, "The allocator"); `main` raises its purge delay first.
#[global_allocator]
static ALLOCATOR: mab_alloc::MiMalloc = mab_alloc::MiMalloc;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "mab", version, about = "Repair occluded motion capture")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Describe a mocap file (ASF, AMC, BVH, C3D): skeleton, frames, rate, units, gaps.
    Inspect {
        file: PathBuf,
        /// The ASF skeleton for an AMC file (default: NN.asf beside NN_MM.amc).
        #[arg(long)]
        asf: Option<PathBuf>,
        /// Print the joint (point) order with parents.
        #[arg(long)]
        joints: bool,
    },
    /// Fill the masked entries of a (T, J, 3) position array (PROTOCOL.md's interchange).
    Fill(fill::FillArgs),
    /// Run the accuracy protocols of PROTOCOL.md on the suggested test split.
    Bench(bench::BenchArgs),
    /// Repair marked or detected ranges of a BVH or ASF/AMC take; writes BVH and a report.
    Repair(repair::RepairArgs),
    /// Train (or fine-tune) the MAB network on CMU clips, with checkpoints and resume.
    Train(train::TrainArgs),
    /// Draw a training run's learning curve (its log.csv) as an SVG.
    Curve(curve::CurveArgs),
    /// Run many repair and fill jobs in one process (one per line of standard input, each the
    /// arguments after `mab` as a JSON array of strings), loading each model once; one JSON
    /// line per job comes back on standard output.
    Batch,
    /// List the fill methods (name, what it does, whether it needs a model).
    Methods {
        /// As JSON: [{"name", "label", "description", "needs_model", "abi"}, ...].
        #[arg(long)]
        json: bool,
    },
}

/// `mab methods`: the registry (`mab_model::methods`) for a person or, with `--json`, for a
/// script (the farm reads it).
fn list_methods(json: bool) -> Result<(), String> {
    use mab_model::methods::METHODS;
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let text = if json {
        let list: Vec<serde_json::Value> = METHODS
            .iter()
            .map(|m| {
                serde_json::json!({"name": m.name, "label": m.label,
                    "description": m.description, "needs_model": m.needs_model(), "abi": m.abi})
            })
            .collect();
        serde_json::to_string_pretty(&list).map_err(|e| e.to_string())? + "\n"
    } else {
        let mut t = String::new();
        for m in METHODS {
            let model = if m.needs_model() {
                " (needs a model)"
            } else {
                ""
            };
            t.push_str(&format!("{:<8} {}{model}\n", m.name, m.description));
        }
        t + "Each classical one also as NAME+bones (projected onto the take's bone lengths); \
             mab-raw is the network without that projection.\n"
    };
    // A reader that stops early (`| head`) is not an error.
    let _ = out.write_all(text.as_bytes());
    Ok(())
}

fn main() -> ExitCode {
    mab_alloc::tune();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Inspect { file, asf, joints } => inspect::run(&file, asf.as_deref(), joints),
        Command::Fill(args) => fill::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Repair(args) => repair::run(&args),
        Command::Train(args) => train::run(&args),
        Command::Curve(args) => curve::run(&args),
        Command::Batch => batch::run(),
        Command::Methods { json } => list_methods(json),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("mab: {message}");
            ExitCode::FAILURE
        }
    }
}
