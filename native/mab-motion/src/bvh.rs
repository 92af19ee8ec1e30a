//! Biovision hierarchy files (`.bvh`): reader, writer, and conversion from ASF/AMC.
//!
//! Reading: one [`Joint`] per `ROOT`/`JOINT` in file order (a depth-first pre-order), its
//! `OFFSET` as `offset`, its `CHANNELS` in file order (any rotation order, any set of
//! position channels), an `End Site` as the joint's `end`, and identity `axis`. Rotations are
//! degrees; the first listed rotation is the outermost factor
//! ([`Skeleton::rotation_listed_outer_first`]). The frame rate is `1 / Frame Time`, snapped to
//! a whole number of frames per second when the printed frame time is exactly that rate's frame
//! time rounded to the digits printed (`0.008333` is 120 fps, `0.0333333` is 30).
//!
//! Position channels on any joint (not only the root) replace the OFFSET components they name;
//! see [`Joint::local_origin`]. The Bandai Namco files (`foreign/bandai22`) give all 22 joints
//! six channels, and in every frame every joint's position channels equal its OFFSET to within
//! 0.001 except the animated `Hips` and the root, so adding them to the OFFSET would double
//! every bone; replacing is also Blender's and MotionBuilder's reading. (The `daz165` file has
//! position channels on its root only.)
//!
//! BVH carries no length unit: [`read_bvh`] sets `metres_per_unit` from
//! [`guess_metres_per_unit`].
//!
//! Writing ([`write_bvh`]) prints every number in its shortest form that reads back to the
//! same `f64` (exponent notation only below 1e-5 or from 1e16 in magnitude), so reading a
//! written file reproduces the skeleton and clip exactly, frame rate aside (`Frame Time` is
//! printed the same way, and `1 / (1 / fps)` may differ from `fps` in the last bit).

use crate::rotation::{compose_inner_first, decompose_outer_first};
use crate::skeleton::{Axis, Channel, Clip, Joint, Skeleton, SourceFormat};
use crate::text::{self, number, quote};
use crate::{Error, Result};
use glam::{DQuat, DVec3};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

/// Reads a `.bvh` file.
pub fn read_bvh(path: &Path) -> Result<(Skeleton, Clip)> {
    let text = text::read_text(path)?;
    parse_bvh(&text, path)
}

/// One whitespace-separated word and the line it is on.
#[derive(Copy, Clone)]
struct Tok<'a> {
    text: &'a str,
    line: usize,
}

/// Words of the HIERARCHY part, read line by line so that MOTION can switch to lines.
struct Words<'a> {
    lines: std::iter::Peekable<text::NumberedLines<'a>>,
    current: Vec<Tok<'a>>,
    at: usize,
    last_line: usize,
}

impl<'a> Words<'a> {
    fn new(text: &'a str) -> Self {
        Words {
            lines: text::numbered_lines(text).peekable(),
            current: Vec::new(),
            at: 0,
            last_line: 1,
        }
    }

    fn next(&mut self) -> Option<Tok<'a>> {
        while self.at >= self.current.len() {
            let (ln, line) = self.lines.next()?;
            self.last_line = ln;
            self.current = line
                .split_ascii_whitespace()
                .map(|text| Tok { text, line: ln })
                .collect();
            self.at = 0;
        }
        let t = self.current[self.at];
        self.at += 1;
        Some(t)
    }

    /// The rest of the current line, consumed.
    fn rest_of_line(&mut self) -> Vec<Tok<'a>> {
        let rest = self.current.get(self.at..).unwrap_or_default().to_vec();
        self.at = self.current.len();
        rest
    }
}

struct Open {
    joint: usize,
    offset_seen: bool,
    channels_seen: bool,
    begin_line: usize,
}

/// The open joint that a `keyword` line (OFFSET, CHANNELS) belongs to, marked as having it
/// (`seen` picks the joint's flag for that keyword): each comes once per joint, inside ROOT.
fn claim(
    stack: &mut [Open],
    keyword: &str,
    seen: fn(&mut Open) -> &mut bool,
) -> std::result::Result<usize, String> {
    let Some(open) = stack.last_mut() else {
        return Err(format!("{keyword} outside of ROOT"));
    };
    let flag = seen(open);
    if *flag {
        return Err(format!("a second {keyword} for one joint"));
    }
    *flag = true;
    Ok(open.joint)
}

/// Parses the text of a `.bvh` file; `file` names it in errors.
pub fn parse_bvh(text: &str, file: &Path) -> Result<(Skeleton, Clip)> {
    let err = |line: usize, msg: String| Error::parse(file, line, msg);
    let mut words = Words::new(text);
    let eof = |words: &Words, what: &str| {
        Error::parse(
            file,
            words.last_line,
            format!("unexpected end of file: expected {what}"),
        )
    };

    match words.next() {
        Some(t) if t.text.eq_ignore_ascii_case("HIERARCHY") => {}
        Some(t) => {
            return Err(err(
                t.line,
                format!("expected HIERARCHY, found {}", quote(t.text)),
            ))
        }
        None => return Err(eof(&words, "HIERARCHY")),
    }

    let mut joints: Vec<Joint> = Vec::new();
    let mut names: HashMap<String, usize> = HashMap::new();
    let mut stack: Vec<Open> = Vec::new();
    let mut root_done = false;

    // Expects `{` next.
    let open_brace = |words: &mut Words, after: &str| -> Result<usize> {
        match words.next() {
            Some(t) if t.text == "{" => Ok(t.line),
            Some(t) => Err(err(
                t.line,
                format!("expected {{ after {after}, found {}", quote(t.text)),
            )),
            None => Err(eof(words, "{")),
        }
    };

    loop {
        let Some(t) = words.next() else {
            return Err(eof(
                &words,
                if stack.is_empty() {
                    "ROOT or MOTION"
                } else {
                    "}"
                },
            ));
        };
        let kw = t.text;
        if kw.eq_ignore_ascii_case("ROOT") || kw.eq_ignore_ascii_case("JOINT") {
            let is_root = kw.eq_ignore_ascii_case("ROOT");
            if is_root && (root_done || !stack.is_empty()) {
                return Err(err(
                    t.line,
                    "a second ROOT: only one skeleton per file is supported".into(),
                ));
            }
            if !is_root && stack.is_empty() {
                return Err(err(t.line, "JOINT outside of ROOT".into()));
            }
            let mut rest = words.rest_of_line();
            let brace_here = rest.last().is_some_and(|r| r.text == "{");
            if brace_here {
                rest.pop();
            }
            if rest.is_empty() {
                return Err(err(t.line, format!("expected a name after {kw}")));
            }
            let name = rest.iter().map(|r| r.text).collect::<Vec<_>>().join(" ");
            if name.contains(['{', '}']) {
                return Err(err(
                    t.line,
                    format!("joint name {} holds a brace", quote(&name)),
                ));
            }
            let index = joints.len();
            if let Some(prev) = names.insert(name.clone(), index) {
                return Err(err(
                    t.line,
                    format!(
                        "joint name {} used twice (first for joint {prev})",
                        quote(&name)
                    ),
                ));
            }
            let begin_line = if brace_here {
                t.line
            } else {
                open_brace(&mut words, kw)?
            };
            joints.push(Joint {
                name,
                parent: stack.last().map(|o| o.joint),
                offset: DVec3::ZERO,
                axis: DQuat::IDENTITY,
                channels: Vec::new(),
                end: None,
            });
            stack.push(Open {
                joint: index,
                offset_seen: false,
                channels_seen: false,
                begin_line,
            });
        } else if kw.eq_ignore_ascii_case("End") {
            let Some(open) = stack.last() else {
                return Err(err(t.line, "End Site outside of ROOT".into()));
            };
            let joint = open.joint;
            // `End Site {`, with the brace on this line or the next; the word after `End` is
            // a name BVH ignores.
            let mut rest = words.rest_of_line();
            let brace_here = rest.last().is_some_and(|r| r.text == "{");
            if brace_here {
                rest.pop();
            }
            if rest.len() > 1 {
                return Err(err(
                    t.line,
                    format!("unexpected {} after End Site", quote(rest[1].text)),
                ));
            }
            if !brace_here {
                open_brace(&mut words, "End Site")?;
            }
            if joints[joint].end.is_some() {
                return Err(err(
                    t.line,
                    format!("joint {:?} has a second End Site", joints[joint].name),
                ));
            }
            let end = match words.next() {
                Some(o) if o.text.eq_ignore_ascii_case("OFFSET") => {
                    read_offset(&mut words, o, file)?
                }
                Some(o) => {
                    return Err(err(
                        o.line,
                        format!("expected OFFSET in End Site, found {}", quote(o.text)),
                    ))
                }
                None => return Err(eof(&words, "OFFSET of End Site")),
            };
            match words.next() {
                Some(c) if c.text == "}" => {}
                Some(c) => {
                    return Err(err(
                        c.line,
                        format!("expected }} closing End Site, found {}", quote(c.text)),
                    ))
                }
                None => return Err(eof(&words, "} closing End Site")),
            }
            joints[joint].end = Some(end);
        } else if kw.eq_ignore_ascii_case("OFFSET") {
            let joint = claim(&mut stack, "OFFSET", |o| &mut o.offset_seen)
                .map_err(|msg| err(t.line, msg))?;
            joints[joint].offset = read_offset(&mut words, t, file)?;
        } else if kw.eq_ignore_ascii_case("CHANNELS") {
            let joint = claim(&mut stack, "CHANNELS", |o| &mut o.channels_seen)
                .map_err(|msg| err(t.line, msg))?;
            joints[joint].channels = read_channels(&mut words, t, file)?;
        } else if kw == "}" {
            let Some(open) = stack.pop() else {
                return Err(err(t.line, "} without an open joint".into()));
            };
            if !open.offset_seen {
                return Err(err(
                    t.line,
                    format!(
                        "joint {:?} (opened at line {}) has no OFFSET",
                        joints[open.joint].name, open.begin_line
                    ),
                ));
            }
            if stack.is_empty() {
                root_done = true;
            }
        } else if kw.eq_ignore_ascii_case("MOTION") {
            if let Some(open) = stack.last() {
                return Err(err(
                    t.line,
                    format!(
                        "MOTION before joint {:?} (opened at line {}) was closed with }}",
                        joints[open.joint].name, open.begin_line
                    ),
                ));
            }
            if !root_done {
                return Err(err(t.line, "MOTION before any ROOT".into()));
            }
            if let Some(extra) = words.rest_of_line().first() {
                return Err(err(
                    extra.line,
                    format!("unexpected {} after MOTION", quote(extra.text)),
                ));
            }
            break;
        } else {
            return Err(err(
                t.line,
                format!(
                    "expected {}, found {}",
                    if stack.is_empty() {
                        "ROOT or MOTION"
                    } else {
                        "OFFSET, CHANNELS, JOINT, End Site or }"
                    },
                    quote(kw)
                ),
            ));
        }
    }

    let name = file
        .file_stem()
        .and_then(|s| s.to_str())
        .filter(|s| !s.is_empty())
        .unwrap_or("bvh")
        .to_string();
    let mut skel = Skeleton {
        name,
        joints,
        metres_per_unit: 1.0,
        angles_in_degrees: true,
        source: SourceFormat::Bvh,
    };
    skel.metres_per_unit = guess_metres_per_unit(&skel);
    skel.validate().map_err(|e| err(1, e.to_string()))?;
    let channels = skel.channel_count();

    // MOTION: `Frames: N`, `Frame Time: t`, then one line per frame.
    let mut lines = words.lines;
    let mut last_line = words.last_line;
    let mut next_line = |last_line: &mut usize| -> Option<(usize, Vec<&str>)> {
        for (ln, line) in lines.by_ref() {
            *last_line = ln;
            let toks: Vec<&str> = line.split_ascii_whitespace().collect();
            if !toks.is_empty() {
                return Some((ln, toks));
            }
        }
        None
    };
    // The next line, which must be the header `form` (`KEY: value`): its line and value.
    let mut header = |key: &str, form: &str| -> Result<(usize, String)> {
        let Some((ln, toks)) = next_line(&mut last_line) else {
            return Err(err(
                last_line,
                format!("unexpected end of file: expected `{form}`"),
            ));
        };
        let value = header_value(&toks, key).ok_or_else(|| {
            err(
                ln,
                format!("expected `{form}`, found {}", quote(&toks.join(" "))),
            )
        })?;
        Ok((ln, value))
    };
    let (ln, frames_tok) = header("Frames", "Frames: N")?;
    let declared: usize = frames_tok.parse().map_err(|_| {
        err(
            ln,
            format!(
                "expected a whole number of frames, found {}",
                quote(&frames_tok)
            ),
        )
    })?;
    let (ln, time_tok) = header("Frame Time", "Frame Time: t")?;
    let frame_time = number(&time_tok, file, ln, "the frame time in seconds")?;
    if frame_time <= 0.0 {
        return Err(err(
            ln,
            format!("frame time must be positive, not {frame_time}"),
        ));
    }
    let fps = fps_from_frame_time(&time_tok, frame_time);
    if channels == 0 && declared > 0 {
        return Err(err(ln, "frames declared but no joint has CHANNELS".into()));
    }

    let mut clip = Clip::new(channels, fps);
    // Never trust the declared count for memory: reserve what the text can hold at most.
    let most = text.len() / (2 * channels.max(1)) + 1;
    clip.data
        .reserve(declared.min(most).saturating_mul(channels));
    let mut row = vec![0.0; channels];
    while clip.frames < declared {
        let Some((ln, toks)) = next_line(&mut last_line) else {
            return Err(err(
                last_line,
                format!(
                    "unexpected end of file after {} of the {declared} frames declared",
                    clip.frames
                ),
            ));
        };
        if toks.len() != channels {
            return Err(err(
                ln,
                format!(
                    "frame {}: expected {channels} values (one per channel), found {}",
                    clip.frames + 1,
                    toks.len()
                ),
            ));
        }
        for (v, tok) in row.iter_mut().zip(&toks) {
            *v = number(tok, file, ln, "a channel value")?;
        }
        clip.push_frame(&row);
    }
    if let Some((ln, _)) = next_line(&mut last_line) {
        return Err(err(
            ln,
            format!("more frame lines than the {declared} declared by `Frames:`"),
        ));
    }
    Ok((skel, clip))
}

/// The one word after `key:` on a MOTION header line, however the colon is spaced
/// (`Frames: 3`, `Frames:3`, `Frame Time : 0.01`); `key` in any case.
fn header_value(toks: &[&str], key: &str) -> Option<String> {
    let line = toks.join(" ");
    let (k, v) = line.split_once(':')?;
    let k = k.split_ascii_whitespace().collect::<Vec<_>>().join(" ");
    let mut v = v.split_ascii_whitespace();
    match (v.next(), v.next()) {
        (Some(value), None) if k.eq_ignore_ascii_case(key) => Some(value.to_string()),
        _ => None,
    }
}

/// `OFFSET x y z`, all on the keyword's line (as every BVH writer puts them), so that a
/// missing number is reported on its own line rather than as the next line's keyword.
fn read_offset(words: &mut Words, at: Tok, file: &Path) -> Result<DVec3> {
    let rest = words.rest_of_line();
    if rest.len() != 3 {
        return Err(Error::parse(
            file,
            at.line,
            format!("expected 3 numbers after OFFSET, found {}", rest.len()),
        ));
    }
    let mut v = [0.0; 3];
    for (o, t) in v.iter_mut().zip(&rest) {
        *o = number(t.text, file, t.line, "an OFFSET coordinate")?;
    }
    Ok(DVec3::from(v))
}

/// `CHANNELS n name...`, all on the keyword's line.
fn read_channels(words: &mut Words, at: Tok, file: &Path) -> Result<Vec<Channel>> {
    let err = |msg: String| Error::parse(file, at.line, msg);
    let rest = words.rest_of_line();
    let Some((count_tok, names)) = rest.split_first() else {
        return Err(err(
            "expected the number of CHANNELS and their names".to_string()
        ));
    };
    let count: usize = count_tok.text.parse().map_err(|_| {
        err(format!(
            "expected the number of CHANNELS, found {}",
            quote(count_tok.text)
        ))
    })?;
    if count > 6 {
        return Err(err(format!("a joint has at most 6 channels, not {count}")));
    }
    if names.len() != count {
        return Err(err(format!(
            "CHANNELS declares {count} channels but names {}",
            names.len()
        )));
    }
    let mut out = Vec::with_capacity(count);
    for t in names {
        let ch = parse_channel(t.text).ok_or_else(|| {
            err(format!(
                "expected a channel name such as Xposition or Zrotation, found {}",
                quote(t.text)
            ))
        })?;
        if out.contains(&ch) {
            return Err(err(format!("channel {} listed twice", t.text)));
        }
        out.push(ch);
    }
    Ok(out)
}

fn parse_channel(s: &str) -> Option<Channel> {
    if s.len() != 9 {
        return None;
    }
    let axis = match s.as_bytes()[0].to_ascii_uppercase() {
        b'X' => Axis::X,
        b'Y' => Axis::Y,
        b'Z' => Axis::Z,
        _ => return None,
    };
    let kind = s.get(1..)?;
    if kind.eq_ignore_ascii_case("position") {
        Some(Channel::Translation(axis))
    } else if kind.eq_ignore_ascii_case("rotation") {
        Some(Channel::Rotation(axis))
    } else {
        None
    }
}

/// `1 / frame_time`, snapped to whole frames per second when the printed frame time is that
/// rate's, rounded to the decimals printed.
fn fps_from_frame_time(printed: &str, frame_time: f64) -> f64 {
    let fps = 1.0 / frame_time;
    let whole = fps.round();
    if let Some((_, decimals)) = printed.split_once('.') {
        if decimals.bytes().all(|b| b.is_ascii_digit()) && whole >= 1.0 && decimals.len() < 20 {
            let again = format!("{:.*}", decimals.len(), 1.0 / whole);
            if again.parse::<f64>().ok() == Some(frame_time) {
                return whole;
            }
        }
    }
    fps
}

/// Metres per unit of a skeleton whose file says nothing about units, from its rest height.
///
/// The height is the largest extent along x, y or z of the rest pose (joint origins and ends,
/// found by summing offsets down the hierarchy with every rotation left out). Along y alone
/// would do for upright rigs, but some lie down at rest (the Bandai Namco rig runs its spine
/// along x and spans about 100 units in y for a 190-unit body); for a T-pose the arm span is
/// about the height anyway. Heights, taking a person for 1.4–2.2 m:
///
/// | rest height | unit | metres per unit |
/// | --- | --- | --- |
/// | 1.4–2.2 | metres | 1 |
/// | 10–50 | CMU/ASF units (cgspeed BVH are about 24 tall) | 0.0254 / 0.45 |
/// | 50–100 | inches | 0.0254 |
/// | 100–250 | centimetres | 0.01 |
/// | 1000–2500 | millimetres | 0.001 |
///
/// A height outside these bands takes the unit that brings it nearest to 1.7 m (by ratio);
/// a skeleton with no extent gives 1.
pub fn guess_metres_per_unit(skel: &Skeleton) -> f64 {
    const CMU: f64 = 0.0254 / 0.45;
    let mut origin: Vec<DVec3> = Vec::with_capacity(skel.joints.len());
    let mut lo = DVec3::splat(f64::INFINITY);
    let mut hi = DVec3::splat(f64::NEG_INFINITY);
    for j in &skel.joints {
        let base = j
            .parent
            .and_then(|p| origin.get(p).copied())
            .unwrap_or(DVec3::ZERO);
        let at = base + j.offset;
        origin.push(at);
        lo = lo.min(at);
        hi = hi.max(at);
        if let Some(e) = j.end {
            lo = lo.min(at + e);
            hi = hi.max(at + e);
        }
    }
    let height = (hi - lo).max_element();
    if !(height.is_finite() && height > 0.0) {
        return 1.0;
    }
    let bands = [
        (1.4, 2.2, 1.0),
        (10.0, 50.0, CMU),
        (50.0, 100.0, 0.0254),
        (100.0, 250.0, 0.01),
        (1000.0, 2500.0, 0.001),
    ];
    if let Some(&(_, _, unit)) = bands.iter().find(|(a, b, _)| (*a..=*b).contains(&height)) {
        return unit;
    }
    let mut best = (f64::INFINITY, 1.0);
    for &(_, _, unit) in &bands {
        let miss = (height * unit / 1.7).ln().abs();
        if miss < best.0 {
            best = (miss, unit);
        }
    }
    best.1
}

/// What [`write_bvh`] needs of its input; `Error::Invalid` otherwise.
fn check_writable(skel: &Skeleton, clip: &Clip) -> Result<()> {
    skel.validate()?;
    if skel.source != SourceFormat::Bvh {
        return Err(Error::Invalid(format!(
            "skeleton {:?} is an {:?} skeleton; convert it with bvh::from_asf before writing BVH",
            skel.name, skel.source
        )));
    }
    for j in &skel.joints {
        if !j.axis.abs_diff_eq(DQuat::IDENTITY, 1e-12)
            && !j.axis.abs_diff_eq(-DQuat::IDENTITY, 1e-12)
        {
            return Err(Error::Invalid(format!(
                "joint {:?} has a rest orientation, which BVH cannot hold",
                j.name
            )));
        }
        let name_ok = !j.name.is_empty()
            && j.name
                .split(' ')
                .all(|w| !w.is_empty() && !w.contains(char::is_whitespace))
            && !j.name.contains(['{', '}']);
        if !name_ok {
            return Err(Error::Invalid(format!(
                "joint name {} cannot be written to BVH (empty, braces, or odd spacing)",
                quote(&j.name)
            )));
        }
        let finite = j.offset.is_finite() && j.end.is_none_or(|e| e.is_finite());
        if !finite {
            return Err(Error::Invalid(format!(
                "joint {:?} has a non-finite offset",
                j.name
            )));
        }
        if j.channels.len() > 6 {
            return Err(Error::Invalid(format!(
                "joint {:?} has more than 6 channels",
                j.name
            )));
        }
    }
    let channels = skel.channel_count();
    if clip.channels != channels || Some(clip.data.len()) != clip.frames.checked_mul(channels) {
        return Err(Error::Shape(format!(
            "clip has {} frames × {} channels ({} values) for a skeleton of {channels} channels",
            clip.frames,
            clip.channels,
            clip.data.len()
        )));
    }
    if !(clip.fps.is_finite() && clip.fps > 0.0) {
        return Err(Error::Invalid(format!(
            "frame rate must be positive, not {}",
            clip.fps
        )));
    }
    if let Some(i) = clip.data.iter().position(|v| !v.is_finite()) {
        return Err(Error::Invalid(format!(
            "frame {}, channel {} is not finite",
            i / channels.max(1),
            i % channels.max(1)
        )));
    }
    Ok(())
}

/// Shortest text that parses back to the same `f64`.
fn num(x: f64) -> String {
    if x == 0.0 {
        "0".to_string()
    } else if (1e-5..1e16).contains(&x.abs()) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// Writes `skel` and `clip` as BVH text.
///
/// The hierarchy is written depth-first, children in joint order, and each frame's values in
/// that same order; a skeleton whose joints are already in that order (every one `read_bvh`
/// and [`from_asf`] of a CMU skeleton make) reads back with the same joint indices. Radians are
/// written as degrees. Invalid input (an ASF skeleton, rest orientations, a clip that does not
/// fit, non-finite values) is an `InvalidInput` error and nothing is written.
pub fn write_bvh(w: &mut impl Write, skel: &Skeleton, clip: &Clip) -> std::io::Result<()> {
    check_writable(skel, clip)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()))?;
    let n = skel.joints.len();
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, j) in skel.joints.iter().enumerate() {
        if let Some(p) = j.parent {
            children[p].push(i);
        }
    }
    let mut out = String::new();
    out.push_str("HIERARCHY\n");
    let mut order = Vec::with_capacity(n);
    // Explicit stack: a chain of thousands of joints must not exhaust the call stack.
    enum Step {
        Open(usize, usize),
        Close(usize),
    }
    let mut todo = vec![Step::Open(0, 0)];
    while let Some(step) = todo.pop() {
        match step {
            Step::Open(i, depth) => {
                let j = &skel.joints[i];
                order.push(i);
                let pad = indent(depth);
                let kw = if depth == 0 { "ROOT" } else { "JOINT" };
                out.push_str(&format!("{pad}{kw} {}\n{pad}{{\n", j.name));
                out.push_str(&format!(
                    "{pad}\tOFFSET {} {} {}\n",
                    num(j.offset.x),
                    num(j.offset.y),
                    num(j.offset.z)
                ));
                if !j.channels.is_empty() {
                    let names: Vec<&str> = j.channels.iter().map(|c| c.bvh_name()).collect();
                    out.push_str(&format!(
                        "{pad}\tCHANNELS {} {}\n",
                        names.len(),
                        names.join(" ")
                    ));
                }
                todo.push(Step::Close(depth));
                // The End Site goes before any child joints; readers take either order.
                if let Some(e) = j.end {
                    out.push_str(&format!(
                        "{pad}\tEnd Site\n{pad}\t{{\n{pad}\t\tOFFSET {} {} {}\n{pad}\t}}\n",
                        num(e.x),
                        num(e.y),
                        num(e.z)
                    ));
                }
                for &c in children[i].iter().rev() {
                    todo.push(Step::Open(c, depth + 1));
                }
            }
            Step::Close(depth) => {
                out.push_str(&indent(depth));
                out.push_str("}\n");
            }
        }
    }
    w.write_all(out.as_bytes())?;
    writeln!(
        w,
        "MOTION\nFrames: {}\nFrame Time: {}",
        clip.frames,
        num(1.0 / clip.fps)
    )?;

    let offsets = skel.channel_offsets();
    let to_degrees = !skel.angles_in_degrees;
    let mut line = String::new();
    for f in 0..clip.frames {
        line.clear();
        let values = clip.frame(f);
        for &i in &order {
            let j = &skel.joints[i];
            for (k, c) in j.channels.iter().enumerate() {
                let mut v = values[offsets[i] + k];
                if to_degrees && matches!(c, Channel::Rotation(_)) {
                    v = v.to_degrees();
                }
                if !line.is_empty() {
                    line.push(' ');
                }
                line.push_str(&num(v));
            }
        }
        line.push('\n');
        w.write_all(line.as_bytes())?;
    }
    Ok(())
}

/// Tabs for one nesting depth, capped so that a chain of thousands of joints does not make the
/// text grow with the square of its depth.
fn indent(depth: usize) -> String {
    "\t".repeat(depth.min(32))
}

/// [`write_bvh`] to a file; invalid input is refused before the file is created.
pub fn write_bvh_file(path: &Path, skel: &Skeleton, clip: &Clip) -> Result<()> {
    check_writable(skel, clip)?;
    let f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = std::io::BufWriter::new(f);
    write_bvh(&mut w, skel, clip).map_err(|e| Error::io(path, e))?;
    w.flush().map_err(|e| Error::io(path, e))
}

const ZYX: [Axis; 3] = [Axis::Z, Axis::Y, Axis::X];

/// An ASF skeleton and AMC clip as an equivalent BVH skeleton and clip.
///
/// Joints keep their ASF order, names, parents and offsets (a BVH joint is an ASF bone's
/// start); rest orientations are folded into the motion: each joint with rotation dofs gets
/// `Zrotation Yrotation Xrotation` holding its local rotation `axis * R(dofs) * axis⁻¹`, in
/// degrees. The root gets `Xposition Yposition Zposition` first (its [`Joint::local_origin`]),
/// then its rotations. Bones without dofs keep no channels. The ends of leaf bones become End
/// Sites; an inner bone's end is its children's origin already. Lengths stay in ASF units with
/// the same `metres_per_unit`, so forward kinematics gives the same points. Each Euler angle is
/// shifted by whole turns to stay within half a turn of the previous frame's, so curves do not
/// jump at ±180°.
pub fn from_asf(skel: &Skeleton, clip: &Clip) -> Result<(Skeleton, Clip)> {
    if skel.source != SourceFormat::Asf {
        return Err(Error::Invalid(format!(
            "from_asf needs an ASF skeleton; {:?} is {:?}",
            skel.name, skel.source
        )));
    }
    skel.validate()?;
    let channels = skel.channel_count();
    if clip.channels != channels || Some(clip.data.len()) != clip.frames.checked_mul(channels) {
        return Err(Error::Shape(format!(
            "clip has {} frames × {} channels for skeleton {:?} of {channels} channels",
            clip.frames, clip.channels, skel.name
        )));
    }
    let mut has_child = vec![false; skel.joints.len()];
    for j in &skel.joints {
        if let Some(p) = j.parent {
            has_child[p] = true;
        }
    }
    let rotations = |j: &Joint| -> Vec<Axis> {
        j.channels
            .iter()
            .filter_map(|c| match c {
                Channel::Rotation(a) => Some(*a),
                Channel::Translation(_) => None,
            })
            .collect()
    };
    let mut joints = Vec::with_capacity(skel.joints.len());
    for (i, j) in skel.joints.iter().enumerate() {
        let mut chans = Vec::new();
        if j.parent.is_none() {
            chans.extend([Axis::X, Axis::Y, Axis::Z].map(Channel::Translation));
        }
        if !rotations(j).is_empty() {
            chans.extend(ZYX.map(Channel::Rotation));
        }
        joints.push(Joint {
            name: j.name.clone(),
            parent: j.parent,
            offset: j.offset,
            axis: DQuat::IDENTITY,
            channels: chans,
            end: if has_child[i] { None } else { j.end },
        });
    }
    let out_skel = Skeleton {
        name: skel.name.clone(),
        joints,
        metres_per_unit: skel.metres_per_unit,
        angles_in_degrees: true,
        source: SourceFormat::Bvh,
    };
    let out_channels = out_skel.channel_count();
    let in_offsets = skel.channel_offsets();
    let mut out = Clip::new(out_channels, clip.fps);
    out.data.reserve(clip.frames.saturating_mul(out_channels));
    let mut row: Vec<f64> = Vec::with_capacity(out_channels);
    let mut prev: Vec<f64> = Vec::new();
    let wraps: Vec<bool> = out_skel
        .joints
        .iter()
        .flat_map(|j| j.channels.iter().map(|c| matches!(c, Channel::Rotation(_))))
        .collect();
    let mut angles: Vec<f64> = Vec::new();
    for f in 0..clip.frames {
        let values = clip.frame(f);
        row.clear();
        for (i, j) in skel.joints.iter().enumerate() {
            let mine = &values[in_offsets[i]..in_offsets[i] + j.channels.len()];
            if j.parent.is_none() {
                let o = j.local_origin(mine);
                row.extend([o.x, o.y, o.z]);
            }
            let axes = rotations(j);
            if axes.is_empty() {
                continue;
            }
            angles.clear();
            for (c, v) in j.channels.iter().zip(mine) {
                if let Channel::Rotation(_) = c {
                    angles.push(if skel.angles_in_degrees {
                        v.to_radians()
                    } else {
                        *v
                    });
                }
            }
            let local = j.axis * compose_inner_first(&axes, &angles) * j.axis.inverse();
            let zyx = decompose_outer_first(local.normalize(), ZYX);
            row.extend(zyx.map(f64::to_degrees));
        }
        if f > 0 {
            for (k, v) in row.iter_mut().enumerate() {
                // Translations never wrap; only rotation channels can sit near a whole turn.
                let p = prev[k];
                if (*v - p).abs() > 180.0 && wraps[k] {
                    *v -= 360.0 * ((*v - p) / 360.0).round();
                }
            }
        }
        out.push_frame(&row);
        prev.clone_from(&row);
    }
    Ok((out_skel, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY: &str = "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n  JOINT Leg\n  {\n    OFFSET 0 -1 0\n    CHANNELS 3 Xrotation Yrotation Zrotation\n    End Site\n    {\n      OFFSET 0 -1 0\n    }\n  }\n}\nMOTION\nFrames: 2\nFrame Time: 0.008333\n1 2 3 10 20 30 40 50 60\n0 0 0 0 0 0 0 0 0\n";

    #[test]
    fn reads_a_tiny_file() {
        let (s, c) = parse_bvh(TINY, Path::new("tiny.bvh")).unwrap();
        assert_eq!(s.joints.len(), 2);
        assert_eq!(s.joints[1].parent, Some(0));
        assert_eq!(s.joints[1].end, Some(DVec3::new(0.0, -1.0, 0.0)));
        assert_eq!(s.joints[0].channels[4], Channel::Rotation(Axis::X));
        assert_eq!(c.frames, 2);
        assert_eq!(c.fps, 120.0);
        assert_eq!(
            c.frame(0),
            &[1.0, 2.0, 3.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0]
        );
        assert_eq!(s.name, "tiny");
    }

    #[test]
    fn motion_header_spacing() {
        fn t(s: &str) -> Vec<&str> {
            s.split_ascii_whitespace().collect()
        }
        assert_eq!(
            header_value(&t("Frames: 3"), "Frames").as_deref(),
            Some("3")
        );
        assert_eq!(header_value(&t("frames:3"), "Frames").as_deref(), Some("3"));
        assert_eq!(
            header_value(&t("Frame  Time : 0.01"), "Frame Time").as_deref(),
            Some("0.01")
        );
        assert_eq!(header_value(&t("Frame Time: 0.01 2"), "Frame Time"), None);
        assert_eq!(header_value(&t("Frames 3"), "Frames"), None);
        assert_eq!(header_value(&t("Frame Rate: 3"), "Frame Time"), None);
    }

    #[test]
    fn frame_time_snaps_only_when_printed_from_a_whole_rate() {
        assert_eq!(fps_from_frame_time("0.008333", 0.008333), 120.0);
        assert_eq!(fps_from_frame_time("0.0333333", 0.0333333), 30.0);
        assert_eq!(fps_from_frame_time("0.04000000", 0.04), 25.0);
        let odd = fps_from_frame_time("0.0142878", 0.0142878);
        assert!((odd - 1.0 / 0.0142878).abs() < 1e-12);
        assert_eq!(fps_from_frame_time("0.00833", 0.00833), 120.0);
        assert!((fps_from_frame_time("0.00834", 0.00834) - 1.0 / 0.00834).abs() < 1e-12);
    }

    #[test]
    fn numbers_print_shortest_and_exact() {
        for x in [
            0.1,
            -7.62852e-16,
            1e-5,
            123456.789,
            1e16,
            -3.0,
            1.0 / 3.0,
            5e-324,
            f64::MAX,
        ] {
            let t = num(x);
            assert_eq!(t.parse::<f64>().unwrap(), x, "{t}");
        }
        assert_eq!(num(0.25), "0.25");
        assert_eq!(num(-0.0), "0");
    }

    #[test]
    fn height_bands() {
        let mut s = parse_bvh(TINY, Path::new("t.bvh")).unwrap().0;
        let set = |s: &mut Skeleton, h: f64| {
            s.joints[1].offset = DVec3::new(0.0, -h / 2.0, 0.0);
            s.joints[1].end = Some(DVec3::new(0.0, -h / 2.0, 0.0));
        };
        for (h, want) in [
            (1.75, 1.0),
            (24.0, 0.0254 / 0.45),
            (70.0, 0.0254),
            (170.0, 0.01),
            (1700.0, 0.001),
            (5.0, 1.0),
            (400.0, 0.01),
            (9000.0, 0.001),
        ] {
            set(&mut s, h);
            assert_eq!(guess_metres_per_unit(&s), want, "height {h}");
        }
    }
}
