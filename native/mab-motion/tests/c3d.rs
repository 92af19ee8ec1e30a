//! The C3D reader against the shared real files (counts from the data README), against small
//! files written here byte by byte (every processor type and both storage kinds), and against
//! damaged input (truncations, bit flips, absurd counts), which must give `Err`, never a panic.

use mab_motion::c3d::{parse_c3d, read_c3d, C3d, C3dProcessor, C3dStorage, C3dUnits};
use mab_motion::Error;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

mod common;

// ---------------------------------------------------------------------------------------------
// Shared data

/// The shared data's `c3d/` folder, as [`common::data_with`].
fn c3d_dir() -> Option<PathBuf> {
    common::data_with("c3d").map(|d| d.join("c3d"))
}

fn read(dir: &Path, name: &str) -> C3d {
    let path = dir.join(name);
    read_c3d(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Missing samples, missing samples between a marker's first and last observed frame, and
/// markers never observed.
#[derive(Debug, PartialEq, Eq)]
struct Gaps {
    missing: usize,
    interior: usize,
    never_seen: usize,
}

fn gaps(c: &C3d) -> Gaps {
    let mut g = Gaps {
        missing: c.mask.missing_count(),
        interior: 0,
        never_seen: 0,
    };
    for p in 0..c.points() {
        let seen: Vec<usize> = (0..c.frames()).filter(|&f| c.mask.observed(f, p)).collect();
        match (seen.first(), seen.last()) {
            (Some(&first), Some(&last)) => g.interior += (last - first + 1) - seen.len(),
            _ => g.never_seen += 1,
        }
    }
    g
}

struct Expected {
    file: &'static str,
    points: usize,
    labels_in_file: Option<usize>,
    frames: usize,
    rate: f64,
    units: C3dUnits,
    storage: C3dStorage,
    missing: usize,
    interior: usize,
    never_seen: usize,
}

/// The table of shared/data/README.md.
fn expected() -> Vec<Expected> {
    use C3dStorage::{Int, Real};
    use C3dUnits::{Metres as M, Millimetres as Mm};
    // A row as the README writes it: file, points, labels in the file, frames, rate, units,
    // storage, missing samples, interior missing samples, markers never seen.
    #[rustfmt::skip]
    let row = |file, points, labels_in_file, frames, rate, units, storage, missing, interior, never_seen| {
        Expected { file, points, labels_in_file, frames, rate, units, storage, missing, interior, never_seen }
    };
    vec![
        row("02_01.c3d", 41, None, 343, 120.0, Mm, Real, 0, 0, 0),
        row(
            "kinematics_tennis_serve.c3d",
            39,
            None,
            1092,
            50.0,
            M,
            Real,
            0,
            0,
            0,
        ),
        row(
            "kinematics_tennis_serve_nan.c3d",
            39,
            None,
            1092,
            50.0,
            M,
            Real,
            145,
            145,
            0,
        ),
        row("Vicon.c3d", 51, None, 580, 100.0, Mm, Real, 305, 305, 0),
        row("Eb015pi.c3d", 26, Some(48), 450, 50.0, Mm, Int, 226, 12, 0),
        row("Eb015pr.c3d", 26, Some(48), 450, 50.0, Mm, Real, 226, 12, 0),
        row(
            "FunctionalWalk.c3d",
            146,
            None,
            438,
            120.0,
            Mm,
            Real,
            16_671,
            801,
            32,
        ),
        row(
            "kinematics_basket_sprint.c3d",
            26,
            None,
            3678,
            120.0,
            M,
            Real,
            37_068,
            15_828,
            0,
        ),
        row(
            "kinematics_racing_propulsion.c3d",
            41,
            None,
            700,
            69.99,
            M,
            Real,
            6_384,
            2_077,
            6,
        ),
    ]
}

#[test]
fn every_shared_file_matches_the_data_readme() {
    let Some(dir) = c3d_dir() else { return };
    let table = expected();
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.to_ascii_lowercase().ends_with(".c3d"))
        .collect();
    names.sort();
    assert!(!names.is_empty(), "no .c3d files in {}", dir.display());
    let mut failures = Vec::new();
    for name in &names {
        let Some(want) = table.iter().find(|e| e.file == name) else {
            failures.push(format!("{name}: not in the README table this test knows"));
            continue;
        };
        let c = read(&dir, name);
        let g = gaps(&c);
        eprintln!(
            "{name}: {} points ({} labels in file), {} frames @ {} Hz, {:?} {:?} {:?}, first frame {}, missing {}, interior {}, never seen {}",
            c.points(),
            c.labels_in_file,
            c.frames(),
            c.rate,
            c.units,
            c.storage,
            c.processor,
            c.first_frame,
            g.missing,
            g.interior,
            g.never_seen
        );
        let mut check = |ok: bool, what: String| {
            if !ok {
                failures.push(format!("{name}: {what}"));
            }
        };
        // The counts and kinds that must be the README's exactly.
        #[rustfmt::skip]
        let exact = [
            ("points", format!("{}", c.points()), format!("{}", want.points)),
            ("frames", format!("{}", c.frames()), format!("{}", want.frames)),
            ("units", format!("{:?}", c.units), format!("{:?}", want.units)),
            ("storage", format!("{:?}", c.storage), format!("{:?}", want.storage)),
            ("missing", format!("{}", g.missing), format!("{}", want.missing)),
            ("interior", format!("{}", g.interior), format!("{}", want.interior)),
            ("never seen", format!("{}", g.never_seen), format!("{}", want.never_seen)),
        ];
        for (what, got, expected) in exact {
            check(got == expected, format!("{what} {got} != {expected}"));
        }
        check(
            c.labels.len() == c.points(),
            format!("{} labels for {} points", c.labels.len(), c.points()),
        );
        check(
            c.descriptions.len() == c.points(),
            format!(
                "{} descriptions for {} points",
                c.descriptions.len(),
                c.points()
            ),
        );
        if let Some(n) = want.labels_in_file {
            check(
                c.labels_in_file == n,
                format!("labels in file {} != {n}", c.labels_in_file),
            );
        }
        check(
            (c.rate - want.rate).abs() < 0.01,
            format!("rate {} != {}", c.rate, want.rate),
        );
        check(
            c.residuals.len() == c.frames() * c.points(),
            "residuals shape".into(),
        );
        c.mask
            .check_shape(&c.positions)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        // The mask is the truth: observed entries are finite and not the origin, missing
        // entries hold 0.0, and a negative residual is never observed.
        for f in 0..c.frames() {
            for p in 0..c.points() {
                let xyz = c.positions.xyz(f, p);
                if c.mask.observed(f, p) {
                    let ok = xyz.iter().all(|v| v.is_finite())
                        && xyz.iter().any(|&v| v != 0.0)
                        && c.residuals[f * c.points() + p] >= 0.0;
                    check(ok, format!("frame {f} point {p}: observed but {xyz:?}"));
                } else {
                    check(
                        xyz == [0.0; 3],
                        format!("frame {f} point {p}: missing but {xyz:?}"),
                    );
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn tennis_serve_gaps_agree_with_the_truth_file() {
    let Some(dir) = c3d_dir() else { return };
    let truth = read(&dir, "kinematics_tennis_serve.c3d");
    let gappy = read(&dir, "kinematics_tennis_serve_nan.c3d");
    assert_eq!(truth.labels, gappy.labels);
    assert_eq!(truth.frames(), gappy.frames());
    let mut compared = 0usize;
    let mut worst = 0.0f64;
    let mut gap_points = std::collections::BTreeSet::new();
    for f in 0..truth.frames() {
        for p in 0..truth.points() {
            match (truth.mask.observed(f, p), gappy.mask.observed(f, p)) {
                (true, true) => {
                    for (a, b) in truth
                        .positions
                        .xyz(f, p)
                        .iter()
                        .zip(gappy.positions.xyz(f, p))
                    {
                        worst = worst.max((a - b).abs());
                    }
                    compared += 1;
                }
                (_, false) => {
                    gap_points.insert(gappy.labels[p].clone());
                }
                (false, true) => panic!("frame {f} point {p}: observed only in the _nan file"),
            }
        }
    }
    eprintln!("tennis serve: {compared} samples in both, largest difference {worst} m, gaps in {gap_points:?}");
    assert_eq!(compared, truth.frames() * truth.points() - 145);
    assert!(
        worst < 1e-6,
        "truth and _nan differ by {worst} m where both are observed"
    );
    assert_eq!(gap_points.len(), 1, "gaps in {gap_points:?}");
    assert!(
        gap_points.iter().all(|l| l.ends_with("RSHO")),
        "gaps in {gap_points:?}"
    );
    // Metres, and a person-sized volume (no unit slipped by 1000).
    let (lo, hi) = bounds(&truth);
    assert!(
        (0.5..4.0).contains(&(hi[2] - lo[2])),
        "height span {lo:?}..{hi:?}"
    );
}

/// The smallest and largest observed coordinate per axis.
fn bounds(c: &C3d) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for f in 0..c.frames() {
        for p in 0..c.points() {
            if c.mask.observed(f, p) {
                for (k, &v) in c.positions.xyz(f, p).iter().enumerate() {
                    lo[k] = lo[k].min(v);
                    hi[k] = hi[k].max(v);
                }
            }
        }
    }
    (lo, hi)
}

fn distance(c: &C3d, f: usize, a: usize, b: usize) -> f64 {
    c.positions.get(f, a).distance(c.positions.get(f, b))
}

#[test]
fn cmu_02_01_markers_are_a_walking_person_in_metres_z_up() {
    let Some(dir) = c3d_dir() else { return };
    let c = read(&dir, "02_01.c3d");
    assert_eq!(c.first_frame, 50);
    assert_eq!(c.y_screen.as_deref(), Some("+Z"));
    let (lo, hi) = bounds(&c);
    eprintln!("02_01: observed bounds {lo:?} .. {hi:?} m");
    // Stored axes: z is up in this file (POINT:Y_SCREEN +Z); markers run from the feet on the
    // floor to the head.
    assert!(
        lo[2] > -0.1 && lo[2] < 0.15,
        "lowest marker at z = {}",
        lo[2]
    );
    assert!(
        hi[2] > 1.5 && hi[2] < 2.1,
        "highest marker at z = {}",
        hi[2]
    );
    // A walk covers metres, but stays inside a capture volume.
    let walked = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    assert!(walked > 1.0 && walked < 12.0, "horizontal span {walked} m");
    // Rigid distances on the body: front waist markers and the sternum to C7 are a body's
    // widths apart in every frame.
    let index = |name: &str| {
        c.labels
            .iter()
            .position(|l| l.ends_with(&format!(":{name}")))
            .unwrap_or_else(|| panic!("no {name} in {:?}", c.labels))
    };
    let (lfwt, rfwt) = (index("LFWT"), index("RFWT"));
    for f in 0..c.frames() {
        let d = distance(&c, f, lfwt, rfwt);
        assert!((0.15..0.45).contains(&d), "frame {f}: LFWT-RFWT {d} m");
    }
}

#[test]
fn integer_and_real_storage_of_the_same_take_agree() {
    let Some(dir) = c3d_dir() else { return };
    let int = read(&dir, "Eb015pi.c3d");
    let real = read(&dir, "Eb015pr.c3d");
    assert_eq!(int.storage, C3dStorage::Int);
    assert_eq!(real.storage, C3dStorage::Real);
    assert_eq!(int.labels, real.labels);
    assert_eq!(int.labels[..4], ["RFT1", "RFT2", "RFT3", "LFT1"]);
    assert_eq!(int.mask, real.mask);
    let mut worst = 0.0f64;
    for (a, b) in int.positions.data.iter().zip(&real.positions.data) {
        worst = worst.max((a - b).abs());
    }
    let mut worst_residual = 0.0f32;
    for (a, b) in int.residuals.iter().zip(&real.residuals) {
        worst_residual = worst_residual.max((a - b).abs());
    }
    eprintln!(
        "Eb015 INT vs REAL: positions differ by at most {worst} m, residuals by {worst_residual} m"
    );
    // One integer step is POINT:SCALE = 1/12 mm; the REAL file adds only f32 rounding.
    assert!(worst < 1e-6, "INT and REAL positions differ by {worst} m");
    assert!(
        worst_residual < 1e-7,
        "INT and REAL residuals differ by {worst_residual} m"
    );
    let (lo, hi) = bounds(&int);
    assert!(
        (0.3..3.0).contains(&(hi[2] - lo[2])),
        "height span {lo:?}..{hi:?}"
    );
}

// ---------------------------------------------------------------------------------------------
// Files written here, byte by byte, independently of the reader

/// Coordinates in file units and the residual word, or `None` for an invalid sample.
type Sample = Option<([f32; 3], u16)>;

#[derive(Clone)]
struct Fixture {
    processor: u8,
    /// Positive: integer storage with this scale; negative: float storage.
    scale: f32,
    units: &'static str,
    rate: f32,
    first_frame: u16,
    /// POINT:LABELS; may hold fewer or more labels than there are points.
    labels: Vec<&'static str>,
    /// Where POINT:LABELS stops and POINT:LABELS2 takes over (writers split past 255).
    labels_split: Option<usize>,
    points: usize,
    /// `[frame][point]`: coordinates in file units and the residual word, or `None` for a
    /// sample marked invalid (residual -1).
    samples: Vec<Vec<Sample>>,
    analog_per_frame: u16,
    /// Writes this POINT:DATA_START and header data block instead of the right one.
    force_data_start: Option<u16>,
}

fn word(processor: u8, v: u16) -> [u8; 2] {
    if processor == 86 {
        v.to_be_bytes()
    } else {
        v.to_le_bytes()
    }
}

/// IEEE single to VAX F: same fraction bits, exponent two higher (VAX's significand is
/// 0.1f, bias 128), the two 16-bit halves stored high half first, each little-endian.
fn vax_bytes(v: f32) -> [u8; 4] {
    if v == 0.0 {
        return [0; 4];
    }
    let bits = v.to_bits();
    let exponent = (bits >> 23) & 0xff;
    assert!(
        exponent > 0 && exponent < 254,
        "{v} has no VAX F form in this test"
    );
    let vax = (bits & !(0xff << 23)) | ((exponent + 2) << 23);
    let [a, b] = ((vax >> 16) as u16).to_le_bytes();
    let [c, d] = ((vax & 0xffff) as u16).to_le_bytes();
    [a, b, c, d]
}

fn float(processor: u8, v: f32) -> [u8; 4] {
    match processor {
        85 => vax_bytes(v),
        86 => v.to_be_bytes(),
        _ => v.to_le_bytes(),
    }
}

/// One parameter-section entry; `next` is patched when the following entry is known.
struct Entry {
    bytes: Vec<u8>,
    link: usize,
}

fn group(id: i8, name: &str) -> Entry {
    let mut b = vec![name.len() as u8, id as u8];
    b.extend(name.as_bytes());
    let link = b.len();
    b.extend([0, 0]);
    b.push(0); // no description
    Entry { bytes: b, link }
}

fn param(id: i8, name: &str, kind: i8, dims: &[u8], data: &[u8]) -> Entry {
    let mut b = vec![name.len() as u8, id as u8];
    b.extend(name.as_bytes());
    let link = b.len();
    b.extend([0, 0]);
    b.push(kind as u8);
    b.push(dims.len() as u8);
    b.extend(dims);
    b.extend(data);
    b.push(0);
    Entry { bytes: b, link }
}

fn int_param(p: u8, id: i8, name: &str, v: u16) -> Entry {
    param(id, name, 2, &[], &word(p, v))
}

fn float_param(p: u8, id: i8, name: &str, v: f32) -> Entry {
    param(id, name, 4, &[], &float(p, v))
}

fn text_param(id: i8, name: &str, strings: &[&str]) -> Entry {
    let width = strings.iter().map(|s| s.len()).max().unwrap_or(0).max(1);
    let mut data = Vec::new();
    for s in strings {
        data.extend(s.as_bytes());
        data.extend(std::iter::repeat_n(b' ', width - s.len()));
    }
    param(id, name, -1, &[width as u8, strings.len() as u8], &data)
}

fn pad_to_block(b: &mut Vec<u8>) {
    while !b.len().is_multiple_of(512) {
        b.push(0);
    }
}

impl Fixture {
    fn frames(&self) -> usize {
        self.samples.len()
    }

    fn entries(&self) -> Vec<Entry> {
        let p = self.processor;
        let mut e = vec![
            group(-1, "POINT"),
            int_param(p, 1, "USED", self.points as u16),
            int_param(p, 1, "FRAMES", self.frames() as u16),
            float_param(p, 1, "SCALE", self.scale),
            float_param(p, 1, "RATE", self.rate),
            text_param(1, "UNITS", &[self.units]),
        ];
        match self.labels_split {
            Some(k) => {
                e.push(text_param(1, "LABELS", &self.labels[..k]));
                e.push(text_param(1, "LABELS2", &self.labels[k..]));
            }
            None => e.push(text_param(1, "LABELS", &self.labels)),
        }
        // Parameters may precede their group: ANALOG:USED comes before group ANALOG.
        e.push(int_param(p, 2, "USED", self.analog_per_frame / 2));
        e.push(group(-2, "ANALOG"));
        e
    }

    fn bytes(&self) -> Vec<u8> {
        self.bytes_with(|_| {})
    }

    /// The file, with `edit` applied to the parameter entries before they are laid out.
    fn bytes_with(&self, edit: impl FnOnce(&mut Vec<Entry>)) -> Vec<u8> {
        let p = self.processor;
        let mut entries = self.entries();
        edit(&mut entries);
        let mut section = vec![0x01, 0x50, 0, p];
        // POINT:DATA_START goes last, once the section's size (its 4-byte header, the
        // entries and DATA_START itself) says where the data begins.
        let data_start_len = int_param(p, 1, "DATA_START", 0).bytes.len();
        let body: usize = 4 + entries.iter().map(|e| e.bytes.len()).sum::<usize>() + data_start_len;
        let blocks = body.div_ceil(512);
        let data_start = self.force_data_start.unwrap_or(2 + blocks as u16);
        entries.push(int_param(p, 1, "DATA_START", data_start));
        let count = entries.len();
        for (i, mut e) in entries.into_iter().enumerate() {
            let next = if i + 1 == count {
                0
            } else {
                (e.bytes.len() - e.link) as u16
            };
            e.bytes[e.link..e.link + 2].copy_from_slice(&word(p, next));
            section.extend(e.bytes);
        }
        assert!(
            section.len() <= blocks * 512,
            "fixture parameter section overflows"
        );
        section[2] = blocks as u8;
        pad_to_block(&mut section);

        let mut header = vec![0u8; 512];
        header[0] = 2;
        header[1] = 0x50;
        let mut put = |at: usize, b: &[u8]| header[at..at + b.len()].copy_from_slice(b);
        put(2, &word(p, self.points as u16));
        put(4, &word(p, self.analog_per_frame));
        put(6, &word(p, self.first_frame));
        put(8, &word(p, self.first_frame + self.frames() as u16 - 1));
        put(10, &word(p, 10));
        put(12, &float(p, self.scale));
        put(16, &word(p, data_start));
        put(18, &word(p, 2));
        put(20, &float(p, self.rate));
        put(292, &word(p, 12345));

        let mut out = header;
        out.extend(section);
        for (f, frame) in self.samples.iter().enumerate() {
            for sample in frame {
                match sample {
                    Some((xyz, last)) if self.scale > 0.0 => {
                        for v in xyz {
                            let n = (v / self.scale).round() as i16;
                            out.extend(word(p, n as u16));
                        }
                        out.extend(word(p, *last));
                    }
                    Some((xyz, last)) => {
                        for v in xyz {
                            out.extend(float(p, *v));
                        }
                        out.extend(float(p, f32::from(*last)));
                    }
                    None if self.scale > 0.0 => {
                        for _ in 0..3 {
                            out.extend(word(p, 0));
                        }
                        out.extend(word(p, 0xffff));
                    }
                    None => {
                        for _ in 0..3 {
                            out.extend(float(p, 0.0));
                        }
                        out.extend(float(p, -1.0));
                    }
                }
            }
            // Analog samples that would read as plausible points if not skipped.
            for a in 0..self.analog_per_frame {
                let v = 1000 + f as u16 * 7 + a;
                if self.scale > 0.0 {
                    out.extend(word(p, v));
                } else {
                    out.extend(float(p, f32::from(v)));
                }
            }
        }
        pad_to_block(&mut out);
        out
    }
}

/// Three markers over four frames, with one invalid sample (residual -1), one at exactly the
/// origin, and analog data between frames. Values are multiples of 0.25 so integer storage
/// with scale 0.25 and every float encoding hold them exactly.
fn small(processor: u8, storage: C3dStorage) -> Fixture {
    let scale = match storage {
        C3dStorage::Int => 0.25,
        C3dStorage::Real => -0.25,
    };
    let mut samples = Vec::new();
    for f in 0..4 {
        let t = f as f32;
        let mut frame = vec![
            Some(([100.0 + t, -200.5, 1500.25], (0x03 << 8) | 8)),
            Some(([-10.75 * (t + 1.0), 0.5, 900.0], (0x7f << 8) | 255)),
            Some(([0.25, 2000.0 - t, -3.5], 1)),
        ];
        if f == 1 {
            frame[1] = None;
        }
        if f == 2 {
            frame[2] = Some(([0.0, 0.0, 0.0], 4));
        }
        samples.push(frame);
    }
    Fixture {
        processor,
        scale,
        units: "mm",
        rate: 60.0,
        first_frame: 7,
        labels: vec!["HEAD", "LWRIST", "RTOE"],
        labels_split: None,
        points: 3,
        samples,
        analog_per_frame: 6,
        force_data_start: None,
    }
}

fn name(p: u8, storage: C3dStorage) -> String {
    let proc = match p {
        84 => "intel",
        85 => "dec",
        _ => "mips",
    };
    let kind = match storage {
        C3dStorage::Int => "int",
        C3dStorage::Real => "real",
    };
    format!("small_{kind}_{proc}.c3d")
}

fn check_small(fixture: &Fixture, c: &C3d) {
    assert_eq!(c.labels, ["HEAD", "LWRIST", "RTOE"]);
    assert_eq!(c.labels_in_file, 3);
    assert_eq!(c.descriptions, ["", "", ""]);
    assert_eq!((c.frames(), c.points()), (4, 3));
    assert_eq!(c.rate, 60.0);
    assert_eq!(c.first_frame, 7);
    assert_eq!(c.y_screen, None);
    assert_eq!(c.units, C3dUnits::Millimetres);
    let proc = match fixture.processor {
        84 => C3dProcessor::Intel,
        85 => C3dProcessor::Dec,
        _ => C3dProcessor::Mips,
    };
    assert_eq!(c.processor, proc);
    let scale = fixture.scale.abs() as f64;
    for (f, frame) in fixture.samples.iter().enumerate() {
        for (p, sample) in frame.iter().enumerate() {
            let at = format!("{:?} frame {f} point {p}", c.processor);
            let residual = c.residuals[f * 3 + p];
            match sample {
                Some((xyz, last)) if xyz != &[0.0; 3] => {
                    assert!(c.mask.observed(f, p), "{at}: not observed");
                    for (k, v) in xyz.iter().enumerate() {
                        let got = c.positions.xyz(f, p)[k];
                        let want = f64::from(*v) * 0.001;
                        assert!((got - want).abs() < 1e-12, "{at}: {got} != {want}");
                    }
                    let want = f64::from(last & 0xff) * scale * 0.001;
                    assert!(
                        (f64::from(residual) - want).abs() < 1e-7 * want.max(1e-3),
                        "{at}: residual {residual} != {want}"
                    );
                }
                Some(_) => {
                    assert!(!c.mask.observed(f, p), "{at}: (0,0,0) observed");
                    assert!(residual >= 0.0, "{at}: residual {residual}");
                }
                None => {
                    assert!(!c.mask.observed(f, p), "{at}: invalid sample observed");
                    assert!(residual < 0.0, "{at}: residual {residual}");
                    assert_eq!(c.positions.xyz(f, p), [0.0; 3]);
                }
            }
        }
    }
}

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/c3d")
}

#[test]
fn vax_encoding_anchor() {
    // VAX F 1.0 is the longword 0x00004080 (exponent 129, significand 0.5): bytes 80 40 00 00.
    assert_eq!(vax_bytes(1.0), [0x80, 0x40, 0, 0]);
    assert_eq!(vax_bytes(-2.0), [0x00, 0xc1, 0, 0]);
}

/// Every processor type with both storage kinds, read from the committed fixtures (which
/// must equal what this test writes; `MAB_REGEN_FIXTURES=1` or a missing file rewrites them).
#[test]
fn generated_files_of_every_processor_and_storage() {
    let dir = fixture_dir();
    let regen = std::env::var("MAB_REGEN_FIXTURES").as_deref() == Ok("1");
    for p in [84u8, 85, 86] {
        for storage in [C3dStorage::Int, C3dStorage::Real] {
            let fixture = small(p, storage);
            let bytes = fixture.bytes();
            let path = dir.join(name(p, storage));
            if regen || !path.exists() {
                std::fs::create_dir_all(&dir).unwrap();
                std::fs::write(&path, &bytes).unwrap();
            }
            let on_disk = std::fs::read(&path).unwrap();
            assert!(
                on_disk == bytes,
                "{} differs from what the test writes (MAB_REGEN_FIXTURES=1 rewrites it)",
                path.display()
            );
            let c = read_c3d(&path).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(c.storage, storage);
            check_small(&fixture, &c);
        }
    }
}

#[test]
fn big_endian_file_read_as_intel_is_rejected_or_differs() {
    // The processor byte decides the byte order: the same file relabelled Intel must not
    // decode to the same numbers.
    let fixture = small(86, C3dStorage::Real);
    let mut bytes = fixture.bytes();
    bytes[512 + 3] = 84;
    match parse_c3d(&bytes, Path::new("relabelled.c3d")) {
        Err(e) => assert!(e.to_string().contains("byte offset"), "{e}"),
        Ok(c) => assert_ne!(c.frames(), 4, "big-endian data decoded as Intel"),
    }
}

#[test]
fn labels_continue_in_labels2_and_missing_ones_are_named_by_index() {
    let mut f = small(84, C3dStorage::Real);
    f.labels = vec!["A", "B"];
    f.labels_split = Some(1);
    let c = parse_c3d(&f.bytes(), Path::new("labels.c3d")).unwrap();
    assert_eq!(c.labels, ["A", "B", "P2"]);
    assert_eq!(c.labels_in_file, 2);

    f.labels = vec!["A", "", "C", "D", "E"];
    f.labels_split = Some(2);
    let c = parse_c3d(&f.bytes(), Path::new("labels.c3d")).unwrap();
    assert_eq!(c.labels, ["A", "P1", "C"]);
    assert_eq!(c.labels_in_file, 5);
    assert_eq!(c.point_index("C"), Some(2));
}

#[test]
fn units_are_honoured() {
    let mut f = small(84, C3dStorage::Real);
    f.units = "m";
    let c = parse_c3d(&f.bytes(), Path::new("metres.c3d")).unwrap();
    assert_eq!(c.units, C3dUnits::Metres);
    assert_eq!(c.positions.xyz(0, 0), [100.0, -200.5, 1500.25]);

    f.units = "cm";
    let c = parse_c3d(&f.bytes(), Path::new("cm.c3d")).unwrap();
    assert_eq!(c.units, C3dUnits::Other("cm".into()));
    assert!((c.positions.xyz(0, 0)[0] - 1.0).abs() < 1e-12);

    f.units = "furlong";
    let e = parse_c3d(&f.bytes(), Path::new("furlong.c3d")).unwrap_err();
    assert!(e.to_string().contains("furlong"), "{e}");
}

#[test]
fn nan_coordinates_are_missing_whatever_the_residual() {
    let mut f = small(84, C3dStorage::Real);
    f.samples[3][0] = Some(([f32::NAN, 1.0, 2.0], 5));
    let c = parse_c3d(&f.bytes(), Path::new("nan.c3d")).unwrap();
    assert!(!c.mask.observed(3, 0));
    assert!(c.residuals[9] >= 0.0);
    assert_eq!(c.positions.xyz(3, 0), [0.0; 3]);
    assert_eq!(c.mask.missing_count(), 3);
}

// ---------------------------------------------------------------------------------------------
// Damaged input

/// Parses without letting a panic escape; a panic fails the test naming the input.
fn try_parse(bytes: &[u8], what: &str) -> Result<C3d, Error> {
    match catch_unwind(AssertUnwindSafe(|| {
        parse_c3d(bytes, Path::new("damaged.c3d"))
    })) {
        Ok(r) => r,
        Err(_) => panic!("parse_c3d panicked on {what}"),
    }
}

fn assert_located(e: &Error, what: &str) {
    let text = e.to_string();
    assert!(
        text.contains("damaged.c3d") && text.contains("byte offset"),
        "{what}: error does not say where: {text}"
    );
}

/// Every truncation shorter than the data needs is an error; longer ones (block padding)
/// either fail or give the full file's shape.
fn truncations(bytes: &[u8], whole: &C3d, label: &str, lengths: impl Iterator<Item = usize>) {
    let padding_ends = bytes.len().saturating_sub(511);
    for len in lengths {
        let what = format!("{label} cut to {len} bytes");
        match try_parse(&bytes[..len], &what) {
            Err(e) => assert_located(&e, &what),
            Ok(c) => {
                assert!(len >= padding_ends, "{what}: parsed");
                assert_eq!(
                    (c.frames(), c.points()),
                    (whole.frames(), whole.points()),
                    "{what}"
                );
            }
        }
    }
}

#[test]
fn truncated_generated_files_are_errors() {
    for p in [84u8, 85, 86] {
        for storage in [C3dStorage::Int, C3dStorage::Real] {
            let bytes = small(p, storage).bytes();
            let whole = parse_c3d(&bytes, Path::new("whole.c3d")).unwrap();
            truncations(&bytes, &whole, &name(p, storage), 0..bytes.len());
        }
    }
}

#[test]
fn truncated_real_file_is_an_error_at_every_length() {
    let Some(dir) = c3d_dir() else { return };
    for name in ["Eb015pi.c3d", "kinematics_racing_propulsion.c3d"] {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        let whole = parse_c3d(&bytes, Path::new(name)).unwrap();
        // Every length through the header, parameters and first data blocks and the last
        // blocks; a stride in between (each parse there stops at the same size check).
        let n = bytes.len();
        let lengths = (0..n.min(16 * 512))
            .chain((16 * 512..n.saturating_sub(2048)).step_by(61))
            .chain(n.saturating_sub(2048).max(16 * 512)..n);
        truncations(&bytes, &whole, name, lengths);
    }
}

#[test]
fn flipped_bits_never_panic() {
    let mut inputs = Vec::new();
    for p in [84u8, 85, 86] {
        for storage in [C3dStorage::Int, C3dStorage::Real] {
            inputs.push((name(p, storage), small(p, storage).bytes(), usize::MAX));
        }
    }
    if let Some(dir) = c3d_dir() {
        // The header and parameter section of a real file (data bits only change values).
        let bytes = std::fs::read(dir.join("Eb015pi.c3d")).unwrap();
        inputs.push(("Eb015pi.c3d".into(), bytes, 10 * 512));
    }
    let mut errors = 0usize;
    let mut flips = 0usize;
    for (label, bytes, limit) in inputs {
        let mut damaged = bytes.clone();
        for i in 0..bytes.len().min(limit) {
            for bit in 0..8 {
                damaged[i] ^= 1 << bit;
                let what = format!("{label} with bit {bit} of byte {i} flipped");
                if let Err(e) = try_parse(&damaged, &what) {
                    assert_located(&e, &what);
                    errors += 1;
                }
                flips += 1;
                damaged[i] ^= 1 << bit;
            }
        }
    }
    eprintln!("{flips} bit flips, {errors} rejected");
    assert!(errors > 0);
}

#[test]
fn flips_that_must_be_rejected() {
    let bytes = small(84, C3dStorage::Int).bytes();
    let cases: [(&str, usize, u8); 5] = [
        ("header key", 1, 0x51),
        ("parameter block 0", 0, 0),
        ("parameter block past the end", 0, 200),
        ("processor type 87", 512 + 3, 87),
        ("processor type 83", 512 + 3, 83),
    ];
    for (what, at, value) in cases {
        let mut b = bytes.clone();
        b[at] = value;
        let e = try_parse(&b, what)
            .err()
            .unwrap_or_else(|| panic!("{what}: accepted"));
        assert_located(&e, what);
    }
}

/// A fixture whose parameter `group:name` (group 1 = POINT, 2 = ANALOG) is replaced.
fn with_param(f: &Fixture, id: i8, name: &str, entry: Entry) -> Vec<u8> {
    f.bytes_with(|entries| {
        let at = entries
            .iter()
            .position(|e| {
                e.bytes[1] as i8 == id && &e.bytes[2..2 + e.bytes[0] as usize] == name.as_bytes()
            })
            .unwrap_or_else(|| panic!("no parameter {name}"));
        entries[at] = entry;
    })
}

#[test]
fn absurd_counts_are_errors() {
    let f = small(84, C3dStorage::Real);
    let p = 84;
    let mut cases: Vec<(&str, Vec<u8>)> = vec![
        (
            "POINT:FRAMES 65535",
            with_param(&f, 1, "FRAMES", int_param(p, 1, "FRAMES", 65535)),
        ),
        (
            "POINT:FRAMES as float 4e9",
            with_param(&f, 1, "FRAMES", float_param(p, 1, "FRAMES", 4.0e9)),
        ),
        (
            "POINT:FRAMES -1.5",
            with_param(&f, 1, "FRAMES", float_param(p, 1, "FRAMES", -1.5)),
        ),
        (
            "POINT:USED 65535",
            with_param(&f, 1, "USED", int_param(p, 1, "USED", 65535)),
        ),
        (
            "POINT:SCALE 0",
            with_param(&f, 1, "SCALE", float_param(p, 1, "SCALE", 0.0)),
        ),
        (
            "POINT:SCALE NaN",
            with_param(&f, 1, "SCALE", float_param(p, 1, "SCALE", f32::NAN)),
        ),
        (
            "POINT:USED as text",
            with_param(&f, 1, "USED", text_param(1, "USED", &["many"])),
        ),
        (
            "POINT:FRAMES without a value",
            with_param(&f, 1, "FRAMES", param(1, "FRAMES", 2, &[0], &[])),
        ),
        (
            "POINT:LABELS of 255^7 characters",
            with_param(&f, 1, "LABELS", param(1, "LABELS", -1, &[255; 7], b"AB")),
        ),
        (
            "parameter type 3",
            with_param(&f, 1, "RATE", param(1, "RATE", 3, &[], &[0; 3])),
        ),
        (
            "entry with group id 0",
            with_param(&f, 1, "RATE", param(0, "RATE", 4, &[], &[0; 4])),
        ),
    ];
    // Header counts the parameters do not override.
    let bytes = f.bytes();
    let mut header_points = bytes.clone();
    header_points[2..4].copy_from_slice(&60000u16.to_le_bytes());
    cases.push(("header points 60000", header_points));
    let mut analog = bytes.clone();
    analog[4..6].copy_from_slice(&65535u16.to_le_bytes());
    cases.push(("header analog 65535 per frame", analog));
    let mut both_points = with_param(&f, 1, "USED", int_param(p, 1, "USED", 65535));
    both_points[2..4].copy_from_slice(&65535u16.to_le_bytes());
    cases.push(("header and POINT:USED 65535", both_points));
    for (what, block) in [
        ("POINT:DATA_START 1 (the header)", 1),
        ("POINT:DATA_START 2 (the parameters)", 2),
        ("POINT:DATA_START 60000", 60000),
    ] {
        let mut g = f.clone();
        g.force_data_start = Some(block);
        cases.push((what, g.bytes()));
    }

    for (what, bytes) in cases {
        let e = try_parse(&bytes, what)
            .err()
            .unwrap_or_else(|| panic!("{what}: accepted"));
        assert_located(&e, what);
        eprintln!("{what}: {e}");
    }
}

#[test]
fn rate_falls_back_to_the_header_and_must_exist() {
    let f = small(84, C3dStorage::Real);
    let nan_rate = with_param(&f, 1, "RATE", float_param(84, 1, "RATE", f32::NAN));
    let c = parse_c3d(&nan_rate, Path::new("rate.c3d")).unwrap();
    assert_eq!(c.rate, 60.0);
    let mut no_rate = nan_rate.clone();
    no_rate[20..24].copy_from_slice(&0f32.to_le_bytes());
    let e = try_parse(&no_rate, "no rate").unwrap_err();
    assert!(e.to_string().contains("frame rate"), "{e}");
}

#[test]
fn garbage_never_panics() {
    // A small deterministic generator: the same inputs every run.
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    for round in 0..3000 {
        let len = (next() % 4096) as usize;
        let mut bytes: Vec<u8> = (0..len).map(|_| next() as u8).collect();
        // Most rounds get a valid key, parameter pointer and processor, to reach the parser.
        if round % 4 != 0 && len > 520 {
            bytes[0] = 2;
            bytes[1] = 0x50;
            bytes[512 + 3] = 84 + (round % 3) as u8;
        }
        let what = format!("garbage round {round}");
        if let Err(e) = try_parse(&bytes, &what) {
            assert_located(&e, &what);
        }
    }
}
