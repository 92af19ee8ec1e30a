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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Inspect { file, asf, joints } => inspect::run(&file, asf.as_deref(), joints),
        Command::Fill(args) => fill::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Repair(args) => repair::run(&args),
        Command::Train(args) => train::run(&args),
        Command::Curve(args) => curve::run(&args),
        Command::Batch => batch::run(),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(message) => {
            eprintln!("mab: {message}");
            ExitCode::FAILURE
        }
    }
}
