//! `mab batch`: many `repair` and `fill` jobs in one process, so a farm worker (or a script)
//! pays the start and the model load once instead of once per take.
//!
//! Standard input holds one job per line: the arguments that would follow `mab` on a command
//! line, as a JSON array of strings (`["repair", "take.bvh", "--ranges", "r.json", "--output",
//! "out.bvh"]`). Each job runs exactly as that command would, through the same code, and
//! writes the same files. For each job one line of JSON comes back on standard output, in
//! order: `{"ok": true, "output": <what the command prints>, "seconds": S}` or `{"ok": false,
//! "error": <the message the command would print>, "seconds": S}`. A failed job does not end
//! the batch; end of input does (exit 0). Blank lines are skipped.

use crate::filler::Models;
use crate::{fill, repair};
use clap::Parser;
use serde_json::{json, Value};
use std::io::{BufRead, Write};
use std::time::Instant;

/// The commands a batch line may hold.
#[derive(Parser)]
#[command(name = "mab", no_binary_name = true)]
enum Job {
    /// As `mab repair`.
    Repair(repair::RepairArgs),
    /// As `mab fill`.
    Fill(fill::FillArgs),
}

/// Runs one line: `Ok(summary)` or `Err(message)`.
fn run_line(line: &str, models: &mut Models) -> Result<String, String> {
    let words: Vec<String> = serde_json::from_str(line)
        .map_err(|e| format!("not a JSON array of strings (the arguments after `mab`): {e}"))?;
    let job = Job::try_parse_from(&words).map_err(|e| e.render().to_string())?;
    let mut out = Vec::new();
    // A panic is one job's failure (its message also goes to standard error); the loaded
    // models are immutable, so the jobs after it run as they would have.
    let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match &job {
        Job::Repair(args) => repair::run_with(args, models, &mut out),
        Job::Fill(args) => fill::run_with(args, models, &mut out),
    }));
    match ran {
        Ok(Ok(())) => Ok(String::from_utf8_lossy(&out).into_owned()),
        Ok(Err(message)) => Err(message),
        Err(panic) => Err(format!(
            "internal error: {}",
            panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic".into())
        )),
    }
}

pub fn run() -> Result<(), String> {
    let mut models = Models::default();
    let stdin = std::io::stdin();
    let mut stdout = std::io::stdout().lock();
    for (n, line) in stdin.lock().lines().enumerate() {
        let line = line.map_err(|e| format!("standard input, line {}: {e}", n + 1))?;
        if line.trim().is_empty() {
            continue;
        }
        let t0 = Instant::now();
        let result = run_line(&line, &mut models);
        let seconds = t0.elapsed().as_secs_f64();
        let answer: Value = match result {
            Ok(output) => json!({"ok": true, "output": output, "seconds": seconds}),
            Err(error) => json!({"ok": false, "error": error, "seconds": seconds}),
        };
        // The reader is waiting for this line: write it whole, then flush. A reader that went
        // away ends the batch.
        let text = serde_json::to_string(&answer).map_err(|e| e.to_string())?;
        if writeln!(stdout, "{text}")
            .and_then(|_| stdout.flush())
            .is_err()
        {
            return Ok(());
        }
    }
    Ok(())
}
