//! Acclaim motion files (`.amc`): one block per frame, a frame number line followed by one
//! line per bone with degrees of freedom (`lfemur rx ry rz`), as CMU writes them.
//!
//! AMC stores no frame rate; clips get [`CMU_FPS`]. Frame numbers must count up by one from
//! the first; every bone with channels must have exactly one line in every frame (bones without
//! `dof`, CMU's `lhipjoint`/`rhipjoint`, have none), in any order. Frames of all zeros are kept:
//! [`Clip::without_blank_frames`] drops them where a caller wants that.

use crate::skeleton::{Clip, Skeleton, SourceFormat};
use crate::text::{self, number, quote};
use crate::{Error, Result};
use std::collections::HashMap;
use std::path::Path;

/// CMU's capture rate; AMC files do not say theirs.
pub const CMU_FPS: f64 = 120.0;

/// Reads an `.amc` file against its skeleton.
pub fn read_amc(path: &Path, skel: &Skeleton) -> Result<Clip> {
    let text = text::read_text(path)?;
    parse_amc(&text, path, skel)
}

struct Frame {
    number: u64,
    line: usize,
    /// Line of each joint's entry in this frame (0: not yet seen).
    seen: Vec<usize>,
    values: Vec<f64>,
}

/// Parses the text of an `.amc` file; `file` names it in errors.
pub fn parse_amc(text: &str, file: &Path, skel: &Skeleton) -> Result<Clip> {
    if skel.source != SourceFormat::Asf {
        return Err(Error::Invalid(format!(
            "{}: an AMC clip needs an ASF skeleton, not the {:?} skeleton {:?}",
            file.display(),
            skel.source,
            skel.name
        )));
    }
    let err = |line: usize, msg: String| Error::parse(file, line, msg);
    let offsets = skel.channel_offsets();
    let by_name: HashMap<&str, usize> = skel
        .joints
        .iter()
        .enumerate()
        .map(|(i, j)| (j.name.as_str(), i))
        .collect();
    let channels = skel.channel_count();
    let mut clip = Clip::new(channels, CMU_FPS);
    let mut frame: Option<Frame> = None;

    let finish = |f: &Frame, clip: &mut Clip| -> Result<()> {
        for (i, j) in skel.joints.iter().enumerate() {
            if !j.channels.is_empty() && f.seen.get(i).copied().unwrap_or(0) == 0 {
                return Err(err(
                    f.line,
                    format!("frame {} has no line for bone {:?}", f.number, j.name),
                ));
            }
        }
        clip.push_frame(&f.values);
        Ok(())
    };

    for (ln, raw) in text::numbered_lines(text) {
        let toks: Vec<&str> = raw.split_ascii_whitespace().collect();
        let Some(&first) = toks.first() else { continue };
        if first.starts_with('#') {
            continue;
        }
        if first.starts_with(':') {
            if frame.is_some() || clip.frames > 0 {
                return Err(err(
                    ln,
                    format!("header keyword {} after the first frame", quote(first)),
                ));
            }
            let contradicts = (first.eq_ignore_ascii_case(":degrees") && !skel.angles_in_degrees)
                || (first.eq_ignore_ascii_case(":radians") && skel.angles_in_degrees);
            if contradicts {
                return Err(err(
                    ln,
                    format!(
                        "{} contradicts the skeleton, whose `:units angle` is {}",
                        first,
                        if skel.angles_in_degrees { "deg" } else { "rad" }
                    ),
                ));
            }
            continue;
        }
        if toks.len() == 1 && first.bytes().all(|b| b.is_ascii_digit()) {
            let n: u64 = first
                .parse()
                .map_err(|_| err(ln, format!("frame number {} is too large", quote(first))))?;
            let expected = match &frame {
                Some(f) => {
                    let next = f.number.checked_add(1);
                    finish(f, &mut clip)?;
                    next
                }
                None => None,
            };
            if let Some(e) = expected {
                if n != e {
                    return Err(err(ln, format!("expected frame number {e}, found {n}")));
                }
            }
            frame = Some(Frame {
                number: n,
                line: ln,
                seen: vec![0; skel.joints.len()],
                values: vec![0.0; channels],
            });
            continue;
        }
        let Some(f) = frame.as_mut() else {
            return Err(err(
                ln,
                format!(
                    "expected a frame number before bone lines, found {}",
                    quote(first)
                ),
            ));
        };
        let Some(&j) = by_name.get(first) else {
            return Err(err(
                ln,
                format!(
                    "frame {}: unknown bone {} (not in skeleton {:?})",
                    f.number,
                    quote(first),
                    skel.name
                ),
            ));
        };
        let joint = &skel.joints[j];
        let prev = f.seen[j];
        if prev != 0 {
            return Err(err(
                ln,
                format!(
                    "frame {}: second line for bone {:?} (first at line {prev})",
                    f.number, joint.name
                ),
            ));
        }
        let want = joint.channels.len();
        let got = toks.len() - 1;
        if got != want {
            return Err(err(
                ln,
                format!(
                    "frame {}: bone {:?} takes {want} values, found {got}",
                    f.number, joint.name
                ),
            ));
        }
        let at = offsets[j];
        for (k, tok) in toks[1..].iter().enumerate() {
            f.values[at + k] = number(tok, file, ln, &format!("a value of bone {:?}", joint.name))?;
        }
        f.seen[j] = ln;
    }

    match &frame {
        Some(f) => finish(f, &mut clip)?,
        None => {
            return Err(err(
                text::last_line_number(text),
                "unexpected end of file: no frames".into(),
            ))
        }
    }
    Ok(clip)
}
