//! C3D reader: 3D marker trajectories, their residuals and an observation mask.
//!
//! A C3D file is a sequence of 512-byte blocks: a header block, a parameter section (groups
//! and typed parameters such as `POINT:LABELS`) and the data section, which holds for every
//! frame the points (x, y, z, residual word) followed by that frame's analog samples. The
//! analog samples are skipped here; they are only counted so the next frame starts where it
//! should.
//!
//! Supported encodings: the three processor types of the format (84 Intel little-endian IEEE,
//! 85 DEC little-endian words with VAX F floats, 86 MIPS/SGI big-endian IEEE) and both storage
//! kinds: 16-bit integers scaled by `POINT:SCALE` when it is positive, 32-bit floats when it
//! is negative.
//!
//! What the reader promises:
//! - positions are converted to metres from `POINT:UNITS`, and otherwise kept **as stored**:
//!   no axis is swapped, so a z-up laboratory stays z up (unlike the y-up positions the
//!   kinematics code produces); callers rotate if they need to;
//! - a sample is missing when its residual is negative, any coordinate is NaN or infinite,
//!   or it is exactly (0, 0, 0); missing samples hold 0.0 in `positions` and the mask says
//!   which entries mean anything;
//! - any byte string gives `Ok` or `Err`, never a panic, and no buffer is sized from a count
//!   in the file before that count has been checked against the file's length.

use crate::{Error, Mask, Positions, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

const BLOCK: usize = 512;
/// Byte 1 of the header: the format's fixed key.
const HEADER_KEY: u8 = 0x50;

/// The unit `POINT:UNITS` names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum C3dUnits {
    Millimetres,
    Metres,
    /// Another length unit the reader knows how to convert (`cm`, `dm`, `in`, `ft`); its text
    /// as the file writes it.
    Other(String),
}

impl C3dUnits {
    /// Metres per file unit (NaN for an `Other` unit the reader does not know; the reader
    /// itself only returns units it can convert).
    pub fn metres_per_unit(&self) -> f64 {
        match self {
            C3dUnits::Millimetres => 0.001,
            C3dUnits::Metres => 1.0,
            C3dUnits::Other(text) => other_unit_factor(text).unwrap_or(f64::NAN),
        }
    }
}

fn other_unit_factor(text: &str) -> Option<f64> {
    match text.to_ascii_lowercase().as_str() {
        "cm" => Some(0.01),
        "dm" => Some(0.1),
        "in" | "inch" | "inches" => Some(0.0254),
        "ft" | "feet" => Some(0.3048),
        _ => None,
    }
}

/// How the data section stores numbers: the sign of `POINT:SCALE`.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum C3dStorage {
    /// 16-bit integers, multiplied by `POINT:SCALE` (> 0).
    Int,
    /// 32-bit floats already in `POINT:UNITS` (`POINT:SCALE` < 0).
    Real,
}

/// The machine that wrote the file (byte 4 of the parameter section, minus 83).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum C3dProcessor {
    /// 84: little-endian integers, IEEE floats.
    Intel,
    /// 85: little-endian integers, VAX F floats.
    Dec,
    /// 86: big-endian integers and IEEE floats.
    Mips,
}

impl C3dProcessor {
    fn from_code(code: u8) -> Option<Self> {
        match code {
            84 => Some(C3dProcessor::Intel),
            85 => Some(C3dProcessor::Dec),
            86 => Some(C3dProcessor::Mips),
            _ => None,
        }
    }

    fn u16(self, b: [u8; 2]) -> u16 {
        match self {
            C3dProcessor::Mips => u16::from_be_bytes(b),
            _ => u16::from_le_bytes(b),
        }
    }

    fn i16(self, b: [u8; 2]) -> i16 {
        self.u16(b) as i16
    }

    fn f32(self, b: [u8; 4]) -> f32 {
        match self {
            C3dProcessor::Intel => f32::from_le_bytes(b),
            C3dProcessor::Mips => f32::from_be_bytes(b),
            C3dProcessor::Dec => vax_f_to_f32(b),
        }
    }
}

/// A VAX F float as DEC machines store it: two little-endian 16-bit words, the first holding
/// the sign, the 8-bit exponent (bias 128) and the top 7 fraction bits, the second the low 16
/// fraction bits. The significand is 0.1fff (binary), not IEEE's 1.fff, so the same bits mean
/// a value four times smaller than in IEEE; it is computed here from its parts instead of
/// reinterpreting bits, which keeps VAX's exponent 255 (a finite number) and its zero exact.
fn vax_f_to_f32(b: [u8; 4]) -> f32 {
    let high = u16::from_le_bytes([b[0], b[1]]) as u32;
    let low = u16::from_le_bytes([b[2], b[3]]) as u32;
    let bits = (high << 16) | low;
    let negative = bits & 0x8000_0000 != 0;
    let exponent = ((bits >> 23) & 0xff) as i32;
    let fraction = bits & 0x007f_ffff;
    if exponent == 0 {
        // Exponent 0 with the sign set is VAX's "reserved operand" (no number); otherwise 0.
        return if negative { f32::NAN } else { 0.0 };
    }
    let significand = f64::from(0x0080_0000 | fraction) / f64::from(1u32 << 24);
    let magnitude = significand * 2f64.powi(exponent - 128);
    (if negative { -magnitude } else { magnitude }) as f32
}

/// One C3D file's points. `positions` and `mask` are `(frames, points)`; `residuals` is one
/// `f32` per (frame, point), row-major like the mask.
#[derive(Clone, Debug)]
pub struct C3d {
    /// One per point (`POINT:USED` of them), from `POINT:LABELS` continued in `POINT:LABELS2`,
    /// `LABELS3`, ...; extra labels beyond `POINT:USED` are dropped, and a point without a
    /// label (or with an empty one) is named `P{index}` with its 0-based index.
    pub labels: Vec<String>,
    /// From `POINT:DESCRIPTIONS` (and `DESCRIPTIONS2`, ...), one per point, "" where absent.
    pub descriptions: Vec<String>,
    /// How many labels the file's `POINT:LABELS*` parameters hold before trimming to
    /// `POINT:USED` (it may hold more labels than points, or fewer).
    pub labels_in_file: usize,
    /// Frames per second: `POINT:RATE`, or the header's rate where the parameter is absent.
    pub rate: f64,
    pub units: C3dUnits,
    pub storage: C3dStorage,
    pub processor: C3dProcessor,
    /// The header's number of the first frame (usually 1).
    pub first_frame: usize,
    /// `POINT:Y_SCREEN`, the axis the file's viewer draws upwards (`"+Z"` in a z-up lab),
    /// where the file says; positions are not rotated to it.
    pub y_screen: Option<String>,
    /// Metres, axes as stored in the file (often z up); 0.0 where `mask` is false.
    pub positions: Positions,
    /// Residual per sample in metres (the stored residual byte times `|POINT:SCALE|`, then
    /// converted like the positions); -1.0 where the file marks the sample invalid.
    pub residuals: Vec<f32>,
    /// `true` = observed; false where the residual is negative, a coordinate is not finite,
    /// or the sample is exactly (0, 0, 0).
    pub mask: Mask,
}

impl C3d {
    pub fn frames(&self) -> usize {
        self.positions.frames
    }

    pub fn points(&self) -> usize {
        self.positions.points
    }

    /// The index of the point with this label, if any.
    pub fn point_index(&self, label: &str) -> Option<usize> {
        self.labels.iter().position(|l| l == label)
    }
}

/// Reads a C3D file from disk.
pub fn read_c3d(path: &Path) -> Result<C3d> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_c3d(&bytes, path)
}

/// Parses the bytes of a C3D file; `file` only names it in errors.
pub fn parse_c3d(bytes: &[u8], file: &Path) -> Result<C3d> {
    let input = Input { bytes, file };
    let header = Header::read(&input)?;
    let params = Parameters::read(&input, &header)?;
    let layout = Layout::resolve(&input, &header, &params)?;
    let (positions, residuals, mask) = read_points(&input, &layout)?;

    let (labels, labels_in_file) = point_names(&input, &params, "LABELS", layout.points)?;
    let labels = labels
        .into_iter()
        .enumerate()
        .map(|(i, l)| l.unwrap_or_else(|| format!("P{i}")))
        .collect();
    let (descriptions, _) = point_names(&input, &params, "DESCRIPTIONS", layout.points)?;
    let descriptions = descriptions
        .into_iter()
        .map(Option::unwrap_or_default)
        .collect();
    let y_screen = match params.get("POINT", "Y_SCREEN") {
        Some(p) => p
            .strings(&input)?
            .into_iter()
            .next()
            .filter(|s| !s.is_empty()),
        None => None,
    };

    Ok(C3d {
        labels,
        descriptions,
        labels_in_file,
        rate: layout.rate,
        units: layout.units,
        storage: layout.storage,
        processor: header.processor,
        first_frame: header.first_frame as usize,
        y_screen,
        positions,
        residuals,
        mask,
    })
}

/// The file's bytes plus its name, so every read is bounds-checked and every error says where.
struct Input<'a> {
    bytes: &'a [u8],
    file: &'a Path,
}

impl<'a> Input<'a> {
    fn err(&self, offset: usize, message: impl std::fmt::Display) -> Error {
        Error::parse(
            PathBuf::from(self.file),
            0,
            format!("byte offset {offset}: {message}"),
        )
    }

    fn slice(&self, offset: usize, len: usize, what: &str) -> Result<&'a [u8]> {
        offset
            .checked_add(len)
            .and_then(|end| self.bytes.get(offset..end))
            .ok_or_else(|| {
                self.err(
                    offset,
                    format!(
                        "{what} needs {len} bytes but the file ends at byte {}",
                        self.bytes.len()
                    ),
                )
            })
    }

    fn array<const N: usize>(&self, offset: usize, what: &str) -> Result<[u8; N]> {
        let s = self.slice(offset, N, what)?;
        let mut out = [0u8; N];
        out.copy_from_slice(s);
        Ok(out)
    }

    fn u8(&self, offset: usize, what: &str) -> Result<u8> {
        Ok(self.array::<1>(offset, what)?[0])
    }
}

struct Header {
    processor: C3dProcessor,
    /// Byte offset of the parameter section.
    parameter_offset: usize,
    /// Number of parameter blocks the parameter section's own header states.
    parameter_blocks: usize,
    points: u16,
    analog_per_frame: u16,
    first_frame: u16,
    last_frame: u16,
    scale: f32,
    data_start_block: u16,
    rate: f32,
}

impl Header {
    fn read(input: &Input) -> Result<Self> {
        if input.bytes.len() < BLOCK {
            return Err(input.err(
                input.bytes.len(),
                format!(
                    "a C3D file starts with a {BLOCK}-byte header block, but the file has only {} bytes",
                    input.bytes.len()
                ),
            ));
        }
        let parameter_block = input.u8(0, "header")?;
        let key = input.u8(1, "header")?;
        if key != HEADER_KEY {
            return Err(input.err(
                1,
                format!("expected the C3D key 0x50 in byte 1 of the header, found {key:#04x} (not a C3D file?)"),
            ));
        }
        if parameter_block == 0 {
            return Err(input.err(
                0,
                "the header's parameter block number is 0 (blocks are numbered from 1)",
            ));
        }
        let parameter_offset = (parameter_block as usize - 1) * BLOCK;
        let section = input.slice(parameter_offset, 4, "the parameter section's first 4 bytes")?;
        let code = section[3];
        let processor = C3dProcessor::from_code(code).ok_or_else(|| {
            input.err(
                parameter_offset + 3,
                format!("unknown processor type {code} (expected 84 Intel, 85 DEC or 86 MIPS)"),
            )
        })?;
        let word = |offset: usize| -> Result<u16> {
            Ok(processor.u16(input.array::<2>(offset, "header")?))
        };
        let float = |offset: usize| -> Result<f32> {
            Ok(processor.f32(input.array::<4>(offset, "header")?))
        };
        Ok(Header {
            processor,
            parameter_offset,
            parameter_blocks: section[2] as usize,
            points: word(2)?,
            analog_per_frame: word(4)?,
            first_frame: word(6)?,
            last_frame: word(8)?,
            scale: float(12)?,
            data_start_block: word(16)?,
            rate: float(20)?,
        })
    }
}

/// A parameter's value as stored: `kind` -1 char, 1 byte, 2 16-bit integer, 4 float.
struct Parameter<'a> {
    /// Byte offset of the parameter's entry, for errors.
    offset: usize,
    /// `GROUP:NAME`, for errors.
    full_name: String,
    kind: i8,
    dims: Vec<usize>,
    data: &'a [u8],
}

impl Parameter<'_> {
    fn element_count(&self) -> usize {
        // Already checked against the file size when the entry was read.
        self.dims.iter().product()
    }

    /// The first element, decoded by `decode` from the parameter's kind (1 a byte, 2 a 16-bit
    /// integer, 4 a float) and bytes; an empty or text parameter is refused, and so is what
    /// `decode` refuses (it says why).
    fn first<T>(
        &self,
        input: &Input,
        decode: impl FnOnce(i8, &[u8]) -> Result<T, String>,
    ) -> Result<T> {
        let bad =
            |what: &str| input.err(self.offset, format!("parameter {} {what}", self.full_name));
        if self.element_count() == 0 {
            return Err(bad("has no value"));
        }
        if !matches!(self.kind, 1 | 2 | 4) {
            return Err(bad("should be a number, found text"));
        }
        decode(self.kind, self.data).map_err(|what| bad(&what))
    }

    /// The first element as a non-negative integer (`u16` for 16-bit integers: counts above
    /// 32767 are written unsigned by most programs).
    fn first_count(&self, input: &Input, processor: C3dProcessor) -> Result<u64> {
        self.first(input, |kind, d| match kind {
            1 => Ok(u64::from(d[0])),
            2 => Ok(u64::from(processor.u16([d[0], d[1]]))),
            _ => {
                let v = processor.f32([d[0], d[1], d[2], d[3]]);
                if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v <= u32::MAX as f32 {
                    Ok(v as u64)
                } else {
                    Err(format!("should be a count, found {v}"))
                }
            }
        })
    }

    /// Every element as 16-bit unsigned words (for TRIAL's two-word frame numbers).
    fn words(&self, input: &Input, processor: C3dProcessor) -> Result<Vec<u16>> {
        if self.kind != 2 {
            return Err(input.err(
                self.offset,
                format!("parameter {} should hold 16-bit integers", self.full_name),
            ));
        }
        Ok(self
            .data
            .chunks_exact(2)
            .map(|c| processor.u16([c[0], c[1]]))
            .collect())
    }

    fn first_float(&self, input: &Input, processor: C3dProcessor) -> Result<f64> {
        self.first(input, |kind, d| match kind {
            1 => Ok(f64::from(d[0])),
            2 => Ok(f64::from(processor.i16([d[0], d[1]]))),
            _ => Ok(f64::from(processor.f32([d[0], d[1], d[2], d[3]]))),
        })
    }

    /// A character parameter as strings: dims `[width, n1, n2, ...]` hold `n1 * n2 * ...`
    /// strings of `width` characters; dims `[width]` one string; no dims a single character.
    fn strings(&self, input: &Input) -> Result<Vec<String>> {
        if self.kind != -1 {
            return Err(input.err(
                self.offset,
                format!("parameter {} should be text", self.full_name),
            ));
        }
        let width = self.dims.first().copied().unwrap_or(1);
        let count: usize = self.dims.iter().skip(1).product();
        Ok((0..count)
            .map(|i| {
                let raw = self.data.get(i * width..(i + 1) * width).unwrap_or(&[]);
                decode_text(raw)
            })
            .collect())
    }
}

/// Text in parameters is mostly ASCII; UTF-8 is taken as such and anything else as Latin-1,
/// which maps every byte to a character, so nothing is lost or rejected. Writers pad with
/// spaces or NULs.
fn decode_text(raw: &[u8]) -> String {
    let text = match std::str::from_utf8(raw) {
        Ok(s) => s.to_string(),
        Err(_) => raw.iter().map(|&b| b as char).collect(),
    };
    text.trim_matches(|c: char| c == '\0' || c.is_whitespace())
        .to_string()
}

struct Parameters<'a> {
    /// Keyed by (group name, parameter name), both upper case: C3D names ignore case.
    by_name: HashMap<(String, String), Parameter<'a>>,
}

impl<'a> Parameters<'a> {
    fn read(input: &Input<'a>, header: &Header) -> Result<Self> {
        let processor = header.processor;
        let start = header.parameter_offset;
        // Entries may not begin past the section the parameter header declares; without a
        // usable declaration, the data section (or the end of the file) bounds it.
        let declared_end = start.saturating_add(header.parameter_blocks * BLOCK);
        let data_offset = (header.data_start_block as usize).saturating_sub(1) * BLOCK;
        let end = if header.parameter_blocks > 0 {
            declared_end
        } else if data_offset > start {
            data_offset
        } else {
            input.bytes.len()
        }
        .min(input.bytes.len());

        let mut groups: HashMap<u8, String> = HashMap::new();
        // (group id, name, parameter), resolved once every group is known: a parameter may
        // come before its group.
        let mut pending: Vec<(u8, String, Parameter<'a>)> = Vec::new();
        let mut pos = start + 4;
        while pos < end {
            let name_len = input.u8(pos, "a parameter entry")? as i8;
            if name_len == 0 {
                break;
            }
            let id = input.u8(pos + 1, "a parameter entry")? as i8;
            // A negative length only says the entry is locked.
            let name_len = name_len.unsigned_abs() as usize;
            let name_bytes = input.slice(pos + 2, name_len, "a parameter name")?;
            let name = decode_text(name_bytes).to_ascii_uppercase();
            let link_pos = pos + 2 + name_len;
            let next = processor.u16(input.array::<2>(link_pos, "a parameter's link")?) as usize;
            let body = link_pos + 2;
            if id < 0 {
                groups.entry(id.unsigned_abs()).or_insert(name);
            } else if id > 0 {
                let kind = input.u8(body, "a parameter's type")? as i8;
                let size: usize = match kind {
                    -1 | 1 => 1,
                    2 => 2,
                    4 => 4,
                    other => {
                        return Err(input.err(
                            body,
                            format!(
                                "parameter {name} has type {other} (expected -1 char, 1 byte, 2 integer or 4 float)"
                            ),
                        ))
                    }
                };
                let ndims = input.u8(body + 1, "a parameter's dimension count")? as usize;
                let dims_raw = input.slice(body + 2, ndims, "a parameter's dimensions")?;
                let dims: Vec<usize> = dims_raw.iter().map(|&d| d as usize).collect();
                let data_pos = body + 2 + ndims;
                let available = input.bytes.len().saturating_sub(data_pos);
                let bytes = dims
                    .iter()
                    .try_fold(size, |acc, &d| acc.checked_mul(d))
                    .filter(|&n| n <= available)
                    .ok_or_else(|| {
                        input.err(
                            body + 1,
                            format!(
                                "parameter {name} has dimensions {dims:?} of {size}-byte values, more than the {available} bytes left in the file"
                            ),
                        )
                    })?;
                let data = input.slice(data_pos, bytes, "a parameter's values")?;
                pending.push((
                    id.unsigned_abs(),
                    name.clone(),
                    Parameter {
                        offset: pos,
                        full_name: name,
                        kind,
                        dims,
                        data,
                    },
                ));
            } else {
                return Err(input.err(
                    pos + 1,
                    format!(
                        "entry {name} has group id 0 (groups are negative, parameters positive)"
                    ),
                ));
            }
            if next == 0 {
                break;
            }
            pos = link_pos + next;
        }

        let mut by_name = HashMap::new();
        for (id, name, mut parameter) in pending {
            // A parameter whose group is never defined cannot be asked for by name.
            if let Some(group) = groups.get(&id) {
                parameter.full_name = format!("{group}:{name}");
                by_name.entry((group.clone(), name)).or_insert(parameter);
            }
        }
        Ok(Parameters { by_name })
    }

    fn get(&self, group: &str, name: &str) -> Option<&Parameter<'a>> {
        self.by_name.get(&(group.to_string(), name.to_string()))
    }
}

/// Everything needed to walk the data section, settled from header and parameters.
struct Layout {
    processor: C3dProcessor,
    storage: C3dStorage,
    points: usize,
    frames: usize,
    analog_per_frame: usize,
    data_offset: usize,
    /// `|POINT:SCALE|`: integer coordinates' multiplier and the residual byte's unit.
    scale_magnitude: f64,
    units: C3dUnits,
    metres_per_unit: f64,
    rate: f64,
}

impl Layout {
    fn resolve(input: &Input, header: &Header, params: &Parameters) -> Result<Self> {
        let processor = header.processor;
        let param = |name: &str| params.get("POINT", name);

        let points = match param("USED") {
            Some(p) => {
                let used = p.first_count(input, processor)?;
                if used != u64::from(header.points) {
                    return Err(input.err(
                        2,
                        format!(
                            "the header says {} points per frame but POINT:USED says {used}",
                            header.points
                        ),
                    ));
                }
                used as usize
            }
            None => header.points as usize,
        };

        let scale = match param("SCALE") {
            Some(p) => p.first_float(input, processor)?,
            None => f64::from(header.scale),
        };
        if !scale.is_finite() || scale == 0.0 {
            return Err(input.err(
                12,
                format!(
                    "POINT:SCALE is {scale}; its sign selects integer (> 0) or float (< 0) storage"
                ),
            ));
        }
        let storage = if scale > 0.0 {
            C3dStorage::Int
        } else {
            C3dStorage::Real
        };

        let frames = frame_count(input, header, params)?;

        let data_start_block = match param("DATA_START") {
            Some(p) => p.first_count(input, processor)?,
            None => u64::from(header.data_start_block),
        };
        let parameter_block = (header.parameter_offset / BLOCK + 1) as u64;
        if data_start_block <= parameter_block {
            return Err(input.err(
                16,
                format!(
                    "the data section starts at block {data_start_block}, not after the parameter section at block {parameter_block}"
                ),
            ));
        }
        let data_offset = usize::try_from(data_start_block - 1)
            .ok()
            .and_then(|b| b.checked_mul(BLOCK))
            .ok_or_else(|| input.err(16, "data start block out of range"))?;

        let analog_per_frame = header.analog_per_frame as usize;
        let word = match storage {
            C3dStorage::Int => 2,
            C3dStorage::Real => 4,
        };
        let frame_bytes = (points * 4 + analog_per_frame) * word;
        let needed = frame_bytes
            .checked_mul(frames)
            .and_then(|n| n.checked_add(data_offset));
        let fits = needed.is_some_and(|n| n <= input.bytes.len());
        if !fits {
            return Err(input.err(
                data_offset,
                format!(
                    "{frames} frames of {points} points and {analog_per_frame} analog samples ({frame_bytes} bytes each) from here need {} bytes, but the file has {}",
                    needed.map_or_else(|| "more than addressable".to_string(), |n| n.to_string()),
                    input.bytes.len()
                ),
            ));
        }

        let (units, metres_per_unit) = units(input, params)?;

        let rate = match param("RATE") {
            Some(p) => p.first_float(input, processor)?,
            None => f64::NAN,
        };
        let rate = if rate.is_finite() && rate > 0.0 {
            rate
        } else {
            f64::from(header.rate)
        };
        if !(rate.is_finite() && rate > 0.0) {
            return Err(input.err(
                20,
                format!("no usable frame rate: POINT:RATE and the header give {rate}"),
            ));
        }

        Ok(Layout {
            processor,
            storage,
            points,
            frames,
            analog_per_frame,
            data_offset,
            scale_magnitude: scale.abs(),
            units,
            metres_per_unit,
            rate,
        })
    }
}

/// TRIAL:ACTUAL_START_FIELD/END_FIELD (two 16-bit words each, low first) count past 65535;
/// then POINT:FRAMES; then the header's first and last frame numbers.
fn frame_count(input: &Input, header: &Header, params: &Parameters) -> Result<usize> {
    let processor = header.processor;
    if let (Some(start), Some(end)) = (
        params.get("TRIAL", "ACTUAL_START_FIELD"),
        params.get("TRIAL", "ACTUAL_END_FIELD"),
    ) {
        let field = |p: &Parameter| -> Result<Option<u64>> {
            let w = p.words(input, processor)?;
            Ok(match w.as_slice() {
                [low, high, ..] => Some(u64::from(*low) | (u64::from(*high) << 16)),
                [low] => Some(u64::from(*low)),
                [] => None,
            })
        };
        if let (Some(first), Some(last)) = (field(start)?, field(end)?) {
            if last < first {
                return Err(input.err(
                    end.offset,
                    format!("TRIAL:ACTUAL_END_FIELD {last} is before ACTUAL_START_FIELD {first}"),
                ));
            }
            return usize::try_from(last - first + 1)
                .map_err(|_| input.err(end.offset, "frame count out of range"));
        }
    }
    if let Some(p) = params.get("POINT", "FRAMES") {
        let frames = p.first_count(input, processor)?;
        return usize::try_from(frames)
            .map_err(|_| input.err(p.offset, "frame count out of range"));
    }
    if header.last_frame < header.first_frame {
        return Err(input.err(
            8,
            format!(
                "the header's last frame {} is before its first frame {}",
                header.last_frame, header.first_frame
            ),
        ));
    }
    Ok((header.last_frame - header.first_frame) as usize + 1)
}

/// POINT:UNITS, or millimetres (the format's default) where the file does not say.
fn units(input: &Input, params: &Parameters) -> Result<(C3dUnits, f64)> {
    let Some(p) = params.get("POINT", "UNITS") else {
        return Ok((C3dUnits::Millimetres, 0.001));
    };
    let text = p.strings(input)?.into_iter().next().unwrap_or_default();
    match text.to_ascii_lowercase().as_str() {
        "mm" | "millimeters" | "millimetres" | "" => Ok((C3dUnits::Millimetres, 0.001)),
        "m" | "meters" | "metres" => Ok((C3dUnits::Metres, 1.0)),
        _ => match other_unit_factor(&text) {
            Some(factor) => Ok((C3dUnits::Other(text), factor)),
            None => Err(input.err(
                p.offset,
                format!(
                    "POINT:UNITS is {text:?}, not a length unit this reader can convert to metres"
                ),
            )),
        },
    }
}

/// `POINT:{base}`, `{base}2`, `{base}3`, ... concatenated, then cut or padded (with `None`)
/// to `points`. Also returns how many the file holds.
fn point_names(
    input: &Input,
    params: &Parameters,
    base: &str,
    points: usize,
) -> Result<(Vec<Option<String>>, usize)> {
    let mut all = Vec::new();
    let mut suffix = 1usize;
    loop {
        let name = if suffix == 1 {
            base.to_string()
        } else {
            format!("{base}{suffix}")
        };
        let Some(p) = params.get("POINT", &name) else {
            break;
        };
        all.extend(p.strings(input)?);
        suffix += 1;
    }
    let in_file = all.len();
    all.truncate(points);
    let mut names: Vec<Option<String>> = all
        .into_iter()
        .map(|s| if s.is_empty() { None } else { Some(s) })
        .collect();
    // `points` is bounded by the data section's size, already checked against the file.
    names.resize(points, None);
    Ok((names, in_file))
}

fn read_points(input: &Input, layout: &Layout) -> Result<(Positions, Vec<f32>, Mask)> {
    let (frames, points) = (layout.frames, layout.points);
    let processor = layout.processor;
    let word = match layout.storage {
        C3dStorage::Int => 2,
        C3dStorage::Real => 4,
    };
    let point_bytes = 4 * word;
    let frame_bytes = (points * 4 + layout.analog_per_frame) * word;
    let section = input.slice(layout.data_offset, frame_bytes * frames, "the data section")?;

    let mut positions = Positions::zeros(frames, points);
    let mut residuals = vec![-1.0f32; frames * points];
    let mut mask = Mask::all_observed(frames, points);
    let to_metres = layout.metres_per_unit;
    let scale = layout.scale_magnitude;

    for f in 0..frames {
        let frame = &section[f * frame_bytes..f * frame_bytes + points * point_bytes];
        for (p, sample) in frame.chunks_exact(point_bytes).enumerate() {
            let (xyz, residual) = match layout.storage {
                C3dStorage::Int => {
                    let v = |i: usize| processor.i16([sample[2 * i], sample[2 * i + 1]]);
                    let xyz = [0, 1, 2].map(|i| f64::from(v(i)) * scale);
                    // High byte: which cameras saw the marker; low byte: residual / scale.
                    // A negative word marks the sample invalid.
                    let last = v(3);
                    let residual = if last < 0 {
                        -1.0
                    } else {
                        f64::from(last & 0xff) * scale
                    };
                    (xyz, residual)
                }
                C3dStorage::Real => {
                    let v = |i: usize| {
                        processor.f32([
                            sample[4 * i],
                            sample[4 * i + 1],
                            sample[4 * i + 2],
                            sample[4 * i + 3],
                        ])
                    };
                    let xyz = [0, 1, 2].map(|i| f64::from(v(i)));
                    // The same camera/residual word as integer storage, held as a float.
                    let last = v(3);
                    let residual = if last.is_nan() || last < 0.0 {
                        -1.0
                    } else {
                        f64::from((last as i32) & 0xff) * scale
                    };
                    (xyz, residual)
                }
            };
            let observed = residual >= 0.0
                && xyz.iter().all(|c| c.is_finite())
                && xyz.iter().any(|&c| c != 0.0);
            let i = f * points + p;
            residuals[i] = if residual < 0.0 {
                -1.0
            } else {
                (residual * to_metres) as f32
            };
            if observed {
                positions.data[3 * i] = xyz[0] * to_metres;
                positions.data[3 * i + 1] = xyz[1] * to_metres;
                positions.data[3 * i + 2] = xyz[2] * to_metres;
            } else {
                mask.data[i] = false;
            }
        }
    }
    Ok((positions, residuals, mask))
}
