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
//! the container, the metadata, that every tensor the configuration calls for is present with
//! its shape, the checksum, then that the weights hold only finite numbers.
//!
//! Two layers. [`decode`] and [`encode`] turn bytes into a [`ModelFile`] and plain [`Weights`]
//! and back, with no tensor library: all the byte handling, and what the `modelfile` fuzz
//! target runs (it builds without candle, feature `network` off). With `network` on (the
//! default), [`load_bytes_on`] is `decode` followed by filling a candle `VarMap`, and
//! [`to_bytes`] reads a `VarMap` into `Weights` for `encode`.

use std::collections::BTreeMap;
#[cfg(feature = "network")]
use std::path::Path;

#[cfg(feature = "network")]
use candle_core::{DType, Device, Tensor};
#[cfg(feature = "network")]
use candle_nn::VarMap;
use safetensors::tensor::{Dtype, SafeTensors};

use crate::config::{expected_shapes, Config};
use crate::error::{Error, Result};
#[cfg(feature = "network")]
use crate::network::{locked_vars, same_dims, zeroed_varmap, Mab};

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

/// How a model file stores its weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    F32,
    /// Rounded to f16: half the size; decoding widens to f32.
    F16,
}

/// One weight tensor as plain numbers: its shape and its values in row-major order, as f32.
#[derive(Clone, Debug, PartialEq)]
pub struct PlainTensor {
    pub shape: Vec<usize>,
    pub values: Vec<f32>,
}

/// A model's weights by tensor name (the names and shapes [`expected_shapes`] gives).
pub type Weights = BTreeMap<String, PlainTensor>;

/// A configuration small enough that its model file is a few kilobytes (3 points, windows of
/// 4 frames, 3 attention heads of 2, every layer a few units wide): for the byte layer's tests
/// and the fuzzer's seed files.
pub fn small_config() -> Config {
    Config {
        points: 3,
        encoder_hidden: vec![8, 6],
        attention_heads: 3,
        head_dim: 2,
        lstm_hidden: 4,
        decoder_hidden: vec![5],
        window: 4,
        ..Config::default()
    }
}

/// Every tensor `cfg` calls for, filled with values in [-1, 1) from an xorshift64 generator
/// started at `state` (which must not be 0): distinct values, so a mixed-up tensor shows, and
/// the same on every run. For tests and the fuzzer's seed files; no candle needed.
pub fn pattern_weights(cfg: &Config, mut state: u64) -> Weights {
    expected_shapes(cfg)
        .into_iter()
        .map(|(name, shape)| {
            let n = shape.iter().product();
            let values = (0..n)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
                })
                .collect();
            (name, PlainTensor { shape, values })
        })
        .collect()
}

/// The model file as bytes, from plain weights. `weights` must hold exactly the tensors the
/// configuration calls for, each with its shape and as many finite values (within f16's range
/// for [`Precision::F16`]): what would not load again is refused here, before anything is
/// written.
pub fn encode(mf: &ModelFile, weights: &Weights, precision: Precision) -> Result<Vec<u8>> {
    let mut meta = metadata(mf)?;
    let expected = expected_shapes(&mf.config);
    let mut stored = Vec::with_capacity(expected.len());
    for (name, shape) in &expected {
        let t = weights
            .get(name)
            .ok_or_else(|| Error::Shape(format!("the weights have no tensor {name}")))?;
        if t.shape != *shape {
            return Err(Error::Shape(format!(
                "{name} has shape {:?}, the config calls for {shape:?}",
                t.shape
            )));
        }
        // A validated configuration's shapes cannot overflow (Config::weight_count).
        let n: usize = shape.iter().product();
        if t.values.len() != n {
            return Err(Error::Shape(format!(
                "{name} holds {} values for shape {shape:?} ({n})",
                t.values.len()
            )));
        }
        if let Some(i) = t.values.iter().position(|v| !v.is_finite()) {
            return Err(Error::Invalid(format!(
                "tensor {name} holds a non-finite value ({}) at index {i}",
                t.values[i]
            )));
        }
        let (dtype, data) = match precision {
            Precision::F32 => (
                Dtype::F32,
                t.values.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ),
            Precision::F16 => {
                let h: Vec<half::f16> = t.values.iter().map(|&x| half::f16::from_f32(x)).collect();
                if let Some(i) = h.iter().position(|v| !v.is_finite()) {
                    return Err(Error::Invalid(format!(
                        "tensor {name}: value {} at index {i} is beyond f16's range (±65504); \
                         save in f32",
                        t.values[i]
                    )));
                }
                (Dtype::F16, h.iter().flat_map(|x| x.to_le_bytes()).collect())
            }
        };
        stored.push(Stored {
            name: name.clone(),
            dtype,
            shape: shape.clone(),
            data,
        });
    }
    if weights.len() != expected.len() {
        let extra: Vec<&String> = weights
            .keys()
            .filter(|k| !expected.contains_key(*k))
            .collect();
        return Err(Error::Shape(format!(
            "the weights hold tensors the config does not: {extra:?}"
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

/// The `__metadata__` string map of a safetensors header, copied (a file without one is not a
/// mab model).
fn metadata_map(header: &safetensors::tensor::Metadata) -> Result<BTreeMap<String, String>> {
    let map = header
        .metadata()
        .as_ref()
        .ok_or_else(|| Error::ModelFile("no __metadata__ (not a mab model)".into()))?;
    Ok(map.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
}

/// Decodes and validates a model file's bytes into its description and plain weights, with no
/// tensor library (the loader's byte handling: [`load_bytes_on`] calls it, and it is what the
/// `modelfile` fuzz target runs). Every problem is an [`Error::ModelFile`] saying what is
/// wrong, never a panic.
pub fn decode(bytes: &[u8]) -> Result<(ModelFile, Weights)> {
    let bad = |m: String| Error::ModelFile(m);
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| {
        bad(format!(
            "not a safetensors file ({} bytes): {e}",
            bytes.len()
        ))
    })?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("safetensors: {e}")))?;
    let meta = metadata_map(&header)?;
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

    // Everything is checked against the file itself before the weights are decoded, so a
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
    let mut weights = Weights::new();
    for (name, view) in &views {
        // safetensors has checked that each tensor's bytes are exactly its shape's worth.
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
        weights.insert(
            name.to_string(),
            PlainTensor {
                shape: view.shape().to_vec(),
                values,
            },
        );
    }
    Ok((mf, weights))
}

/// The bytes of a model file with its `checksum` entry recomputed over what they now hold,
/// all else as it was. For fuzzing and for tests that damage a file on purpose past the
/// checksum (edited weights, a planted NaN): without it every change to the weights stops at
/// the checksum, and the checks after it are never reached. Bytes that are not a safetensors
/// file with a metadata map are an [`Error::ModelFile`].
pub fn reseal(bytes: &[u8]) -> Result<Vec<u8>> {
    let bad = |m: String| Error::ModelFile(m);
    let st = SafeTensors::deserialize(bytes).map_err(|e| bad(format!("safetensors: {e}")))?;
    let (n, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| bad(format!("safetensors: {e}")))?;
    let meta = metadata_map(&header)?;
    let mut names = st.names();
    names.sort_unstable();
    let mut views = Vec::with_capacity(names.len());
    for name in names {
        let view = st
            .tensor(name)
            .map_err(|e| bad(format!("tensor {name}: {e}")))?;
        views.push((name, view));
    }
    // The order decode checks in: tensor names sorted, as expected_shapes gives them.
    let sum = checksum(
        &meta,
        views
            .iter()
            .map(|(n, v)| (*n, dtype_name(v.dtype()), v.shape(), v.data())),
    );
    let end = n
        .checked_add(8)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| bad("header past the end".into()))?;
    let mut json: serde_json::Value =
        serde_json::from_slice(&bytes[8..end]).map_err(|e| bad(format!("header JSON: {e}")))?;
    json.get_mut("__metadata__")
        .and_then(|m| m.as_object_mut())
        .ok_or_else(|| bad("no __metadata__".into()))?
        .insert("checksum".into(), serde_json::Value::String(sum));
    let mut text = serde_json::to_vec(&json).map_err(|e| bad(format!("header JSON: {e}")))?;
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - end);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[end..]);
    Ok(out)
}

/// Every tensor of a variable map as plain weights, widened to f32 on the CPU.
#[cfg(feature = "network")]
pub fn weights_of(vars: &VarMap) -> Result<Weights> {
    let data = locked_vars(vars)?;
    let mut out = Weights::new();
    for (name, var) in data.iter() {
        let values = var
            .as_tensor()
            .flatten_all()?
            .to_device(&Device::Cpu)?
            .to_dtype(DType::F32)?
            .to_vec1::<f32>()?;
        out.insert(
            name.clone(),
            PlainTensor {
                shape: var.dims().to_vec(),
                values,
            },
        );
    }
    Ok(out)
}

/// Builds the configuration's network on `device` with the given weights (the candle half of
/// [`load_bytes_on`]); `weights` must hold exactly the network's tensors with their shapes.
#[cfg(feature = "network")]
pub fn varmap_from_weights(
    cfg: &Config,
    mut weights: Weights,
    device: &Device,
) -> Result<(VarMap, Mab)> {
    let (vm, mab) = zeroed_varmap(cfg, device)?;
    {
        let data = locked_vars(&vm)?;
        for (name, var) in data.iter() {
            let t = weights
                .remove(name)
                .ok_or_else(|| Error::Shape(format!("the weights have no tensor {name}")))?;
            same_dims(name, "the weights", &t.shape, var.dims())?;
            var.set(&Tensor::from_vec(t.values, t.shape, device)?)?;
        }
    }
    if !weights.is_empty() {
        let extra: Vec<&String> = weights.keys().collect();
        return Err(Error::Shape(format!(
            "the weights hold tensors the network does not: {extra:?}"
        )));
    }
    Ok((vm, mab))
}

/// The model file as bytes, weights in f32.
#[cfg(feature = "network")]
pub fn to_bytes(mf: &ModelFile, vars: &VarMap) -> Result<Vec<u8>> {
    encode(mf, &weights_of(vars)?, Precision::F32)
}

/// The model file as bytes, weights rounded to f16 (half the size; loading widens to f32).
#[cfg(feature = "network")]
pub fn to_bytes_f16(mf: &ModelFile, vars: &VarMap) -> Result<Vec<u8>> {
    encode(mf, &weights_of(vars)?, Precision::F16)
}

#[cfg(feature = "network")]
fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    // Write beside the target and rename, so an interrupted save never leaves half a model.
    let tmp = path.with_extension("tmp-save");
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

#[cfg(feature = "network")]
pub fn save(path: impl AsRef<Path>, mf: &ModelFile, vars: &VarMap) -> Result<()> {
    write(path.as_ref(), &to_bytes(mf, vars)?)
}

#[cfg(feature = "network")]
pub fn save_f16(path: impl AsRef<Path>, mf: &ModelFile, vars: &VarMap) -> Result<()> {
    write(path.as_ref(), &to_bytes_f16(mf, vars)?)
}

/// Reads a model file; errors name the file.
#[cfg(feature = "network")]
pub fn load(path: impl AsRef<Path>) -> Result<(ModelFile, Mab, VarMap)> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    load_bytes(&bytes).map_err(|e| match e {
        Error::ModelFile(m) => Error::ModelFile(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// Parses a model from bytes onto the CPU.
#[cfg(feature = "network")]
pub fn load_bytes(bytes: &[u8]) -> Result<(ModelFile, Mab, VarMap)> {
    load_bytes_on(bytes, &Device::Cpu)
}

/// Parses and validates a model from bytes ([`decode`]), then builds the network on `device`
/// ([`varmap_from_weights`]); every problem with the bytes is an [`Error::ModelFile`] saying
/// what is wrong, never a panic.
#[cfg(feature = "network")]
pub fn load_bytes_on(bytes: &[u8], device: &Device) -> Result<(ModelFile, Mab, VarMap)> {
    let (mf, weights) = decode(bytes)?;
    let (vm, mab) = varmap_from_weights(&mf.config, weights, device)?;
    Ok((mf, mab, vm))
}

/// The byte layer on its own, so these run in the build without `network` too.
#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> Config {
        small_config()
    }

    fn description(cfg: &Config) -> ModelFile {
        let joints = (0..cfg.points).map(|i| format!("j{i}")).collect();
        let parents = (0..cfg.points).map(|i| i.checked_sub(1)).collect();
        let mut mf = ModelFile::new(cfg.clone(), joints, parents);
        mf.normalisation = serde_json::json!({"scale": 0.25});
        mf
    }

    /// Distinct values in [-1, 1) from a seeded generator, so a mixed-up tensor shows.
    fn weights(cfg: &Config, seed: u64) -> Weights {
        pattern_weights(cfg, seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    /// The message of the model-file error that decoding `bytes` must give.
    fn corrupt(bytes: &[u8], what: &str) -> String {
        let Err(Error::ModelFile(m)) = decode(bytes) else {
            panic!("{what}: no model-file error: {:?}", decode(bytes).err());
        };
        m
    }

    #[test]
    fn encode_decode_round_trips() {
        let cfg = small();
        let mf = description(&cfg);
        let w = weights(&cfg, 3);
        let bytes = encode(&mf, &w, Precision::F32).unwrap();
        let (mf2, w2) = decode(&bytes).unwrap();
        assert_eq!(mf2, mf);
        assert_eq!(w2, w);
        // Deterministic bytes: decode → encode is a fixed point.
        assert_eq!(encode(&mf2, &w2, Precision::F32).unwrap(), bytes);
        let half_bytes = encode(&mf, &w, Precision::F16).unwrap();
        assert!(half_bytes.len() < bytes.len());
        let (_, w16) = decode(&half_bytes).unwrap();
        for (name, t) in &w {
            let got = &w16[name];
            assert_eq!(got.shape, t.shape);
            for (a, b) in t.values.iter().zip(&got.values) {
                assert_eq!(*b, half::f16::from_f32(*a).to_f32(), "{name}");
            }
        }
        assert_eq!(encode(&mf, &w16, Precision::F16).unwrap(), half_bytes);
    }

    #[test]
    fn damaged_bytes_are_refused() {
        let cfg = small();
        let bytes = encode(&description(&cfg), &weights(&cfg, 4), Precision::F32).unwrap();
        for n in (0..bytes.len()).step_by(7).chain([bytes.len() - 1]) {
            corrupt(&bytes[..n], &format!("truncated to {n}"));
        }
        let mut longer = bytes.clone();
        longer.push(0);
        corrupt(&longer, "a byte more");
        let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut checksum_hits = 0;
        for (k, pos) in (0..bytes.len()).step_by(3).enumerate() {
            let mut b = bytes.clone();
            b[pos] ^= 1 << (k % 8);
            let msg = corrupt(&b, &format!("bit {} of byte {pos}", k % 8));
            if pos >= header {
                // Only the checksum sees a flip in the weights.
                assert!(msg.contains("checksum"), "byte {pos}: {msg}");
                checksum_hits += 1;
            }
        }
        assert!(checksum_hits > 100, "{checksum_hits}");
    }

    /// Sizes whose products overflow are a configuration error, not an arithmetic panic.
    #[test]
    fn overflowing_sizes_are_refused() {
        let huge = Config {
            attention_heads: 1 << 40,
            head_dim: 1 << 40,
            ..Config::default()
        };
        assert!(huge.weight_count().is_none());
        assert!(matches!(huge.validate(), Err(Error::Config(_))));
        let huge_lstm = Config {
            lstm_hidden: usize::MAX / 3,
            ..Config::default()
        };
        assert!(huge_lstm.validate().is_err());
        let long = Config {
            window: crate::config::MAX_WINDOW + 1,
            ..Config::default()
        };
        assert!(matches!(long.validate(), Err(Error::Config(_))));
        // Through the file: the config entry claims such sizes.
        let cfg = small();
        let bytes = encode(&description(&cfg), &weights(&cfg, 5), Precision::F32).unwrap();
        let text = String::from_utf8_lossy(&bytes).into_owned();
        let from = "\\\"attention_heads\\\":3";
        assert!(text.contains(from));
        let to = "\\\"attention_heads\\\":1099511627776";
        let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut head = std::str::from_utf8(&bytes[8..header])
            .unwrap()
            .replace(from, to)
            .into_bytes();
        while !head.len().is_multiple_of(8) {
            head.push(b' ');
        }
        let mut damaged = (head.len() as u64).to_le_bytes().to_vec();
        damaged.extend_from_slice(&head);
        damaged.extend_from_slice(&bytes[header..]);
        let msg = corrupt(&damaged, "overflowing sizes");
        assert!(msg.contains("overflows"), "{msg}");
    }

    #[test]
    fn encode_refuses_what_would_not_load() {
        let cfg = small();
        let mf = description(&cfg);
        let good = weights(&cfg, 6);
        let mut w = good.clone();
        w.remove("decoder.fc0.bias");
        assert!(matches!(
            encode(&mf, &w, Precision::F32),
            Err(Error::Shape(_))
        ));
        let mut w = good.clone();
        w.get_mut("encoder.fc0.bias").unwrap().values.pop();
        assert!(matches!(
            encode(&mf, &w, Precision::F32),
            Err(Error::Shape(_))
        ));
        let mut w = good.clone();
        w.get_mut("encoder.fc0.weight").unwrap().shape.reverse();
        assert!(matches!(
            encode(&mf, &w, Precision::F32),
            Err(Error::Shape(_))
        ));
        let mut w = good.clone();
        w.insert("extra".into(), good["encoder.fc0.bias"].clone());
        assert!(matches!(
            encode(&mf, &w, Precision::F32),
            Err(Error::Shape(_))
        ));
        let mut w = good.clone();
        w.get_mut("bilstm.fwd.b_hh").unwrap().values[2] = f32::NAN;
        assert!(matches!(
            encode(&mf, &w, Precision::F32),
            Err(Error::Invalid(_))
        ));
        // Finite in f32, infinite in f16.
        let mut w = good.clone();
        w.get_mut("bilstm.fwd.b_hh").unwrap().values[1] = 70_000.0;
        assert!(encode(&mf, &w, Precision::F32).is_ok());
        let Err(Error::Invalid(msg)) = encode(&mf, &w, Precision::F16) else {
            panic!("an f16 overflow was saved");
        };
        assert!(
            msg.contains("bilstm.fwd.b_hh") && msg.contains("index 1"),
            "{msg}"
        );
        let mut bad = mf.clone();
        bad.parents[0] = Some(0);
        assert!(encode(&bad, &good, Precision::F32).is_err());
    }

    /// Past the checksum: a resealed file reaches the value checks, and a valid file reseals
    /// to itself.
    #[test]
    fn reseal_reaches_the_value_checks() {
        let cfg = small();
        let mf = description(&cfg);
        for precision in [Precision::F32, Precision::F16] {
            let bytes = encode(&mf, &weights(&cfg, 7), precision).unwrap();
            assert_eq!(reseal(&bytes).unwrap(), bytes);
            let mut b = bytes.clone();
            // The last value of the last tensor (in name order) becomes +inf.
            let k = b.len();
            match precision {
                Precision::F32 => b[k - 4..].copy_from_slice(&f32::INFINITY.to_le_bytes()),
                Precision::F16 => b[k - 2..].copy_from_slice(&half::f16::INFINITY.to_le_bytes()),
            }
            assert!(corrupt(&b, "inf").contains("checksum"));
            let msg = corrupt(&reseal(&b).unwrap(), "resealed inf");
            assert!(msg.contains("non-finite") && msg.contains("inf"), "{msg}");
            // Edited but finite weights load once resealed.
            let mut b = bytes.clone();
            b[k - 1] ^= 0x01;
            assert!(decode(&b).is_err());
            let (_, w) = decode(&reseal(&b).unwrap()).unwrap();
            assert_ne!(w, weights(&cfg, 7));
        }
        assert!(reseal(b"not a model").is_err());
    }

    /// The shipped model decodes and re-encodes to the same bytes (f16 → f32 → f16 is exact).
    #[test]
    fn the_default_model_is_a_fixed_point() {
        let Some(bytes) = crate::default_model_bytes() else {
            eprintln!("no default model in this build");
            return;
        };
        let (mf, w) = decode(bytes).unwrap();
        assert_eq!(mf.joints.len(), mf.config.points);
        assert_eq!(encode(&mf, &w, Precision::F16).unwrap(), bytes);
    }
}
