//! Model handles: the embedded default, a file, a byte buffer; description and saving; the
//! thread count.

use crate::motion::parent_index;
use crate::{get, guard, handle, input, mab_status, put_string, text, Fail, Out, Res, Slot};
use ::mab_model::infer::LoadedModel;
use ::mab_model::modelfile::{self, ModelFile};
use candle_nn::VarMap;
use std::ffi::c_char;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A trained network with its joints, window, frame rate and statistics. Immutable once made:
/// any number of threads may fill with one model at the same time.
pub struct mab_model {
    pub(crate) file: ModelFile,
    pub(crate) vars: VarMap,
    /// Shared with the fillers made from it (`mab_core::fill::Filler`).
    pub(crate) loaded: Arc<LoadedModel>,
}

/// A model's description.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct mab_model_info {
    /// Joints (points) per frame; names and parents via `mab_model_joint_name` and
    /// `mab_model_parents`.
    pub joints: usize,
    /// Frames per window.
    pub window: usize,
    /// The frame rate the model was trained at.
    pub fps: f64,
    /// Trainable numbers in the network.
    pub parameters: usize,
}

// One model may be shared by threads; the compiler checks that the parts allow it.
const _: fn() = || {
    fn shareable<T: Send + Sync>() {}
    shareable::<mab_model>();
};

static MODEL_USED: AtomicBool = AtomicBool::new(false);

/// Called by every model call: after it, the thread count is fixed.
pub(crate) fn note_model_use() {
    MODEL_USED.store(true, Ordering::SeqCst);
}

pub(crate) fn set_threads(threads: usize) -> Res<()> {
    if threads == 0 {
        return Err(Fail::new(
            mab_status::InvalidValue,
            "threads must be at least 1",
        ));
    }
    if MODEL_USED.load(Ordering::SeqCst) {
        return Err(Fail::new(
            mab_status::TooLate,
            "the thread count is fixed once a model call has run; set it before the first one",
        ));
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()
        .map_err(|e| {
            Fail::new(
                mab_status::TooLate,
                format!("the thread pool is already running ({e}); set the thread count before the first model call"),
            )
        })?;
    // candle reads this for its own elementwise parallelism when it first needs it.
    std::env::set_var("CANDLE_NUM_THREADS", threads.to_string());
    Ok(())
}

/// What loading or training a model gives: its file record, network and weights.
pub(crate) type Parts = (ModelFile, ::mab_model::network::Mab, VarMap);

pub(crate) fn from_parts((file, mab, vars): Parts) -> Res<mab_model> {
    let loaded = Arc::new(LoadedModel::from_parts(file.clone(), mab)?);
    Ok(mab_model { file, vars, loaded })
}

/// The end of every call that loads a model: the thread count is fixed from now on, then
/// `load` runs and its model goes into `slot`.
fn load_into(
    slot: Slot<mab_model>,
    load: impl FnOnce() -> ::mab_model::error::Result<Parts>,
) -> Res<()> {
    note_model_use();
    slot.put(from_parts(load()?)?);
    Ok(())
}

/// Loads the model embedded in the library. This build may embed none: then the call returns
/// `MAB_STATUS_NO_DEFAULT_MODEL` with a message and `*out` is untouched; load a model file
/// with `mab_model_load_file` instead, or use a classical fill method. On success `*out`
/// receives a handle the caller frees with `mab_model_free`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_model_load_default(
    out: *mut *mut mab_model,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        let bytes = ::mab_model::default_model_bytes().ok_or_else(|| {
            Fail::new(
                mab_status::NoDefaultModel,
                "this build of libmab embeds no default model (it is built in when \
                 native/mab-model/weights/default.safetensors exists, or MAB_DEFAULT_MODEL names \
                 a model file at build time); load a model file or use a classical method",
            )
        })?;
        load_into(slot, || modelfile::load_bytes(bytes))
    })
}

/// Loads a model file (`path` UTF-8). A missing file: `MAB_STATUS_IO`; a file that is not a
/// valid mab model (bad container, metadata, checksum, tensor shapes, non-finite weights):
/// `MAB_STATUS_CORRUPT_MODEL`. On success `*out` receives a handle the caller frees with
/// `mab_model_free`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_model_load_file(
    path: *const c_char,
    out: *mut *mut mab_model,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        let path = unsafe { text(path, "path") }?;
        load_into(slot, || modelfile::load(path))
    })
}

/// Loads a model from `len` bytes of a model file (copied; the caller keeps its buffer).
/// Statuses as `mab_model_load_file`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_model_load_bytes(
    bytes: *const u8,
    len: usize,
    out: *mut *mut mab_model,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        let bytes = unsafe { input(bytes, len, len, "bytes") }?;
        load_into(slot, || modelfile::load_bytes(bytes))
    })
}

/// Frees a model. NULL is ignored. Not to be called while another thread uses the handle.
#[no_mangle]
pub unsafe extern "C" fn mab_model_free(model: *mut mab_model) {
    unsafe { crate::free_handle(model) }
}

/// Joints, window, frame rate and parameter count. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_model_get_info(
    model: *const mab_model,
    out: *mut mab_model_info,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    unsafe {
        get(model, "model", out, err, err_len, |m| {
            Ok(mab_model_info {
                joints: m.file.joints.len(),
                window: m.file.config.window,
                fps: m.file.config.fps as f64,
                parameters: m.vars.all_vars().iter().map(|v| v.elem_count()).sum(),
            })
        })
    }
}

/// Copies the name of model joint `index` into `buf` (string convention of
/// `mab_skeleton_joint_name`). `model` NULL = CMU's 31 joints in PROTOCOL.md's order (the
/// default model's, and the filler's joints that `mab_skeleton_map` and `mab_repair` take for
/// a NULL model). An index past the last joint: `MAB_STATUS_UNKNOWN_JOINT`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_model_joint_name(
    model: *const mab_model,
    index: usize,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let (name, joints, which) = if model.is_null() {
            let cmu = ::mab_motion::masks::CMU_JOINTS;
            (cmu.get(index).copied(), cmu.len(), "CMU's joint set has")
        } else {
            let m = unsafe { handle(model, "model") }?;
            let joints = &m.file.joints;
            (
                joints.get(index).map(String::as_str),
                joints.len(),
                "the model has",
            )
        };
        let name = name.ok_or_else(|| {
            Fail::new(
                mab_status::UnknownJoint,
                format!("model joint {index} does not exist; {which} {joints}"),
            )
        })?;
        unsafe { put_string(name, buf, buf_len, out_len, "the joint name") }
    })
}

/// Writes each model joint's parent (`-1` for a root) into `parents` (`joints` elements).
/// Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_model_parents(
    model: *const mab_model,
    parents: *mut i32,
    parents_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let m = unsafe { handle(model, "model") }?;
        let o = unsafe { Out::new(parents, parents_len, m.file.parents.len(), "parents") }?;
        o.write(m.file.parents.iter().map(|p| parent_index(*p)));
        Ok(())
    })
}

/// The model's training record as JSON (data, epochs, losses, seed; `null` for an untrained
/// record), copied into `buf` by the string convention of `mab_skeleton_joint_name`.
/// Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_model_training_json(
    model: *const mab_model,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let m = unsafe { handle(model, "model") }?;
        let text = m.file.training.to_string();
        unsafe { put_string(&text, buf, buf_len, out_len, "the training record") }
    })
}

/// Writes the model to a file at `path` (UTF-8), replacing it; the file records the joints,
/// window, frame rate, statistics and training record. An unwritable path: `MAB_STATUS_IO`.
/// Thread-safe (the model is not changed).
#[no_mangle]
pub unsafe extern "C" fn mab_model_save(
    model: *const mab_model,
    path: *const c_char,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let m = unsafe { handle(model, "model") }?;
        let path = unsafe { text(path, "path") }?;
        modelfile::save(path, &m.file, &m.vars)?;
        Ok(())
    })
}
