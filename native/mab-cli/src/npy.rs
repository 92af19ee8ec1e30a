//! `mab fill`'s interchange files through ndarray-npy: read float32/float64 positions and
//! uint8/bool masks (any byte order, C or Fortran order), write float32 and uint8 in C order.

use ndarray::{ArrayD, IxDyn};
use ndarray_npy::{ReadNpyError, ReadNpyExt, ReadableElement, WriteNpyExt};
use std::io::BufWriter;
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

/// `Some(array)` when the file holds `T` (wrapped by `wrap`), `None` when it holds another
/// element type.
fn as_type<T: ReadableElement + Clone>(
    bytes: &[u8],
    wrap: fn(Vec<T>) -> NpyData,
) -> Result<Option<NpyArray>, String> {
    match ArrayD::<T>::read_npy(bytes) {
        // `iter` walks the logical (C) order whatever the file's layout.
        Ok(a) => Ok(Some(NpyArray {
            shape: a.shape().to_vec(),
            data: wrap(a.iter().cloned().collect()),
        })),
        Err(ReadNpyError::WrongDescriptor(_)) => Ok(None),
        Err(e) => Err(e.to_string()),
    }
}

pub fn parse(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 6 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    if let Some(a) = as_type(bytes, NpyData::F32)? {
        return Ok(a);
    }
    if let Some(a) = as_type(bytes, NpyData::F64)? {
        return Ok(a);
    }
    if let Some(a) = as_type(bytes, NpyData::U8)? {
        return Ok(a);
    }
    as_type(bytes, NpyData::Bool)?.ok_or_else(|| {
        "the dtype is not supported (use float32/float64 positions and uint8/bool masks)".into()
    })
}

fn write<T: ndarray_npy::WritableElement + Clone>(
    path: &Path,
    shape: &[usize],
    data: &[T],
) -> Result<(), String> {
    let at = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let a = ArrayD::from_shape_vec(IxDyn(shape), data.to_vec()).map_err(|e| at(&e))?;
    let file = std::fs::File::create(path).map_err(|e| at(&e))?;
    a.write_npy(BufWriter::new(file)).map_err(|e| at(&e))
}

pub fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), String> {
    write(path, shape, data)
}

pub fn write_u8(path: &Path, shape: &[usize], data: &[u8]) -> Result<(), String> {
    write(path, shape, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A .npy file as NumPy writes one (format 1.0, the header padded so that the data starts
    /// at a multiple of 64 bytes) holding `descr` data of `shape`, then `data`.
    fn npy_bytes(descr: &str, fortran: bool, shape: &str, data: &[u8]) -> Vec<u8> {
        let order = if fortran { "True" } else { "False" };
        let mut h = format!("{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape}, }}");
        let unpadded = 10 + h.len() + 1;
        h.push_str(&" ".repeat((64 - unpadded % 64) % 64));
        h.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend_from_slice(&(h.len() as u16).to_le_bytes());
        out.extend_from_slice(h.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn reads_any_order_and_byte_order_in_c_order() {
        // a[r][c] = 3r + c, big-endian float64 stored column by column
        let mut data = Vec::new();
        for c in 0..3 {
            for r in 0..2 {
                data.extend_from_slice(&((3 * r + c) as f64).to_be_bytes());
            }
        }
        let a = parse(&npy_bytes(">f8", true, "(2, 3)", &data)).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.data, NpyData::F64(vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]));
        let b = parse(&npy_bytes("|b1", false, "(3,)", &[1, 0, 1])).unwrap();
        assert_eq!(b.data, NpyData::Bool(vec![true, false, true]));
    }

    #[test]
    fn rejects_what_it_cannot_read_with_a_reason() {
        assert!(parse(b"hello").unwrap_err().contains("bad magic"));
        assert!(parse(b"\x93NUMPY\x01\x00\xff\x00{").is_err());
        let short = parse(&npy_bytes("<f4", false, "(10,)", &[0; 8])).unwrap_err();
        assert!(!short.is_empty());
        let i8s = parse(&npy_bytes("<i8", false, "(1,)", &[0; 8])).unwrap_err();
        assert!(i8s.contains("not supported"), "{i8s}");
    }

    #[test]
    fn round_trips_what_it_writes() {
        let dir = std::env::temp_dir().join(format!("mab-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (f, m) = (dir.join("x.npy"), dir.join("m.npy"));
        write_f32(&f, &[2, 1, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, f32::NAN]).unwrap();
        write_u8(&m, &[2, 1], &[1, 0]).unwrap();
        let x = read(&f).unwrap();
        assert_eq!(x.shape, vec![2, 1, 3]);
        assert_eq!(x.dtype_name(), "float32");
        let v = x.to_f64().unwrap();
        assert_eq!(&v[..5], &[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert!(v[5].is_nan());
        assert_eq!(read(&m).unwrap().to_bool().unwrap(), vec![true, false]);
        // the file starts as NumPy's do, its data aligned to 64 bytes
        let bytes = std::fs::read(&f).unwrap();
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        assert!(write_f32(&f, &[4], &[0.0; 3])
            .unwrap_err()
            .contains("x.npy"));
        assert!(parse(b"not numpy").unwrap_err().contains("bad magic"));
        std::fs::remove_dir_all(&dir).ok();
    }
}
