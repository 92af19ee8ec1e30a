//! `mab fill`: the one-clip interchange of PROTOCOL.md.

use crate::filler::{self, Filler, Models};
use crate::npy;
use clap::Args;
use mab_motion::fill::{FillOptions, Filled};
use mab_motion::{Mask, Positions};
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Args)]
pub struct FillArgs {
    /// Positions, float32 or float64, shape (T, J, 3), metres, y up; or a .c3d marker file,
    /// whose own gaps (residual < 0, NaN, exactly 0,0,0) are the mask.
    #[arg(long)]
    input: PathBuf,
    /// Observation mask, uint8 or bool, shape (T, J), 1 = observed (not with a .c3d input).
    #[arg(long)]
    mask: Option<PathBuf>,
    /// Where to write the filled positions (float32, (T, J, 3)).
    #[arg(long)]
    output: PathBuf,
    /// A method of `mab methods` (a classical one also as NAME+bones: then projected onto the
    /// take's bone lengths), or mab-raw (the network alone).
    #[arg(long, default_value = "spline")]
    method: String,
    /// A model file for --method mab (default: the embedded model).
    #[arg(long)]
    model: Option<PathBuf>,
    /// ASF skeleton giving parents and bone lengths (its points must match J).
    #[arg(long)]
    skeleton: Option<PathBuf>,
    /// The clip's frame rate.
    #[arg(long, default_value_t = 120.0)]
    fps: f64,
    /// Leave gaps longer than N frames unfilled (NaN); 0 fills everything.
    #[arg(long, default_value_t = 0)]
    max_gap: usize,
    /// Also write a uint8 (T, J) mask of the entries the method filled.
    #[arg(long)]
    filled: Option<PathBuf>,
}

pub fn run(args: &FillArgs) -> Result<(), String> {
    run_with(args, &mut Models::default(), &mut std::io::stdout().lock())
}

/// `run`, with the network's model from `models` and the summary for a person written to `out`.
pub fn run_with(args: &FillArgs, models: &mut Models, out: &mut dyn Write) -> Result<(), String> {
    let method = filler::parse_with(&args.method, args.model.as_deref(), models)?;
    if !(args.fps.is_finite() && args.fps > 0.0) {
        return Err(format!("--fps must be a positive number, not {}", args.fps));
    }
    let is_c3d = args
        .input
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("c3d"));
    let (positions, mask) = match (&args.mask, is_c3d) {
        (None, true) => {
            let c = mab_motion::c3d::read_c3d(&args.input).map_err(|e| e.to_string())?;
            (c.positions, c.mask)
        }
        (Some(_), true) => return Err("a .c3d input carries its own mask; leave out --mask".into()),
        (Some(mask), false) => read_inputs(&args.input, mask)?,
        (None, false) => return Err("--mask is required for a .npy input".into()),
    };
    let parents = match &args.skeleton {
        Some(path) => Some(skeleton_parents(path, positions.points)?),
        None => None,
    };
    let opts = FillOptions {
        max_gap: args.max_gap,
        parents,
    };
    let filled = if is_c3d {
        fill_markers(&method, &positions, &mask, &opts, args.fps)?
    } else {
        method
            .fill(&positions, &mask, &opts, args.fps)
            .map_err(|e| e.to_string())?
    };
    let values: Vec<f32> = filled.positions.data.iter().map(|v| *v as f32).collect();
    npy::write_f32(
        &args.output,
        &[positions.frames, positions.points, 3],
        &values,
    )?;
    if let Some(path) = &args.filled {
        let m: Vec<u8> = filled.filled.data.iter().map(|b| *b as u8).collect();
        npy::write_u8(path, &[positions.frames, positions.points], &m)?;
    }
    if is_c3d {
        let open = filled.positions.data.iter().filter(|v| v.is_nan()).count() / 3;
        let never = (0..positions.points)
            .filter(|j| (0..positions.frames).all(|f| !mask.observed(f, *j)))
            .count();
        let _ = writeln!(
            out,
            "{}: filled {} of {} missing samples ({} markers x {} frames) with {}{}; wrote {}",
            args.input.display(),
            filled.filled.data.iter().filter(|b| **b).count(),
            mask.missing_count(),
            positions.points,
            positions.frames,
            method.name(),
            if open > 0 {
                format!(", {open} left open ({never} markers never seen)")
            } else {
                String::new()
            },
            args.output.display()
        );
    }
    Ok(())
}

/// Markers have no skeleton: one never seen in any frame cannot be placed, so it stays NaN
/// (and unmarked in the filled mask) while the others are filled without it.
fn fill_markers(
    method: &Filler,
    positions: &Positions,
    mask: &Mask,
    opts: &FillOptions,
    fps: f64,
) -> Result<Filled, String> {
    if method.model().is_some() {
        return Err(
            "--method mab fills the 31 CMU skeleton points; a .c3d's markers need a classical \
             method (linear, spline, pca or blend)"
                .into(),
        );
    }
    let (seen, sub, sub_mask) = mab_motion::positions::seen_points(positions, mask);
    let (frames, points) = (positions.frames, positions.points);
    let done = method
        .fill(&sub, &sub_mask, opts, fps)
        .map_err(|e| e.to_string())?;
    let mut out = Filled {
        positions: Positions::from_vec(frames, points, vec![f64::NAN; frames * points * 3])
            .map_err(|e| e.to_string())?,
        filled: Mask::from_vec(frames, points, vec![false; frames * points])
            .map_err(|e| e.to_string())?,
    };
    for f in 0..frames {
        for (k, j) in seen.iter().enumerate() {
            out.positions.set(f, *j, done.positions.get(f, k));
            out.filled.set(f, *j, done.filled.observed(f, k));
        }
    }
    Ok(out)
}

/// Reads X (T, J, 3) and M (T, J), checking dtypes, shapes and observed values.
pub fn read_inputs(input: &Path, mask_path: &Path) -> Result<(Positions, Mask), String> {
    let x = npy::read(input)?;
    let m = npy::read(mask_path)?;
    let [frames, points, 3] = x.shape[..] else {
        return Err(format!(
            "{}: positions must have shape (T, J, 3), not {:?}",
            input.display(),
            x.shape
        ));
    };
    if m.shape != [frames, points] {
        return Err(format!(
            "{}: mask must have shape ({frames}, {points}) to match the positions, not {:?}",
            mask_path.display(),
            m.shape
        ));
    }
    let data = x.to_f64().ok_or_else(|| {
        format!(
            "{}: positions must be float32 or float64, not {}",
            input.display(),
            x.dtype_name()
        )
    })?;
    let observed = m.to_bool().ok_or_else(|| {
        format!(
            "{}: mask must be uint8 or bool, not {}",
            mask_path.display(),
            m.dtype_name()
        )
    })?;
    let positions = Positions::from_vec(frames, points, data).map_err(|e| e.to_string())?;
    let mask = Mask::from_vec(frames, points, observed).map_err(|e| e.to_string())?;
    for f in 0..frames {
        for j in 0..points {
            if mask.observed(f, j) && positions.xyz(f, j).iter().any(|v| !v.is_finite()) {
                return Err(format!(
                    "{}: observed entry at frame {f}, joint {j} is not finite",
                    input.display()
                ));
            }
        }
    }
    Ok((positions, mask))
}

/// Parents of the points of an ASF skeleton, which must have `points` of them.
fn skeleton_parents(path: &Path, points: usize) -> Result<Vec<Option<usize>>, String> {
    let skel = mab_motion::asf::read_asf(path).map_err(|e| e.to_string())?;
    let pts = skel.points();
    if pts.len() != points {
        return Err(format!(
            "{}: the skeleton has {} points but the positions have {points} joints",
            path.display(),
            pts.len()
        ));
    }
    Ok(pts.iter().map(|p| p.parent).collect())
}
