//! The model file: safetensors holding the weights (f32, or f16 to halve the size), with
//! metadata in the `__metadata__` string map:
//!
//! | key | value |
//! | --- | --- |
//! | `format` | `mab-model/1` |
//! | `config` | [`Config`] as JSON |
//! | `joints` | JSON array of joint names, in channel order |
//! | `parents` | JSON array, each the parent's index or `null` |
//! | `normalisation` | JSON, the statistics preprocessing needs (filled by training) |
//! | `training` | JSON, the training record (data, epochs, losses, seed, wall time) |
//! | `checksum` | FNV-1a 64 of every other metadata entry and every tensor, as 16 hex digits |
//!
//! safetensors has no checksum of its own, so a flipped bit in the weights would load as a
//! silently different model; ours makes every corruption an error. Loading checks, in order:
//! the container, the metadata, the checksum, then that every tensor the configuration calls
//! for is present with its shape and holds only finite numbers.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use safetensors::tensor::{Dtype, SafeTensors};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::network::{expected_shapes, zeroed_varmap, Mab};

const FORMAT: &str = "mab-model/1";

/// Everything in a model file besides the weights.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelFile {
    pub config: Config,
    /// Joint (point) names in the order of the network's channels.
    pub joints: Vec<String>,
    /// Parent of each joint as an index into `joints`, `None` for a root.
    pub parents: Vec<Option<usize>>,
    pub normalisation: serde_json::Value,
    pub training: serde_json::Value,
}

impl ModelFile {
    /// A description with no statistics or record yet.
    pub fn new(config: Config, joints: Vec<String>, parents: Vec<Option<usize>>) -> Self {
        ModelFile {
            config,
            joints,
            parents,
            normalisation: serde_json::Value::Null,
            training: serde_json::Value::Null,
        }
    }

    /// Checks the joint list against the configuration.
    pub fn validate(&self) -> Result<()> {
        self.config.validate()?;
        let bad = |m: String| Err(Error::ModelFile(m));
        if self.joints.len() != self.config.points {
            return bad(format!(
                "{} joint names for a model of {} points",
                self.joints.len(),
                self.config.points
            ));
        }
        if self.parents.len() != self.joints.len() {
            return bad(format!(
                "{} parents for {} joints",
                self.parents.len(),
                self.joints.len()
            ));
        }
        for (i, p) in self.parents.iter().enumerate() {
            if let Some(p) = *p {
                if p >= self.joints.len() || p == i {
                    return bad(format!(
                        "joint {i} ({}) has parent index {p}, out of range or itself",
                        self.joints[i]
                    ));
                }
            }
        }
        Ok(())
    }
}

/// 64-bit FNV-1a, fed in pieces.
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xCBF2_9CE4_8422_2325)
    }
    fn feed(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01B3);
        }
        // A separator, so ("ab", "c") and ("a", "bc") differ.
        self.0 ^= 0xFF;
        self.0 = self.0.wrapping_mul(0x0000_0100_0000_01B3);
    }
}

/// Checksum over the metadata (without `checksum`) and the tensors, both in name order.
fn checksum<'a>(
    meta: &BTreeMap<String, String>,
    tensors: impl Iterator<Item = (&'a str, &'a str, &'a [usize], &'a [u8])>,
) -> String {
    let mut h = Fnv::new();
    for (k, v) in meta {
        if k != "checksum" {
            h.feed(k.as_bytes());
            h.feed(v.as_bytes());
        }
    }
    for (name, dtype, shape, data) in tensors {
        h.feed(name.as_bytes());
        h.feed(dtype.as_bytes());
        for d in shape {
            h.feed(&(*d as u64).to_le_bytes());
        }
        h.feed(data);
    }
    format!("{:016x}", h.0)
}

fn metadata(mf: &ModelFile) -> Result<BTreeMap<String, String>> {
    mf.validate()?;
    let json = |v: &dyn erased::Json| v.to_json();
    let mut m = BTreeMap::new();
    m.insert("format".to_string(), FORMAT.to_string());
    m.insert("config".to_string(), mf.config.to_json());
    m.insert("joints".to_string(), json(&mf.joints)?);
    m.insert("parents".to_string(), json(&mf.parents)?);
    m.insert("normalisation".to_string(), json(&mf.normalisation)?);
    m.insert("training".to_string(), json(&mf.training)?);
    Ok(m)
}

mod erased {
    use crate::error::{Error, Result};
    pub trait Json {
        fn to_json(&self) -> Result<String>;
    }
    impl<T: serde::Serialize> Json for T {
        fn to_json(&self) -> Result<String> {
            serde_json::to_string(self).map_err(|e| Error::Invalid(format!("metadata JSON: {e}")))
        }
    }
}

/// Tensor bytes as stored, little-endian.
struct Stored {
    name: String,
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

/// The safetensors container, written here rather than by `safetensors::serialize` so the
/// bytes are deterministic (its metadata map is a `HashMap`, whose order changes from run to
/// run): an 8-byte little-endian header length, the JSON header with sorted keys padded with
/// spaces to a multiple of 8, then the tensors back to back in name order.
fn container(meta: &BTreeMap<String, String>, stored: &[Stored]) -> Result<Vec<u8>> {
    let mut header = serde_json::Map::new();
    header.insert(
        "__metadata__".into(),
        serde_json::to_value(meta).unwrap_or_default(),
    );
    let mut offset = 0usize;
    for s in stored {
        let end = offset + s.data.len();
        header.insert(
            s.name.clone(),
            serde_json::json!({
                "dtype": dtype_name(s.dtype),
                "shape": s.shape,
                "data_offsets": [offset, end],
            }),
        );
        offset = end;
    }
    let mut text = serde_json::to_vec(&serde_json::Value::Object(header))
        .map_err(|e| Error::Invalid(format!("model header JSON: {e}")))?;
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + offset);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    for s in stored {
        out.extend_from_slice(&s.data);
    }
    Ok(out)
}

fn dtype_name(d: Dtype) -> &'static str {
    match d {
        Dtype::F16 => "F16",
        Dtype::F32 => "F32",
        _ => "other",
    }
}

fn encode(mf: &ModelFile, vars: &VarMap, half: bool) -> Result<Vec<u8>> {
    let mut meta = metadata(mf)?;
    // The map must hold exactly what this configuration's network has.
    let expected = expected_shapes(&mf.config);
    let data = vars
        .data()
        .lock()
        .map_err(|_| Error::Invalid("variable map lock poisoned".into()))?;
    let mut stored = Vec::new();
    for (name, shape) in &expected {
        let var = data
            .get(name)
            .ok_or_else(|| Error::Shape(format!("the variable map has no tensor {name}")))?;
        if var.dims() != shape.as_slice() {
            return Err(Error::Shape(format!(
                "{name} has shape {:?}, the config calls for {shape:?}",
                var.dims()
            )));
        }
        let flat = var.as_tensor().flatten_all()?.to_device(&Device::Cpu)?;
        let (dtype, bytes) = if half {
            let v = flat.to_dtype(DType::F16)?.to_vec1::<half::f16>()?;
            (Dtype::F16, v.iter().flat_map(|x| x.to_le_bytes()).collect())
        } else {
            let v = flat.to_dtype(DType::F32)?.to_vec1::<f32>()?;
            (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect())
        };
        stored.push(Stored {
            name: name.clone(),
            dtype,
            shape: shape.clone(),
            data: bytes,
        });
    }
    if data.len() != expected.len() {
        let extra: Vec<&String> = data.keys().filter(|k| !expected.contains_key(*k)).collect();
        return Err(Error::Shape(format!(
            "the variable map holds tensors the config does not: {extra:?}"
        )));
    }
    let sum = checksum(
        &meta,
        stored.iter().map(|s| {
            (
                s.name.as_str(),
                dtype_name(s.dtype),
                &s.shape[..],
                &s.data[..],
            )
        }),
    );
    meta.insert("checksum".to_string(), sum);
    container(&meta, &stored)
}

/// The model file as bytes, weights in f32.
pub fn to_bytes(mf: &ModelFile, vars: &VarMap) -> Result<Vec<u8>> {
    encode(mf, vars, false)
}

/// The model file as bytes, weights rounded to f16 (half the size; loading widens to f32).
pub fn to_bytes_f16(mf: &ModelFile, vars: &VarMap) -> Result<Vec<u8>> {
    encode(mf, vars, true)
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    // Write beside the target and rename, so an interrupted save never leaves half a model.
    let tmp = path.with_extension("tmp-save");
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

pub fn save(path: impl AsRef<Path>, mf: &ModelFile, vars: &VarMap) -> Result<()> {
    write(path.as_ref(), &to_bytes(mf, vars)?)
}

pub fn save_f16(path: impl AsRef<Path>, mf: &ModelFile, vars: &VarMap) -> Result<()> {
    write(path.as_ref(), &to_bytes_f16(mf, vars)?)
}

/// Reads a model file; errors name the file.
pub fn load(path: impl AsRef<Path>) -> Result<(ModelFile, Mab, VarMap)> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    load_bytes(&bytes).map_err(|e| match e {
        Error::ModelFile(m) => Error::ModelFile(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// Parses a model from bytes onto the CPU.
pub fn load_bytes(bytes: &[u8]) -> Result<(ModelFile, Mab, VarMap)> {
    load_bytes_on(bytes, &Device::Cpu)
}

/// Parses and validates a model from bytes; every problem is an [`Error::ModelFile`] saying
/// what is wrong, never a panic.
pub fn load_bytes_on(bytes: &[u8], device: &Device) -> Result<(ModelFile, Mab, VarMap)> {
    let bad = |m: String| Error::ModelFile(m);
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| {
        bad(format!(
            "not a safetensors file ({} bytes): {e}",
            bytes.len()
        ))
    })?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("safetensors: {e}")))?;
    let meta: BTreeMap<String, String> = header
        .metadata()
        .as_ref()
        .ok_or_else(|| bad("no __metadata__ (not a mab model)".into()))?
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let field = |k: &str| -> Result<&String> {
        meta.get(k)
            .ok_or_else(|| bad(format!("metadata has no `{k}` entry")))
    };
    let format = field("format")?;
    if format != FORMAT {
        return Err(bad(format!("format `{format}`, expected `{FORMAT}`")));
    }
    let config =
        Config::from_json(field("config")?).map_err(|e| bad(format!("metadata `config`: {e}")))?;
    fn parse<T: serde::de::DeserializeOwned>(k: &str, v: &str) -> Result<T> {
        serde_json::from_str(v).map_err(|e| Error::ModelFile(format!("metadata `{k}`: {e}")))
    }
    let mf = ModelFile {
        config,
        joints: parse("joints", field("joints")?)?,
        parents: parse("parents", field("parents")?)?,
        normalisation: parse("normalisation", field("normalisation")?)?,
        training: parse("training", field("training")?)?,
    };
    mf.validate().map_err(|e| match e {
        Error::ModelFile(m) => bad(m),
        other => bad(other.to_string()),
    })?;

    // Everything is checked against the file itself before the network is allocated, so a
    // damaged size in the metadata cannot ask for more memory than the file holds.
    let expected = expected_shapes(&mf.config);
    let mut names: Vec<&str> = st.names();
    names.sort_unstable();
    for name in &names {
        if !expected.contains_key(*name) {
            return Err(bad(format!(
                "tensor {name} is not part of this configuration's network"
            )));
        }
    }
    let mut views = Vec::with_capacity(expected.len());
    for (name, shape) in &expected {
        let view = st
            .tensor(name)
            .map_err(|_| bad(format!("tensor {name} is missing")))?;
        if view.shape() != shape.as_slice() {
            return Err(bad(format!(
                "tensor {name} has shape {:?}, the config calls for {shape:?}",
                view.shape()
            )));
        }
        if !matches!(view.dtype(), Dtype::F32 | Dtype::F16) {
            return Err(bad(format!(
                "tensor {name} is {:?}, expected F32 or F16",
                view.dtype()
            )));
        }
        views.push((name.as_str(), view));
    }
    let want = field("checksum")?;
    let got = checksum(
        &meta,
        views
            .iter()
            .map(|(n, v)| (*n, dtype_name(v.dtype()), v.shape(), v.data())),
    );
    if *want != got {
        return Err(bad(format!(
            "checksum mismatch (stored {want}, computed {got}): the file is damaged"
        )));
    }
    let (vm, mab) = zeroed_varmap(&mf.config, device)?;
    let data = vm
        .data()
        .lock()
        .map_err(|_| Error::Invalid("variable map lock poisoned".into()))?;
    for (name, view) in &views {
        let raw = view.data();
        let values: Vec<f32> = match view.dtype() {
            Dtype::F16 => raw
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect(),
            _ => raw
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        };
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(bad(format!(
                "tensor {name} holds a non-finite value ({}) at index {i}",
                values[i]
            )));
        }
        let var = data
            .get(*name)
            .ok_or_else(|| bad(format!("tensor {name} is missing")))?;
        let t = Tensor::from_vec(values, view.shape(), device)?;
        var.set(&t)?;
    }
    drop(data);
    Ok((mf, mab, vm))
}
