//! Just enough of NumPy's `.npy` format for `mab fill`'s interchange: read float32/float64 and
//! uint8/bool arrays in C order, write float32 and uint8.
//!
//! Format (numpy.lib.format): magic `\x93NUMPY`, major/minor version, header length (u16 for
//! 1.0, u32 for 2.0/3.0), an ASCII Python dict with `descr`, `fortran_order`, `shape`, then
//! the raw data.

use std::io::Write;
use std::path::Path;

#[derive(Debug, Clone, PartialEq)]
pub enum NpyData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    U8(Vec<u8>),
    Bool(Vec<bool>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

impl NpyArray {
    /// Values as f64, whatever the stored float type; `None` for integer/bool arrays.
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        match &self.data {
            NpyData::F32(v) => Some(v.iter().map(|x| *x as f64).collect()),
            NpyData::F64(v) => Some(v.clone()),
            _ => None,
        }
    }

    /// Values as booleans (non-zero = true) for uint8/bool arrays; `None` for floats.
    pub fn to_bool(&self) -> Option<Vec<bool>> {
        match &self.data {
            NpyData::U8(v) => Some(v.iter().map(|x| *x != 0).collect()),
            NpyData::Bool(v) => Some(v.clone()),
            _ => None,
        }
    }

    pub fn dtype_name(&self) -> &'static str {
        match self.data {
            NpyData::F32(_) => "float32",
            NpyData::F64(_) => "float64",
            NpyData::U8(_) => "uint8",
            NpyData::Bool(_) => "bool",
        }
    }
}

pub fn read(path: &Path) -> Result<NpyArray, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    parse(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

pub fn parse(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let end = start
        .checked_add(header_len)
        .filter(|e| *e <= bytes.len())
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(&bytes[start..end]).map_err(|_| "header is not text")?;
    let descr = dict_value(header, "descr").ok_or("header has no 'descr'")?;
    let descr = descr.trim_matches(|c| c == '\'' || c == '"');
    let fortran = dict_value(header, "fortran_order").ok_or("header has no 'fortran_order'")?;
    if fortran.trim() != "False" {
        return Err("Fortran-ordered arrays are not supported; save with C order".into());
    }
    let shape = parse_shape(header)?;
    let count = shape
        .iter()
        .try_fold(1usize, |a, d| a.checked_mul(*d))
        .ok_or("shape too large")?;
    let body = &bytes[end..];
    let need = |size: usize| -> Result<&[u8], String> {
        let n = count.checked_mul(size).ok_or("shape too large")?;
        if body.len() < n {
            return Err(format!(
                "data truncated: {} bytes for {count} values of {size} bytes",
                body.len()
            ));
        }
        Ok(&body[..n])
    };
    let data = match descr {
        "<f4" | "=f4" => NpyData::F32(
            need(4)?
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        ">f4" => NpyData::F32(
            need(4)?
                .chunks_exact(4)
                .map(|c| f32::from_be_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        ),
        "<f8" | "=f8" => NpyData::F64(
            need(8)?
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("chunk of 8")))
                .collect(),
        ),
        ">f8" => NpyData::F64(
            need(8)?
                .chunks_exact(8)
                .map(|c| f64::from_be_bytes(c.try_into().expect("chunk of 8")))
                .collect(),
        ),
        "|u1" | "<u1" | "u1" => NpyData::U8(need(1)?.to_vec()),
        "|b1" | "b1" => NpyData::Bool(need(1)?.iter().map(|b| *b != 0).collect()),
        other => {
            return Err(format!(
            "dtype {other:?} is not supported (use float32/float64 positions and uint8/bool masks)"
        ))
        }
    };
    Ok(NpyArray { shape, data })
}

/// The text after `'key':` up to the next top-level comma or closing brace.
fn dict_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header
        .find(&format!("'{key}'"))
        .or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = &header[at + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?.trim_start();
    let mut depth = 0i32;
    for (i, c) in rest.char_indices() {
        match c {
            '(' | '[' => depth += 1,
            ')' | ']' => depth -= 1,
            ',' | '}' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
    }
    None
}

fn parse_shape(header: &str) -> Result<Vec<usize>, String> {
    let v = dict_value(header, "shape").ok_or("header has no 'shape'")?;
    let inner = v
        .trim()
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or("shape is not a tuple")?;
    inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad shape entry {s:?}"))
        })
        .collect()
}

fn write_header(w: &mut impl Write, descr: &str, shape: &[usize]) -> std::io::Result<()> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Pad with spaces so that magic + version + length + header + '\n' is a multiple of 64.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    w.write_all(b"\x93NUMPY\x01\x00")?;
    w.write_all(&(header.len() as u16).to_le_bytes())?;
    w.write_all(header.as_bytes())
}

pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), String> {
    let mut buf = Vec::with_capacity(128 + data.len() * 4);
    write_header(&mut buf, "<f4", shape).map_err(|e| e.to_string())?;
    for v in data {
        buf.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, buf).map_err(|e| format!("{}: {e}", path.display()))
}

pub fn write_u8(path: &Path, shape: &[usize], data: &[u8]) -> Result<(), String> {
    let mut buf = Vec::with_capacity(128 + data.len());
    write_header(&mut buf, "|u1", shape).map_err(|e| e.to_string())?;
    buf.extend_from_slice(data);
    std::fs::write(path, buf).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_f32_and_u8() {
        let dir = std::env::temp_dir().join(format!("mab-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let vals: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
        write_f32(&p, &[2, 4, 3], &vals).unwrap();
        let a = read(&p).unwrap();
        assert_eq!(a.shape, vec![2, 4, 3]);
        assert_eq!(a.data, NpyData::F32(vals));
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(
            (bytes.len() - 24 * 4) % 64,
            0,
            "header is padded to 64 bytes"
        );
        let m = dir.join("m.npy");
        write_u8(&m, &[5], &[1, 0, 1, 1, 0]).unwrap();
        let b = read(&m).unwrap();
        assert_eq!(b.shape, vec![5]);
        assert_eq!(b.to_bool().unwrap(), vec![true, false, true, true, false]);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn parses_numpy_written_header() {
        // The exact bytes numpy 1.26 writes for np.zeros((2,3), np.float64).
        let mut bytes = b"\x93NUMPY\x01\x00v\x00".to_vec();
        let mut h = "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }".to_string();
        while !(10 + h.len() + 1).is_multiple_of(64) {
            h.push(' ');
        }
        h.push('\n');
        bytes.extend_from_slice(h.as_bytes());
        bytes.extend_from_slice(&[0u8; 48]);
        let a = parse(&bytes).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.to_f64().unwrap(), vec![0.0; 6]);
    }

    #[test]
    fn rejects_bad_input() {
        assert!(parse(b"hello").is_err());
        assert!(parse(b"\x93NUMPY\x01\x00\xff\x00{").is_err());
        let mut ok = Vec::new();
        write_header(&mut ok, "<f4", &[10]).unwrap();
        assert!(parse(&ok).unwrap_err().contains("truncated"));
        let mut i8h = Vec::new();
        write_header(&mut i8h, "<i8", &[1]).unwrap();
        i8h.extend_from_slice(&[0; 8]);
        assert!(parse(&i8h).unwrap_err().contains("not supported"));
    }
}
