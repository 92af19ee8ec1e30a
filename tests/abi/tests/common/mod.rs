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

/// Asserts that a call returned OK, showing its message when it did not.
#[track_caller]
pub fn assert_ok(status: Status, e: &Err) {
    assert_eq!(status, OK, "{}", e.text());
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

#[rustfmt::skip]
pub type SkeletonNew = unsafe extern "C" fn(*const *const c_char, usize, *const i32, usize, *const f32, usize, *const f32, usize, *const f32, usize, *mut H, *mut c_char, usize) -> Status;

pub fn skeleton_new() -> SkeletonNew {
    sym("mab_skeleton_new\0")
}

#[rustfmt::skip]
pub type FillFn = unsafe extern "C" fn(H, *const f32, usize, *const u8, usize, usize, usize, *const i32, usize, *const FillOptions, *mut f32, usize, *mut u8, usize, *mut f32, usize, *mut c_char, usize) -> Status;

pub fn fill_fn() -> FillFn {
    sym("mab_fill\0")
}

#[rustfmt::skip]
pub type RepairFn = unsafe extern "C" fn(H, H, *const f32, usize, *const f32, usize, *const u8, usize, usize, *const i32, usize, *const RepairOptions, *mut H, *mut c_char, usize) -> Status;

pub fn repair_fn() -> RepairFn {
    sym("mab_repair\0")
}

#[rustfmt::skip]
pub type TrainerNew = unsafe extern "C" fn(H, *const *const c_char, usize, *const i32, usize, *const LayoutNames, *const TrainOptions, *mut H, *mut c_char, usize) -> Status;
#[rustfmt::skip]
pub type AddClip = unsafe extern "C" fn(H, *const f32, usize, *const u8, usize, usize, f64, *mut c_char, usize) -> Status;
pub type Run = unsafe extern "C" fn(H, Progress, *mut c_void, *mut H, *mut c_char, usize) -> Status;

pub fn trainer_new_fn() -> TrainerNew {
    sym("mab_trainer_new\0")
}
pub fn add_clip_fn() -> AddClip {
    sym("mab_trainer_add_clip\0")
}
pub fn run_fn() -> Run {
    sym("mab_trainer_run\0")
}

// ---------------------------------------------------------------------------------------------
// Calls as values: the arguments of a long call as fields, so that a table of misuse cases
// can spoil one field each and the good call stays written once.

/// One misuse case: its name, how it spoils the good arguments, the status the call must
/// return and a piece of the message it must leave ("" when the status alone is checked).
pub type Case<'a, A> = (&'a str, &'a dyn Fn(&mut A), Status, &'a str);

/// A call held as its arguments, which a case can spoil one by one.
pub trait AbiCall: Copy {
    /// Calls the library with these arguments, its message into `e`.
    ///
    /// # Safety
    /// Each pointer is valid for its length, unless the library is meant to refuse it.
    unsafe fn run(&self, e: &mut Err) -> Status;
}

/// Calls the library with `good` spoiled by each case in turn and checks the status and
/// message, naming the case when either is wrong.
///
/// # Safety
/// As [`AbiCall::run`], for every case.
#[track_caller]
pub unsafe fn check_cases<A: AbiCall>(good: A, cases: &[Case<A>]) {
    let mut e = Err::new();
    for (name, spoil, want, says) in cases {
        let mut args = good;
        spoil(&mut args);
        let got = args.run(&mut e);
        assert_eq!(got, *want, "{name}: status {got} ({})", e.text());
        assert!(
            e.text().contains(says),
            "{name}: the message {:?} does not say {says:?}",
            e.text()
        );
    }
}

/// The arguments of one `mab_fill`.
#[derive(Clone, Copy)]
pub struct FillCall {
    pub model: H,
    pub positions: *const f32,
    pub positions_len: usize,
    pub mask: *const u8,
    pub mask_len: usize,
    pub frames: usize,
    pub points: usize,
    pub parents: *const i32,
    pub parents_len: usize,
    pub options: *const FillOptions,
    pub out: *mut f32,
    pub out_len: usize,
    pub filled: *mut u8,
    pub filled_len: usize,
    pub confidence: *mut f32,
    pub confidence_len: usize,
}

impl FillCall {
    /// `positions` `(frames, points, 3)` with `mask` `(frames, points)` (points from the mask's
    /// length) into `out` and `filled`: no parents, no confidence.
    pub fn new(
        model: H,
        positions: &[f32],
        mask: &[u8],
        frames: usize,
        options: &FillOptions,
        out: &mut [f32],
        filled: &mut [u8],
    ) -> FillCall {
        FillCall {
            model,
            positions: positions.as_ptr(),
            positions_len: positions.len(),
            mask: mask.as_ptr(),
            mask_len: mask.len(),
            frames,
            points: mask.len().checked_div(frames).unwrap_or(0),
            parents: std::ptr::null(),
            parents_len: 0,
            options,
            out: out.as_mut_ptr(),
            out_len: out.len(),
            filled: filled.as_mut_ptr(),
            filled_len: filled.len(),
            confidence: std::ptr::null_mut(),
            confidence_len: 0,
        }
    }

    /// The same call, asking for the confidence too.
    pub fn with_confidence(self, confidence: &mut [f32]) -> FillCall {
        FillCall {
            confidence: confidence.as_mut_ptr(),
            confidence_len: confidence.len(),
            ..self
        }
    }
}

impl AbiCall for FillCall {
    unsafe fn run(&self, e: &mut Err) -> Status {
        fill_fn()(
            self.model,
            self.positions,
            self.positions_len,
            self.mask,
            self.mask_len,
            self.frames,
            self.points,
            self.parents,
            self.parents_len,
            self.options,
            self.out,
            self.out_len,
            self.filled,
            self.filled_len,
            self.confidence,
            self.confidence_len,
            e.p(),
            e.len(),
        )
    }
}

/// The arguments of one `mab_repair`.
#[derive(Clone, Copy)]
pub struct RepairCall {
    pub model: H,
    pub skeleton: H,
    pub rotations: *const f32,
    pub rotations_len: usize,
    pub translations: *const f32,
    pub translations_len: usize,
    pub mask: *const u8,
    pub mask_len: usize,
    pub frames: usize,
    pub joint_map: *const i32,
    pub joint_map_len: usize,
    pub options: *const RepairOptions,
    pub out: *mut H,
}

impl RepairCall {
    /// The pose arrays of `skeleton` over `frames` with the joint mask `mask`: the built-in
    /// joint map, the default options, the result into `out`.
    pub fn new(
        model: H,
        skeleton: H,
        rotations: &[f32],
        translations: &[f32],
        mask: &[u8],
        frames: usize,
        out: &mut H,
    ) -> RepairCall {
        RepairCall {
            model,
            skeleton,
            rotations: rotations.as_ptr(),
            rotations_len: rotations.len(),
            translations: translations.as_ptr(),
            translations_len: translations.len(),
            mask: mask.as_ptr(),
            mask_len: mask.len(),
            frames,
            joint_map: std::ptr::null(),
            joint_map_len: 0,
            options: std::ptr::null(),
            out,
        }
    }
}

impl AbiCall for RepairCall {
    unsafe fn run(&self, e: &mut Err) -> Status {
        repair_fn()(
            self.model,
            self.skeleton,
            self.rotations,
            self.rotations_len,
            self.translations,
            self.translations_len,
            self.mask,
            self.mask_len,
            self.frames,
            self.joint_map,
            self.joint_map_len,
            self.options,
            self.out,
            e.p(),
            e.len(),
        )
    }
}

/// The arguments of one `mab_trainer_new`.
#[derive(Clone, Copy)]
pub struct TrainerCall {
    pub source: H,
    pub joint_names: *const *const c_char,
    pub joints: usize,
    pub parents: *const i32,
    pub parents_len: usize,
    pub layout: *const LayoutNames,
    pub options: *const TrainOptions,
    pub out: *mut H,
}

impl TrainerCall {
    /// A trainer on `source`'s own joint set.
    pub fn new(source: H, options: &TrainOptions, out: &mut H) -> TrainerCall {
        TrainerCall {
            source,
            joint_names: std::ptr::null(),
            joints: 0,
            parents: std::ptr::null(),
            parents_len: 0,
            layout: std::ptr::null(),
            options,
            out,
        }
    }
}

impl AbiCall for TrainerCall {
    unsafe fn run(&self, e: &mut Err) -> Status {
        trainer_new_fn()(
            self.source,
            self.joint_names,
            self.joints,
            self.parents,
            self.parents_len,
            self.layout,
            self.options,
            self.out,
            e.p(),
            e.len(),
        )
    }
}

/// The arguments of one `mab_trainer_add_clip`.
#[derive(Clone, Copy)]
pub struct AddClipCall {
    pub trainer: H,
    pub positions: *const f32,
    pub positions_len: usize,
    pub valid: *const u8,
    pub valid_len: usize,
    pub frames: usize,
    pub fps: f64,
}

impl AddClipCall {
    /// `positions` `(frames, joints, 3)` with its valid frames and joints, at 120 fps.
    pub fn new(trainer: H, positions: &[f32], valid: &[u8], frames: usize) -> AddClipCall {
        AddClipCall {
            trainer,
            positions: positions.as_ptr(),
            positions_len: positions.len(),
            valid: valid.as_ptr(),
            valid_len: valid.len(),
            frames,
            fps: 120.0,
        }
    }
}

impl AbiCall for AddClipCall {
    unsafe fn run(&self, e: &mut Err) -> Status {
        add_clip_fn()(
            self.trainer,
            self.positions,
            self.positions_len,
            self.valid,
            self.valid_len,
            self.frames,
            self.fps,
            e.p(),
            e.len(),
        )
    }
}

/// A text by the string convention: the length asked for first (`get` with a NULL buffer),
/// then read into a buffer of that length and its NUL.
pub fn string_by_length(get: impl Fn(*mut c_char, usize, *mut usize) -> Status) -> String {
    let mut len = 0usize;
    assert_eq!(get(std::ptr::null_mut(), 0, &mut len), OK, "length query");
    let mut buf = vec![0 as c_char; len + 1];
    assert_eq!(get(buf.as_mut_ptr(), buf.len(), std::ptr::null_mut()), OK);
    unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_string_lossy()
        .into_owned()
}

/// The bit patterns of `v`, for comparisons that must be exact (NaN included).
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The arguments of one `mab_skeleton_new`.
#[derive(Clone, Copy)]
pub struct SkeletonCall {
    pub names: *const *const c_char,
    pub joints: usize,
    pub parents: *const i32,
    pub parents_len: usize,
    pub offsets: *const f32,
    pub offsets_len: usize,
    pub rotations: *const f32,
    pub rotations_len: usize,
    pub ends: *const f32,
    pub ends_len: usize,
    pub out: *mut H,
}

impl SkeletonCall {
    /// Joints named `names` with their parents and offsets: no rest rotations, no ends.
    pub fn new(names: &[*const c_char], parents: &[i32], offsets: &[f32], out: &mut H) -> Self {
        SkeletonCall {
            names: names.as_ptr(),
            joints: names.len(),
            parents: parents.as_ptr(),
            parents_len: parents.len(),
            offsets: offsets.as_ptr(),
            offsets_len: offsets.len(),
            rotations: std::ptr::null(),
            rotations_len: 0,
            ends: std::ptr::null(),
            ends_len: 0,
            out,
        }
    }
}

impl AbiCall for SkeletonCall {
    unsafe fn run(&self, e: &mut Err) -> Status {
        skeleton_new()(
            self.names,
            self.joints,
            self.parents,
            self.parents_len,
            self.offsets,
            self.offsets_len,
            self.rotations,
            self.rotations_len,
            self.ends,
            self.ends_len,
            self.out,
            e.p(),
            e.len(),
        )
    }
}

/// The arguments of one `mab_detect`.
#[derive(Clone, Copy)]
pub struct DetectCall {
    pub positions: *const f32,
    pub positions_len: usize,
    pub mask: *const u8,
    pub mask_len: usize,
    pub frames: usize,
    pub points: usize,
    pub parents: *const i32,
    pub parents_len: usize,
    pub fps: f64,
    pub options: *const DetectOptions,
    pub out: *mut H,
}

impl DetectCall {
    /// `positions` `(frames, 31, 3)` (CMU's joints, whose parents the library knows), all
    /// observed, at 120 fps.
    pub fn new(positions: &[f32], frames: usize, options: &DetectOptions, out: &mut H) -> Self {
        DetectCall {
            positions: positions.as_ptr(),
            positions_len: positions.len(),
            mask: std::ptr::null(),
            mask_len: 0,
            frames,
            points: 31,
            parents: std::ptr::null(),
            parents_len: 0,
            fps: 120.0,
            options,
            out,
        }
    }
}

impl AbiCall for DetectCall {
    unsafe fn run(&self, e: &mut Err) -> Status {
        let detect = f!(mab_detect: fn(*const f32, usize, *const u8, usize, usize, usize, *const i32, usize, f64, *const DetectOptions, *mut H, *mut c_char, usize) -> Status);
        detect(
            self.positions,
            self.positions_len,
            self.mask,
            self.mask_len,
            self.frames,
            self.points,
            self.parents,
            self.parents_len,
            self.fps,
            self.options,
            self.out,
            e.p(),
            e.len(),
        )
    }
}
