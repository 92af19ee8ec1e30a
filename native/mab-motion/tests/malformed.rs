//! Bad input to the ASF, AMC and BVH readers: every case returns an error that names the file
//! and line (never a panic, never an allocation sized by a declared count), and the line named
//! is the one at fault. The fixtures are small files written here, in LF and CRLF.

use mab_motion::skeleton::Skeleton;
use mab_motion::{amc, asf, bvh, io, Error};
use std::path::{Path, PathBuf};

const ASF: &str = "# tiny skeleton written by the mab-motion tests
:version 1.10
:name tiny
:units
  mass 1.0
  length 0.45
  angle deg
:documentation
  three bones and a hip joint without dof
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name hip
     direction 0.6 -0.8 0
     length 1
     axis 0 0 0 XYZ
  end
  begin
     id 2
     name femur
     direction 0 -1 0
     length 7.5
     axis 0 0 20 XYZ
    dof rx ry rz
    limits (-160.0 20.0)
           (-70.0 70.0)
           (-60.0 70.0)
  end
  begin
     id 3
     name tibia
     direction 0 -1 0
     length 7
     axis 0 0 20 XYZ
    dof rx
    limits (-10.0 170.0)
  end
  begin
     id 4
     name back
     direction 0 1 0
     length 2
     axis 0 0 0 XYZ
    dof rx rz
    limits (-20.0 45.0)
           (-30.0 30.0)
  end
:hierarchy
  begin
    root hip back
    hip femur
    femur tibia
  end
";

/// Three frames; the second lists its bones in another order.
const AMC: &str = "#!OML:ASF tiny.asf
:FULLY-SPECIFIED
:DEGREES
1
root 1.5 16 -3 -2.5 -9.75 3
femur 10 20 30
tibia 40
back 1 2
2
back 3 4
tibia 41.25
root 1.6 16.1 -3.1 -2.4 -9.5 3.25
femur 11 21 31
3
root 1.7 16.2 -3.2 -2.3 -9.25 3.5
femur 12 22 32
tibia 42
back 5 6
";

const BVH: &str = "HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Spine
  {
    OFFSET 0 5 0
    CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 3 0
    }
  }
  JOINT Leg
  {
    OFFSET 1 -1 0
    CHANNELS 3 Yrotation Xrotation Zrotation
    End Site
    {
      OFFSET 0 -8 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
1 20 3 4 5 6 0 5 0 7 8 9 10 11 12
1.5 20.5 3.5 4.5 5.5 6.5 0 5 0 7.5 8.5 9.5 10.5 11.5 12.5
2 21 4 5 6 7 0 5 0 8 9 10 11 12 13
";

fn crlf(s: &str) -> String {
    s.replace('\n', "\r\n")
}

fn lines(s: &str) -> Vec<&str> {
    s.lines().collect()
}

fn join(lines: &[&str], ending: &str) -> String {
    let mut out = String::new();
    for l in lines {
        out.push_str(l);
        out.push_str(ending);
    }
    out
}

fn skeleton() -> Skeleton {
    asf::parse_asf(ASF, Path::new("tiny.asf")).expect("the ASF fixture parses")
}

#[derive(Copy, Clone, Debug)]
enum Format {
    Asf,
    Amc,
    Bvh,
}

/// Parses `text` as `format`; only whether it worked and the error matter here.
fn parse(format: Format, text: &str) -> Result<usize, Error> {
    let file = Path::new("case");
    match format {
        Format::Asf => asf::parse_asf(text, file).map(|s| s.joints.len()),
        Format::Amc => amc::parse_amc(text, file, &skeleton()).map(|c| c.frames),
        Format::Bvh => bvh::parse_bvh(text, file).map(|(_, c)| c.frames),
    }
}

/// The error must be a parse error at a line in `lines` whose message says `file:line:`.
fn assert_parse_error(
    r: Result<usize, Error>,
    lines: std::ops::RangeInclusive<usize>,
    what: &str,
) -> String {
    match r {
        Err(e @ Error::Parse { line, .. }) => {
            let msg = e.to_string();
            assert!(
                lines.contains(&line),
                "{what}: error at line {line}, expected {lines:?}: {msg}"
            );
            assert!(
                msg.contains(&format!(":{line}: ")),
                "{what}: message does not name line {line}: {msg}"
            );
            msg
        }
        Err(e) => panic!("{what}: not a parse error: {e}"),
        Ok(n) => panic!("{what}: accepted ({n})"),
    }
}

fn fixtures() -> [(Format, &'static str); 3] {
    [(Format::Asf, ASF), (Format::Amc, AMC), (Format::Bvh, BVH)]
}

#[test]
fn fixtures_are_valid() {
    assert_eq!(parse(Format::Asf, ASF).unwrap(), 5);
    assert_eq!(parse(Format::Amc, AMC).unwrap(), 3);
    assert_eq!(parse(Format::Bvh, BVH).unwrap(), 3);
    for (f, t) in fixtures() {
        assert!(parse(f, &crlf(t)).is_ok(), "{f:?} in CRLF");
    }
    let c = amc::parse_amc(AMC, Path::new("t"), &skeleton()).unwrap();
    // Frame 2 lists its bones out of order; values land in the skeleton's layout.
    assert_eq!(
        c.frame(1),
        &[1.6, 16.1, -3.1, -2.4, -9.5, 3.25, 11.0, 21.0, 31.0, 41.25, 3.0, 4.0]
    );
}

#[test]
fn every_line_truncation_is_an_error_at_the_end_or_a_shorter_amc() {
    for (format, text) in fixtures() {
        for ending in ["\n", "\r\n"] {
            let all = lines(text);
            for k in 0..all.len() {
                let prefix = join(&all[..k], ending);
                let what = format!("{format:?} cut after {k} lines ({ending:?})");
                let r = parse(format, &prefix);
                // An AMC cut between two frames is a valid, shorter clip.
                let next_is_frame = all[k].trim().bytes().all(|b| b.is_ascii_digit());
                let frames_before = all[..k]
                    .iter()
                    .filter(|l| {
                        l.trim().bytes().all(|b| b.is_ascii_digit()) && !l.trim().is_empty()
                    })
                    .count();
                let last_is_number = k > 0 && all[k - 1].trim().bytes().all(|b| b.is_ascii_digit());
                if matches!(format, Format::Amc)
                    && next_is_frame
                    && frames_before > 0
                    && !last_is_number
                {
                    assert_eq!(r.unwrap(), frames_before, "{what}");
                    continue;
                }
                // BVH and AMC fail where the text stops; ASF may blame an earlier line that
                // lacks what the end of the file never brought.
                let lo = if matches!(format, Format::Bvh) {
                    k.max(1)
                } else {
                    1
                };
                assert_parse_error(r, lo..=k.max(1), &what);
            }
        }
    }
}

#[test]
fn every_byte_truncation_is_ok_or_an_error_naming_a_line() {
    for (format, text) in fixtures() {
        for cut in 0..text.len() {
            let prefix = &text[..cut];
            let n = prefix.lines().count().max(1);
            match parse(format, prefix) {
                Ok(_) => {
                    // Only losing the end of the last line (or its newline) can still parse:
                    // a shorter final number, an AMC cut between frames.
                    assert!(
                        matches!(format, Format::Amc) || !text[cut..].trim_end().contains('\n'),
                        "{format:?} cut at byte {cut} accepted"
                    );
                }
                Err(e) => {
                    let Error::Parse { line, .. } = e else {
                        panic!("{format:?} at {cut}: {e}")
                    };
                    assert!(
                        (1..=n).contains(&line),
                        "{format:?} at {cut}: line {line} of {n}"
                    );
                }
            }
        }
    }
}

#[test]
fn a_garbage_line_anywhere_is_an_error_at_that_line() {
    for (format, text) in fixtures() {
        let all = lines(text);
        for i in 0..=all.len() {
            let mut v: Vec<&str> = all.clone();
            v.insert(i, "@@garbage@@ 1 2");
            let what = format!("{format:?} with garbage as line {}", i + 1);
            let r = parse(format, &join(&v, "\n"));
            // ASF ignores free text in :documentation and units it has no use for.
            let ignored = matches!(format, Format::Asf) && (4..=9).contains(&i);
            if ignored {
                assert!(r.is_ok(), "{what}: {r:?}");
            } else {
                assert_parse_error(r, i + 1..=i + 1, &what);
            }
        }
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "mab-motion-malformed-{}-{name}",
        std::process::id()
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn invalid_utf8_is_an_error_at_its_line() {
    let dir = temp_dir("utf8");
    let skel = skeleton();
    for (format, text) in fixtures() {
        let all = lines(text);
        for i in 0..all.len() {
            let mut bytes = Vec::new();
            for (k, l) in all.iter().enumerate() {
                if k == i {
                    bytes.extend_from_slice(&[0xff, 0xfe]);
                }
                bytes.extend_from_slice(l.as_bytes());
                bytes.push(b'\n');
            }
            let path = dir.join(format!("bad{i}.txt"));
            std::fs::write(&path, &bytes).unwrap();
            let r = match format {
                Format::Asf => asf::read_asf(&path).map(|_| 0),
                Format::Amc => amc::read_amc(&path, &skel).map(|_| 0),
                Format::Bvh => bvh::read_bvh(&path).map(|_| 0),
            };
            let msg = assert_parse_error(
                r,
                i + 1..=i + 1,
                &format!("{format:?} 0xff at line {}", i + 1),
            );
            assert!(msg.contains("UTF-8"), "{msg}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Replaces the `tok`-th word of line `line` (0-based) with `with`.
fn replace_word(text: &str, line: usize, tok: usize, with: Option<&str>) -> String {
    let mut out = Vec::new();
    for (i, l) in text.lines().enumerate() {
        if i == line {
            let mut w: Vec<&str> = l.split_whitespace().collect();
            match with {
                Some(x) => w[tok] = x,
                None => {
                    w.remove(tok);
                }
            }
            out.push(w.join(" "));
        } else {
            out.push(l.to_string());
        }
    }
    out.join("\n") + "\n"
}

/// Line indices (0-based) whose numbers the reader must check, by format.
fn checked_number_lines(format: Format, text: &str) -> Vec<usize> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| {
            let first = l.split_whitespace().next().unwrap_or("");
            match format {
                Format::Asf => {
                    ["direction", "length", "axis", "position", "orientation"].contains(&first)
                }
                Format::Amc => !first.starts_with([':', '#']) && first.parse::<u64>().is_err(),
                Format::Bvh => first == "OFFSET" || first.parse::<f64>().is_ok(),
            }
        })
        .map(|(i, _)| i)
        .collect()
}

#[test]
fn non_numbers_are_errors_at_their_line() {
    for (format, text) in fixtures() {
        for i in checked_number_lines(format, text) {
            let words: Vec<&str> = text.lines().nth(i).unwrap().split_whitespace().collect();
            for (t, w) in words.iter().enumerate() {
                if w.parse::<f64>().is_err() {
                    continue;
                }
                for bad in ["x1", "1.0.0", "nan", "inf", "1e999", "--2"] {
                    let r = parse(format, &replace_word(text, i, t, Some(bad)));
                    let what = format!("{format:?} line {} word {t} = {bad}", i + 1);
                    let msg = assert_parse_error(r, i + 1..=i + 1, &what);
                    assert!(msg.contains("number"), "{what}: {msg}");
                }
            }
        }
    }
}

#[test]
fn wrong_value_counts_are_errors_at_their_line() {
    for (format, text) in fixtures() {
        for i in checked_number_lines(format, text) {
            let line = text.lines().nth(i).unwrap();
            let n = line.split_whitespace().count();
            let what = format!("{format:?} line {}", i + 1);
            // One value too few.
            assert_parse_error(
                parse(format, &replace_word(text, i, n - 1, None)),
                i + 1..=i + 1,
                &what,
            );
            // One too many.
            let more = replace_word(
                text,
                i,
                n - 1,
                Some(&format!("{} 0.5", line.split_whitespace().last().unwrap())),
            );
            assert_parse_error(parse(format, &more), i + 1..=i + 1, &what);
        }
    }
}

#[test]
fn empty_and_blank_files_are_errors() {
    for (format, _) in fixtures() {
        for text in ["", "\n\n", "   \r\n\t\r\n", "\0"] {
            let r = parse(format, text);
            assert_parse_error(r, 1..=3, &format!("{format:?} {text:?}"));
        }
    }
}

#[test]
fn structural_errors_name_their_line() {
    use Format::*;
    #[rustfmt::skip]
    let cases: Vec<(Format, String, usize, &str)> = vec![
        // BVH
        (Bvh, BVH.replace("  JOINT Leg\n  {\n", "  JOINT Leg\n"), 16, "expected {"),
        (Bvh, BVH.replacen("    }\n  }\n", "    }\n", 1), 24, "MOTION before joint"),
        (Bvh, BVH.replace("}\nMOTION", "}\n}\nMOTION"), 25, "without an open joint"),
        (Bvh, BVH.replace("CHANNELS 3 Yrotation", "CHANNELS 4 Yrotation"), 18, "declares 4"),
        (Bvh, BVH.replace("CHANNELS 3", "CHANNELS 99"), 18, "at most 6"),
        (Bvh, BVH.replace("CHANNELS 3", "CHANNELS 18446744073709551616"), 18, "number of CHANNELS"),
        (Bvh, BVH.replace("Yrotation Xrotation Zrotation", "Yrotation Xrotation Wrotation"), 18, "channel name"),
        (Bvh, BVH.replace("Yrotation Xrotation Zrotation", "Yrotation Xrotation Yrotation"), 18, "twice"),
        (Bvh, BVH.replace("Frames: 3", "Frames: 4"), 30, "3 of the 4"),
        (Bvh, BVH.replace("Frames: 3", "Frames: 2"), 30, "more frame lines"),
        (Bvh, BVH.replace("Frames: 3", "Frames: 18446744073709551615"), 30, "3 of the 18446744073709551615"),
        (Bvh, BVH.replace("Frames: 3", "Frames: 99999999999999999999999"), 26, "whole number"),
        (Bvh, BVH.replace("Frames: 3", "Frames: -3"), 26, "whole number"),
        (Bvh, BVH.replace("Frame Time: 0.0333333", "Frame Time: 0"), 27, "positive"),
        (Bvh, BVH.replace("Frame Time: 0.0333333", "Frame Rate: 30"), 27, "Frame Time"),
        (Bvh, BVH.replace("JOINT Leg", "JOINT Spine"), 15, "used twice"),
        (Bvh, BVH.replace("OFFSET 1 -1 0", ""), 23, "no OFFSET"),
        (Bvh, BVH.replace("    OFFSET 0 5 0\n", "    OFFSET 0 5 0\n    OFFSET 0 5 0\n"), 9, "second OFFSET"),
        (Bvh, BVH.replace("HIERARCHY", "HIERARCH"), 1, "HIERARCHY"),
        (Bvh, BVH.replace("}\nMOTION", "}\nROOT Other\n{\nOFFSET 0 0 0\n}\nMOTION"), 25, "second ROOT"),
        (Bvh, BVH.replace("ROOT Hips", "JOINT Hips"), 2, "outside of ROOT"),
        (Bvh, BVH.replace("      OFFSET 0 3 0\n", "      OFFSET 0 3 0\n      JOINT X\n"), 13, "closing End Site"),
        // ASF
        (Asf, ASF.replace("    root hip back\n", "    root hip back\n    hip tibia\n"), 58, "second parent"),
        (Asf, ASF.replace("    femur tibia\n", "    femur shin\n"), 57, "unknown bone"),
        (Asf, ASF.replace("    femur tibia\n", ""), 34, "not attached"),
        (Asf, ASF.replace("    femur tibia\n", "    tibia tibia\n"), 57, "own parent"),
        (Asf, ASF.replace("name tibia", "name femur"), 34, "used twice"),
        (Asf, ASF.replace("  end\n  begin\n     id 3", "  begin\n     id 3"), 33, "inside the bone block"),
        (Asf, ASF.replace("     length 7\n", ""), 41, "no `length`"),
        (Asf, ASF.replace("dof rx\n", "dof rx l\n"), 40, "not supported"),
        (Asf, ASF.replace("dof rx\n", "dof rx rq\n"), 40, "degree of freedom"),
        (Asf, ASF.replace("axis 0 0 20 XYZ\n    dof rx\n", "axis 0 0 20 XYQ\n    dof rx\n"), 39, "axis order"),
        (Asf, ASF.replace("axis 0 0 20 XYZ\n    dof rx\n", "axis 0 0 20 XYX\n    dof rx\n"), 39, "axis order"),
        (Asf, ASF.replace("order TX TY TZ RX RY RZ", "order TX TY TZ RX RY RX"), 11, "twice"),
        (Asf, ASF.replace("angle deg", "angle grad"), 7, "angle deg"),
        (Asf, ASF.replace("length 0.45", "length -1"), 6, "positive"),
        (Asf, ASF.replace("direction 0 1 0", "direction 0 0 0"), 46, "zero direction"),
        (Asf, ASF.replace(":hierarchy", ":bonedata"), 53, "twice"),
        (Asf, ASF.replace("  begin\n    root", "    root"), 54, "expected `begin`"),
        (Asf, ASF.replace("name back", "name root"), 43, "may not be called"),
        (Asf, ASF.replace("   order TX TY TZ RX RY RZ\n", ""), 10, "no `order`"),
        (Asf, ASF.to_string() + "  junk\n", 59, "after the end"),
        // AMC
        (Amc, AMC.replace("\n3\n", "\n4\n"), 14, "expected frame number 3"),
        (Amc, AMC.replace("tibia 41.25\n", ""), 9, "frame 2 has no line for bone \"tibia\""),
        (Amc, AMC.replace("tibia 42\n", ""), 14, "frame 3 has no line for bone \"tibia\""),
        (Amc, AMC.replace("tibia 41.25\n", "tibia 41.25\ntibia 41.25\n"), 12, "second line"),
        (Amc, AMC.replace("tibia 41.25\n", "hip 1\n"), 11, "frame 2: bone \"hip\" takes 0"),
        (Amc, AMC.replace("tibia 41.25\n", "shin 41.25\n"), 11, "unknown bone"),
        (Amc, AMC.replace(":DEGREES", ":RADIANS"), 3, "contradicts"),
        (Amc, AMC.replace(":DEGREES\n1\n", ":DEGREES\nroot 0 0 0 0 0 0\n1\n"), 4, "frame number before"),
        (Amc, AMC.replace("\n2\n", "\n:DEGREES\n2\n"), 9, "after the first frame"),
        (Amc, AMC.replace("\n3\n", "\n99999999999999999999999\n"), 14, "too large"),
    ];
    for (format, text, line, needle) in cases {
        let what = format!("{format:?} case {needle:?}");
        for t in [text.clone(), crlf(&text)] {
            let msg = assert_parse_error(parse(format, &t), line..=line, &what);
            assert!(msg.contains(needle), "{what}: {msg}");
        }
    }
}

#[test]
fn deep_nesting_is_no_problem_for_the_stack() {
    const DEPTH: usize = 20_000;
    let mut text = String::from(
        "HIERARCHY\nROOT j0\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n",
    );
    for i in 1..DEPTH {
        text.push_str(&format!(
            "JOINT j{i}\n{{\nOFFSET 0 0.001 0\nCHANNELS 1 Zrotation\n"
        ));
    }
    let closing = "}\n".repeat(DEPTH);
    let full = format!("{text}End Site\n{{\nOFFSET 0 1 0\n}}\n{closing}MOTION\nFrames: 1\nFrame Time: 0.01\n0 0 0{}\n", " 1".repeat(DEPTH - 1));
    let (s, c) = bvh::parse_bvh(&full, Path::new("deep.bvh")).unwrap();
    assert_eq!(s.joints.len(), DEPTH);
    assert_eq!(s.joints[DEPTH - 1].parent, Some(DEPTH - 2));
    let mut out = Vec::new();
    bvh::write_bvh(&mut out, &s, &c).unwrap();
    assert!(
        out.len() < 400 * DEPTH,
        "indentation grew with depth: {} bytes",
        out.len()
    );
    let (s2, c2) =
        bvh::parse_bvh(std::str::from_utf8(&out).unwrap(), Path::new("deep2.bvh")).unwrap();
    assert_eq!((s2.joints, c2.data), (s.joints, c.data));

    // Unclosed: the error is at the end of the hierarchy.
    let unclosed = format!(
        "{text}{}MOTION\nFrames: 0\nFrame Time: 0.01\n",
        "}\n".repeat(DEPTH - 1)
    );
    let n = unclosed.lines().count();
    assert_parse_error(
        parse(Format::Bvh, &unclosed),
        n - 2..=n - 2,
        "unclosed deep BVH",
    );

    // A 5,000-bone chain in ASF.
    let mut asf = String::from(":units\n  length 1\n:root\n  order TX TY TZ\n:bonedata\n");
    let mut hier = String::from(":hierarchy\n begin\n  root b0\n");
    for i in 0..5000 {
        asf.push_str(&format!(
            " begin\n  name b{i}\n  direction 0 1 0\n  length 0.001\n  dof rz\n end\n"
        ));
        if i > 0 {
            hier.push_str(&format!("  b{} b{i}\n", i - 1));
        }
    }
    let s = asf::parse_asf(&(asf + &hier + " end\n"), Path::new("chain.asf")).unwrap();
    assert_eq!(s.joints.len(), 5001);
    assert_eq!(s.joints[5000].parent, Some(4999));
}

#[test]
fn asf_bones_before_their_parents_are_reordered_parents_first() {
    // :bonedata lists tibia before femur.
    let reordered = ASF.replacen(
        "  begin\n     id 2\n     name femur",
        "  begin\n     id 9\n     name tibia2\n     direction 0 -1 0\n     length 1\n  end\n  begin\n     id 2\n     name femur",
        1,
    ) + "";
    let text = reordered.replace("    femur tibia\n", "    femur tibia\n    tibia tibia2\n");
    let s = asf::parse_asf(&text, Path::new("r.asf")).unwrap();
    let names: Vec<&str> = s.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ["root", "hip", "femur", "tibia", "tibia2", "back"]);
    s.validate().unwrap();
    assert_eq!(s.joints[4].offset, s.joints[3].end.unwrap());
}

#[test]
fn random_bit_flips_never_panic() {
    let dir = temp_dir("flips");
    let skel = skeleton();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let path = dir.join("flipped");
    let mut errors = 0;
    for round in 0..3000 {
        let (format, text) = fixtures()[round % 3];
        let mut bytes = text.as_bytes().to_vec();
        for _ in 0..1 + next() % 3 {
            let at = (next() % bytes.len() as u64) as usize;
            bytes[at] ^= 1 << (next() % 8);
        }
        std::fs::write(&path, &bytes).unwrap();
        let r = match format {
            Format::Asf => asf::read_asf(&path).map(|_| ()),
            Format::Amc => amc::read_amc(&path, &skel).map(|_| ()),
            Format::Bvh => bvh::read_bvh(&path).map(|_| ()),
        };
        if let Err(e) = r {
            errors += 1;
            let Error::Parse { line, .. } = e else {
                panic!("round {round}: {e}")
            };
            let n = 1 + bytes
                .iter()
                .filter(|b| **b == b'\n' || **b == b'\r')
                .count();
            assert!(line >= 1 && line <= n, "round {round}: line {line} of {n}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
    // Most flips break something; if none did, the readers are not checking.
    println!("{errors} of 3000 flipped files rejected");
    assert!(
        errors > 1500,
        "only {errors} of 3000 flipped files rejected"
    );
}

#[test]
fn read_motion_dispatches_on_extension_in_any_case() {
    let dir = temp_dir("dispatch");
    std::fs::write(dir.join("77.ASF"), ASF).unwrap();
    std::fs::write(dir.join("77_01.Amc"), crlf(AMC)).unwrap();
    std::fs::write(dir.join("take.BVH"), BVH).unwrap();
    std::fs::write(dir.join("88_01.amc"), AMC).unwrap();
    std::fs::write(dir.join("take.txt"), BVH).unwrap();

    let (s, c) = io::read_motion(&dir.join("77_01.Amc"), None).unwrap();
    assert_eq!((s.joints.len(), c.frames, c.fps), (5, 3, 120.0));
    let (_, c) = io::read_motion(&dir.join("88_01.amc"), Some(&dir.join("77.ASF"))).unwrap();
    assert_eq!(c.frames, 3);
    let (s, c) = io::read_motion(&dir.join("take.BVH"), None).unwrap();
    assert_eq!((s.joints.len(), c.frames, c.fps), (3, 3, 30.0));

    let e = io::read_motion(&dir.join("88_01.amc"), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("88.asf") && e.contains("NN_MM.amc"), "{e}");
    let e = io::read_motion(&dir.join("take.txt"), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("extension"), "{e}");
    let e = io::read_motion(&dir.join("missing.bvh"), None).unwrap_err();
    assert!(matches!(e, Error::Io { .. }), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_writer_refuses_what_bvh_cannot_hold() {
    let (s, c) = bvh::parse_bvh(BVH, Path::new("w.bvh")).unwrap();
    let mut sink = Vec::new();
    let asf_skel = skeleton();
    let asf_clip = amc::parse_amc(AMC, Path::new("a"), &asf_skel).unwrap();
    assert!(bvh::write_bvh(&mut sink, &asf_skel, &asf_clip).is_err());
    let mut short = c.clone();
    short.data.pop();
    assert!(bvh::write_bvh(&mut sink, &s, &short).is_err());
    let mut nan = c.clone();
    nan.data[3] = f64::NAN;
    assert!(bvh::write_bvh(&mut sink, &s, &nan).is_err());
    let mut spaced = s.clone();
    spaced.joints[1].name = "bad  name".into();
    assert!(bvh::write_bvh(&mut sink, &spaced, &c).is_err());
    assert!(sink.is_empty(), "nothing is written on refusal");
    let path = std::env::temp_dir().join(format!("mab-motion-refused-{}.bvh", std::process::id()));
    assert!(bvh::write_bvh_file(&path, &s, &short).is_err());
    assert!(!path.exists(), "no file is created on refusal");
    // ASF skeletons go through from_asf first, and then write.
    let (bs, bc) = bvh::from_asf(&asf_skel, &asf_clip).unwrap();
    bvh::write_bvh(&mut sink, &bs, &bc).unwrap();
    assert!(bvh::from_asf(&s, &c).is_err());
}
