//! What `hostile.rs` and `loader.rs` both need to call `libmab.so` as a C caller would: the
//! header's statuses and structs mirrored in Rust, the library found and loaded with
//! libloading, its functions looked up by C signature, message buffers, the shared data and
//! the tiny seeded model both suites exercise the network with.
//!
//! Each test crate uses part of it.
#![allow(dead_code)]

use libloading::Library;
use std::ffi::{c_char, c_void, CStr, CString};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

pub type H = *mut c_void;
pub type Status = u32;
pub const OK: Status = 0;
pub const NULL_ARGUMENT: Status = 1;
pub const BAD_SHAPE: Status = 2;
pub const INVALID_VALUE: Status = 3;
pub const NOTHING_OBSERVED: Status = 4;
pub const UNKNOWN_JOINT: Status = 5;
pub const PARSE: Status = 6;
pub const IO: Status = 7;
pub const CORRUPT_MODEL: Status = 8;
pub const NO_DEFAULT_MODEL: Status = 9;
pub const BUFFER_TOO_SMALL: Status = 10;
pub const CANCELLED: Status = 11;
pub const TOO_LATE: Status = 12;
pub const MODEL_REQUIRED: Status = 13;
pub const INTERNAL_PANIC: Status = 14;

// ---------------------------------------------------------------------------------------------
// The header's structs, as the C caller sees them.

/// `mab_method_info`.
#[repr(C)]
pub struct MethodInfo {
    pub value: u32,
    pub name: *const std::ffi::c_char,
    pub label: *const std::ffi::c_char,
    pub description: *const std::ffi::c_char,
    pub needs_model: u8,
}

impl Default for MethodInfo {
    fn default() -> Self {
        MethodInfo {
            value: 0,
            name: std::ptr::null(),
            label: std::ptr::null(),
            description: std::ptr::null(),
            needs_model: 0,
        }
    }
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct FillOptions {
    pub method: u32,
    pub edge: u32,
    pub max_gap: usize,
    pub confidence_passes: u32,
    pub fps: f64,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct RepairOptions {
    pub fill: FillOptions,
    pub mask_descendants: u8,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct MotionInfo {
    pub frames: usize,
    pub joints: usize,
    pub points: usize,
    pub fps: f64,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct ModelInfo {
    pub joints: usize,
    pub window: usize,
    pub fps: f64,
    pub parameters: usize,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct BoneReport {
    pub joint: usize,
    pub frames_filled: usize,
    pub reference_mm: f64,
    pub mean_mm: f64,
    pub max_mm: f64,
    pub mean_percent: f64,
    pub max_percent: f64,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct RepairCounts {
    pub frames: usize,
    pub joints: usize,
    pub bones: usize,
    pub unmapped: usize,
    pub changed: usize,
    pub filled: usize,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct DetectOptions {
    pub spikes: u8,
    pub frozen: u8,
    pub bone_lengths: u8,
    pub spike_threshold: f64,
    pub frozen_speed: f64,
    pub neighbour_speed: f64,
    pub frozen_min_frames: usize,
    pub bone_relative: f64,
    pub bone_absolute: f64,
    pub spike_min_jump: f64,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct Range {
    pub point: usize,
    pub first_frame: usize,
    pub last_frame: usize,
    pub kind: u32,
    pub score: f64,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct TrainOptions {
    pub epochs: usize,
    pub batch: usize,
    pub learning_rate: f64,
    pub lambda: f64,
    pub seed: u64,
    pub max_steps_per_epoch: usize,
    pub mask_variants: usize,
}

#[repr(C)]
#[derive(Copy, Clone, Debug)]
pub struct LayoutNames {
    pub root: *const c_char,
    pub left_shoulder: *const c_char,
    pub right_shoulder: *const c_char,
    pub head: *const c_char,
    pub left_foot: *const c_char,
    pub right_foot: *const c_char,
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Default)]
pub struct TrainerInfo {
    pub clips: usize,
    pub frames_given: usize,
    pub frames_used: usize,
    pub joints: usize,
    pub new_joint_set: u8,
}

pub type Progress = Option<unsafe extern "C" fn(*mut c_void, usize, usize, f64) -> bool>;

// ---------------------------------------------------------------------------------------------
// The library

/// `$MAB_LIB`, else `libmab.so` beside this test binary (`target/<profile>/deps`) or one
/// folder up, where cargo builds it first because this crate depends on mab-ffi.
pub fn library_path() -> PathBuf {
    if let Some(p) = std::env::var_os("MAB_LIB") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("test binary path");
    let deps = exe.parent().expect("deps folder");
    for dir in [deps, deps.parent().unwrap_or(deps)] {
        let p = dir.join("libmab.so");
        if p.is_file() {
            return p;
        }
    }
    panic!(
        "libmab.so not found beside {} (set MAB_LIB)",
        deps.display()
    );
}

pub fn lib() -> &'static Library {
    static LIB: OnceLock<Library> = OnceLock::new();
    LIB.get_or_init(|| unsafe { Library::new(library_path()) }.expect("load libmab.so"))
}

/// A function of the library by name and C signature (hostile.rs checks the signatures it
/// calls against the header in `small_null_pointers`, so a changed one fails there instead of
/// being called wrongly).
macro_rules! f {
    ($name:ident : fn($($arg:ty),*) $(-> $ret:ty)?) => {
        $crate::common::sym::<unsafe extern "C" fn($($arg),*) $(-> $ret)?>(
            concat!(stringify!($name), "\0"),
        )
    };
}

pub fn sym<T: Copy>(name: &str) -> T {
    // SAFETY: each call site states the C signature of the header.
    let s: libloading::Symbol<T> = unsafe { lib().get(name.as_bytes()) }.expect(name);
    *s
}

/// A message buffer.
pub struct Err(pub [c_char; 1024]);

impl Err {
    pub fn new() -> Err {
        Err([0; 1024])
    }
    /// Clears it and hands it to a call, so that what it holds afterwards is that call's.
    pub fn p(&mut self) -> *mut c_char {
        self.0.fill(0);
        self.0.as_mut_ptr()
    }
    pub fn len(&self) -> usize {
        self.0.len()
    }
    pub fn text(&self) -> String {
        unsafe { CStr::from_ptr(self.0.as_ptr()) }
            .to_string_lossy()
            .into_owned()
    }
}

pub fn c(s: &str) -> CString {
    CString::new(s).unwrap()
}

pub fn cpath(p: &Path) -> CString {
    c(p.to_str().unwrap())
}

// ---------------------------------------------------------------------------------------------
// Files

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `$MAB_DATA`, else `<repo>/../shared/data`.
pub fn data() -> PathBuf {
    std::env::var_os("MAB_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join("../shared/data"))
}

/// A small seeded (untrained) model of CMU's 31 joints with real normalisation statistics,
/// as model-file bytes: it exercises every model call without waiting for the trained default.
/// `dropout`: another dropout than the default.
pub fn small_model_bytes(dropout: Option<f32>) -> Vec<u8> {
    let mut cfg = mab_model::config::Config {
        encoder_hidden: vec![32, 64],
        attention_heads: 2,
        head_dim: 32,
        lstm_hidden: 32,
        decoder_hidden: vec![64, 32],
        window: 32,
        ..Default::default()
    };
    if let Some(d) = dropout {
        cfg.dropout = d;
    }
    seeded_model_bytes(cfg, 11)
}

/// A network of `cfg` with weights seeded by `seed` and the normalisation statistics of CMU
/// 02_02, as model-file bytes.
pub fn seeded_model_bytes(cfg: mab_model::config::Config, seed: u64) -> Vec<u8> {
    use mab_model::{modelfile, network, preprocess};
    use mab_motion::{io, kinematics};
    let (vm, _) = network::init_varmap(&cfg, seed).unwrap();
    let (skel, clip) = io::read_motion(&data().join("cmu/subjects/02/02_02.amc"), None).unwrap();
    let pos = kinematics::forward(&skel, &clip).unwrap();
    let joints: Vec<String> = mab_motion::masks::CMU_JOINTS
        .iter()
        .map(|s| s.to_string())
        .collect();
    let norm =
        preprocess::Normalisation::from_training(&preprocess::Layout::cmu(), &joints, &[&pos])
            .unwrap();
    let mut file = modelfile::ModelFile::new(cfg, joints, mab_motion::masks::CMU_PARENTS.to_vec());
    file.normalisation = norm.to_json();
    modelfile::to_bytes(&file, &vm).unwrap()
}

// ---------------------------------------------------------------------------------------------
// Functions both suites hold by value: their long signatures, once.

pub type SkeletonNew = unsafe extern "C" fn(
    *const *const c_char,
    usize,
    *const i32,
    usize,
    *const f32,
    usize,
    *const f32,
    usize,
    *const f32,
    usize,
    *mut H,
    *mut c_char,
    usize,
) -> Status;

pub fn skeleton_new() -> SkeletonNew {
    f!(mab_skeleton_new: fn(*const *const c_char, usize, *const i32, usize, *const f32, usize, *const f32, usize, *const f32, usize, *mut H, *mut c_char, usize) -> Status)
}

pub type FillFn = unsafe extern "C" fn(
    H,
    *const f32,
    usize,
    *const u8,
    usize,
    usize,
    usize,
    *const i32,
    usize,
    *const FillOptions,
    *mut f32,
    usize,
    *mut u8,
    usize,
    *mut f32,
    usize,
    *mut c_char,
    usize,
) -> Status;

pub fn fill_fn() -> FillFn {
    f!(mab_fill: fn(H, *const f32, usize, *const u8, usize, usize, usize, *const i32, usize, *const FillOptions, *mut f32, usize, *mut u8, usize, *mut f32, usize, *mut c_char, usize) -> Status)
}

pub type RepairFn = unsafe extern "C" fn(
    H,
    H,
    *const f32,
    usize,
    *const f32,
    usize,
    *const u8,
    usize,
    usize,
    *const i32,
    usize,
    *const RepairOptions,
    *mut H,
    *mut c_char,
    usize,
) -> Status;

pub fn repair_fn() -> RepairFn {
    f!(mab_repair: fn(H, H, *const f32, usize, *const f32, usize, *const u8, usize, usize, *const i32, usize, *const RepairOptions, *mut H, *mut c_char, usize) -> Status)
}

pub type TrainerNew = unsafe extern "C" fn(
    H,
    *const *const c_char,
    usize,
    *const i32,
    usize,
    *const LayoutNames,
    *const TrainOptions,
    *mut H,
    *mut c_char,
    usize,
) -> Status;
pub type AddClip = unsafe extern "C" fn(
    H,
    *const f32,
    usize,
    *const u8,
    usize,
    usize,
    f64,
    *mut c_char,
    usize,
) -> Status;
pub type Run = unsafe extern "C" fn(H, Progress, *mut c_void, *mut H, *mut c_char, usize) -> Status;

pub fn trainer_new_fn() -> TrainerNew {
    f!(mab_trainer_new: fn(H, *const *const c_char, usize, *const i32, usize, *const LayoutNames, *const TrainOptions, *mut H, *mut c_char, usize) -> Status)
}
pub fn add_clip_fn() -> AddClip {
    f!(mab_trainer_add_clip: fn(H, *const f32, usize, *const u8, usize, usize, f64, *mut c_char, usize) -> Status)
}
pub fn run_fn() -> Run {
    f!(mab_trainer_run: fn(H, Progress, *mut c_void, *mut H, *mut c_char, usize) -> Status)
}
