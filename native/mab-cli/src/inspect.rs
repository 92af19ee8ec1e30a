//! `mab inspect`: what a mocap file holds.

use mab_motion::c3d::{self, C3dUnits};
use mab_motion::{io, Skeleton};
use std::path::Path;

pub fn run(file: &Path, asf: Option<&Path>, joints: bool) -> Result<(), String> {
    let ext = file
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    match ext.as_str() {
        "c3d" => inspect_c3d(file, joints),
        "asf" => {
            let skel = mab_motion::asf::read_asf(file).map_err(|e| e.to_string())?;
            print_skeleton(file, &skel, joints);
            Ok(())
        }
        _ => {
            let (skel, clip) = io::read_motion(file, asf).map_err(|e| e.to_string())?;
            print_skeleton(file, &skel, joints);
            let blank = (0..clip.frames).filter(|f| clip.is_blank_frame(*f)).count();
            println!(
                "frames:     {} at {} fps ({:.2} s){}",
                clip.frames,
                clip.fps,
                clip.frames as f64 / clip.fps,
                if blank > 0 {
                    format!(", {blank} all-zero frames (nothing captured)")
                } else {
                    String::new()
                }
            );
            println!("channels:   {} per frame", clip.channels);
            Ok(())
        }
    }
}

fn print_skeleton(file: &Path, skel: &Skeleton, joints: bool) {
    let points = skel.points();
    println!("file:       {}", file.display());
    println!("format:     {:?}", skel.source);
    println!("skeleton:   {}", skel.name);
    println!(
        "joints:     {} ({} points measured)",
        skel.joints.len(),
        points.len()
    );
    println!(
        "units:      {} m per file unit, angles in {}",
        skel.metres_per_unit,
        if skel.angles_in_degrees {
            "degrees"
        } else {
            "radians"
        }
    );
    if joints {
        println!("points (index, name, parent):");
        for (i, p) in points.iter().enumerate() {
            let parent = p
                .parent
                .map(|q| format!("{q} {}", points[q].name))
                .unwrap_or_else(|| "-".into());
            println!("  {i:3} {:<20} {parent}", p.name);
        }
    }
}

fn inspect_c3d(file: &Path, joints: bool) -> Result<(), String> {
    let c = c3d::read_c3d(file).map_err(|e| e.to_string())?;
    let units = match &c.units {
        C3dUnits::Millimetres => "mm".to_string(),
        C3dUnits::Metres => "m".to_string(),
        C3dUnits::Other(s) => format!("{s} ({} m each)", c.units.metres_per_unit()),
    };
    let frames = c.frames();
    println!("file:       {}", file.display());
    println!("format:     C3D");
    println!("points:     {}", c.points());
    println!(
        "frames:     {frames} at {} Hz ({:.2} s)",
        c.rate,
        frames as f64 / c.rate
    );
    println!("units:      {units}");
    println!(
        "missing:    {} of {} samples",
        c.mask.missing_count(),
        frames * c.points()
    );
    println!("per marker (index, label, missing samples, longest gap in frames):");
    for (j, label) in c.labels.iter().enumerate() {
        let gaps = c.mask.gaps(j);
        let missing: usize = gaps.iter().map(|(a, b)| b - a + 1).sum();
        if missing == 0 && !joints {
            continue;
        }
        let longest = gaps.iter().map(|(a, b)| b - a + 1).max().unwrap_or(0);
        let note = if missing == frames {
            "  (never seen)"
        } else {
            ""
        };
        println!("  {j:3} {label:<24} {missing:6} {longest:6}{note}");
    }
    if !joints {
        println!("  (markers with no missing samples omitted; --joints lists all)");
    }
    Ok(())
}
