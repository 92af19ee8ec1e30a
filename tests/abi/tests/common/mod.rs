//! What the ABI suites (`hostile.rs`, `loader.rs`, `rig.rs`, `overfit.rs`) need to call
//! `libmab.so` as a C caller would: the header's statuses and structs mirrored in Rust, the
//! library found and loaded with libloading, its functions looked up by C signature, the long
//! calls held as values, message buffers, takes read through the ABI, the shared data and the
//! tiny seeded model the suites exercise the network with.
//!
//! Each test crate uses part of it.
#![allow(dead_code)]

use libloading::Library;
use std::ffi::{c_char, c_void, CStr, CString};
use std::path::{Path, PathBuf};
use std::ptr::{null, null_mut};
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
            name: null(),
            label: null(),
            description: null(),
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
// Motions and skeletons, read through the ABI

pub struct Skel(pub H);

impl Drop for Skel {
    fn drop(&mut self) {
        let free = f!(mab_skeleton_free: fn(H));
        unsafe { free(self.0) };
    }
}

pub struct Motion(pub H);

impl Drop for Motion {
    fn drop(&mut self) {
        unsafe { f!(mab_motion_free: fn(H))(self.0) };
    }
}

pub fn read_motion(path: &Path) -> Motion {
    let read =
        f!(mab_motion_read: fn(*const c_char, *const c_char, *mut H, *mut c_char, usize) -> Status);
    let p = cpath(path);
    let mut h: H = null_mut();
    let mut e = Err::new();
    let s = unsafe { read(p.as_ptr(), null(), &mut h, e.p(), e.len()) };
    assert_ok(s, &e);
    Motion(h)
}

pub fn motion_info(m: &Motion) -> MotionInfo {
    let get = f!(mab_motion_get_info: fn(H, *mut MotionInfo, *mut c_char, usize) -> Status);
    let mut info = MotionInfo::default();
    assert_eq!(unsafe { get(m.0, &mut info, null_mut(), 0) }, OK);
    info
}

pub fn motion_skeleton(m: &Motion) -> Skel {
    let sk = f!(mab_motion_skeleton: fn(H, *mut H, *mut c_char, usize) -> Status);
    let mut h: H = null_mut();
    assert_eq!(unsafe { sk(m.0, &mut h, null_mut(), 0) }, OK);
    Skel(h)
}

pub fn pose_arrays(m: &Motion, info: &MotionInfo) -> (Vec<f32>, Vec<f32>) {
    let arrays = f!(mab_motion_pose_arrays: fn(H, *mut f32, usize, *mut f32, usize, *mut c_char, usize) -> Status);
    let mut r = vec![0f32; info.frames * info.joints * 4];
    let mut t = vec![0f32; info.frames * 3];
    let mut e = Err::new();
    let s = unsafe {
        arrays(
            m.0,
            r.as_mut_ptr(),
            r.len(),
            t.as_mut_ptr(),
            t.len(),
            e.p(),
            e.len(),
        )
    };
    assert_ok(s, &e);
    (r, t)
}

/// The options an `*_options_default` export gives.
pub fn defaults<T: Default>(export: &str) -> T {
    let d: unsafe extern "C" fn(*mut T) -> Status = sym(&format!("{export}\0"));
    let mut o = T::default();
    assert_eq!(unsafe { d(&mut o) }, OK, "{export}");
    o
}

/// A take read through the ABI: its skeleton and info and `mab_repair`'s pose arrays.
pub struct AbiTake {
    pub skel: Skel,
    pub info: MotionInfo,
    pub rotations: Vec<f32>,
    pub translations: Vec<f32>,
}

pub fn abi_take(path: &Path) -> AbiTake {
    let motion = read_motion(path);
    let info = motion_info(&motion);
    let (rotations, translations) = pose_arrays(&motion, &info);
    AbiTake {
        skel: motion_skeleton(&motion),
        info,
        rotations,
        translations,
    }
}

impl AbiTake {
    /// Only its first `frames` frames.
    pub fn first(mut self, frames: usize) -> AbiTake {
        assert!(self.info.frames >= frames);
        self.info.frames = frames;
        self.rotations.truncate(frames * self.info.joints * 4);
        self.translations.truncate(frames * 3);
        self
    }
}

// ---------------------------------------------------------------------------------------------
// Functions held by value

pub type Run = unsafe extern "C" fn(H, Progress, *mut c_void, *mut H, *mut c_char, usize) -> Status;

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
    /// Calls the library with these arguments, its message into `err` (`err_len` bytes).
    ///
    /// # Safety
    /// Each pointer is valid for its length, unless the library is meant to refuse it.
    unsafe fn call(&self, err: *mut c_char, err_len: usize) -> Status;

    /// The same call with the parameter the header names `param` NULL (a number stays what it
    /// is; "" changes nothing; a name the export lacks panics).
    fn without(self, param: &str) -> Self;

    /// Calls the library with these arguments, its message into `e`.
    ///
    /// # Safety
    /// As [`AbiCall::call`].
    unsafe fn run(&self, e: &mut Err) -> Status {
        self.call(e.p(), e.len())
    }
}

/// A parameter of a held call: pointers have a NULL, numbers stay what they are.
pub trait Param: Copy {
    fn nulled(self) -> Self {
        self
    }
}

impl Param for usize {}
impl Param for f64 {}
impl<T> Param for *const T {
    fn nulled(self) -> Self {
        null()
    }
}
impl<T> Param for *mut T {
    fn nulled(self) -> Self {
        null_mut()
    }
}
impl Param for Progress {
    fn nulled(self) -> Self {
        None
    }
}

/// Declares each held call once: a struct whose fields are the export's parameters in the
/// header's order and under its names (the message buffer left out), and its [`AbiCall`].
macro_rules! abi_calls {
    ($($(#[$doc:meta])* $call:ident = $export:ident { $($field:ident: $ty:ty),* $(,)? })*) => {$(
        $(#[$doc])*
        #[derive(Clone, Copy)]
        pub struct $call {
            $(pub $field: $ty,)*
        }

        impl AbiCall for $call {
            unsafe fn call(&self, err: *mut c_char, err_len: usize) -> Status {
                let f: unsafe extern "C" fn($($ty,)* *mut c_char, usize) -> Status =
                    sym(concat!(stringify!($export), "\0"));
                f($(self.$field,)* err, err_len)
            }

            fn without(mut self, param: &str) -> Self {
                let mut found = param.is_empty();
                $(if param == stringify!($field) {
                    self.$field = Param::nulled(self.$field);
                    found = true;
                })*
                assert!(found, "{} has no parameter {param}", stringify!($export));
                self
            }
        }
    )*};
}

// A pointer and its length on one line, as the header pairs them.
abi_calls! {
    /// The arguments of one `mab_fill`.
    FillCall = mab_fill {
        model: H,
        positions: *const f32, positions_len: usize,
        mask: *const u8, mask_len: usize,
        frames: usize, points: usize,
        parents: *const i32, parents_len: usize,
        options: *const FillOptions,
        out_positions: *mut f32, out_positions_len: usize,
        out_filled: *mut u8, out_filled_len: usize,
        out_confidence: *mut f32, out_confidence_len: usize,
    }

    /// The arguments of one `mab_repair`.
    RepairCall = mab_repair {
        model: H, skeleton: H,
        rotations: *const f32, rotations_len: usize,
        translations: *const f32, translations_len: usize,
        mask: *const u8, mask_len: usize,
        frames: usize,
        joint_map: *const i32, joint_map_len: usize,
        options: *const RepairOptions,
        out: *mut H,
    }

    /// The arguments of one `mab_skeleton_new`.
    SkeletonCall = mab_skeleton_new {
        names: *const *const c_char, joints: usize,
        parents: *const i32, parents_len: usize,
        offsets: *const f32, offsets_len: usize,
        rest_orientations: *const f32, rest_orientations_len: usize,
        ends: *const f32, ends_len: usize,
        out: *mut H,
    }

    /// The arguments of one `mab_detect`.
    DetectCall = mab_detect {
        positions: *const f32, positions_len: usize,
        mask: *const u8, mask_len: usize,
        frames: usize, points: usize,
        parents: *const i32, parents_len: usize,
        fps: f64,
        options: *const DetectOptions,
        out: *mut H,
    }

    /// The arguments of one `mab_skeleton_positions`.
    PositionsCall = mab_skeleton_positions {
        skeleton: H,
        rotations: *const f32, rotations_len: usize,
        translations: *const f32, translations_len: usize,
        frames: usize,
        out_positions: *mut f32, out_positions_len: usize,
    }

    /// The arguments of one `mab_detect_poses`.
    DetectPosesCall = mab_detect_poses {
        skeleton: H,
        rotations: *const f32, rotations_len: usize,
        translations: *const f32, translations_len: usize,
        keyed: *const u8, keyed_len: usize,
        frames: usize, fps: f64,
        options: *const DetectOptions,
        out: *mut H,
    }

    /// The arguments of one `mab_trainer_new`.
    TrainerCall = mab_trainer_new {
        model: H,
        joint_names: *const *const c_char, joints: usize,
        parents: *const i32, parents_len: usize,
        layout: *const LayoutNames,
        options: *const TrainOptions,
        out: *mut H,
    }

    /// The arguments of one `mab_trainer_run`.
    RunCall = mab_trainer_run { trainer: H, progress: Progress, user: *mut c_void, out: *mut H }

    /// The arguments of one `mab_trainer_add_clip`.
    AddClipCall = mab_trainer_add_clip {
        trainer: H,
        positions: *const f32, positions_len: usize,
        mask: *const u8, mask_len: usize,
        frames: usize, fps: f64,
    }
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

/// `(ptr, len)` of an optional slice: NULL and 0 for none.
pub fn opt<T>(s: Option<&[T]>) -> (*const T, usize) {
    s.map_or((null(), 0), |s| (s.as_ptr(), s.len()))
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
            parents: null(),
            parents_len: 0,
            options,
            out_positions: out.as_mut_ptr(),
            out_positions_len: out.len(),
            out_filled: filled.as_mut_ptr(),
            out_filled_len: filled.len(),
            out_confidence: null_mut(),
            out_confidence_len: 0,
        }
    }

    /// The same call, asking for the confidence too.
    pub fn with_confidence(self, confidence: &mut [f32]) -> FillCall {
        FillCall {
            out_confidence: confidence.as_mut_ptr(),
            out_confidence_len: confidence.len(),
            ..self
        }
    }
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
        out: *mut H,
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
            joint_map: null(),
            joint_map_len: 0,
            options: null(),
            out,
        }
    }
}

impl TrainerCall {
    /// A trainer on `model`'s own joint set.
    pub fn new(model: H, options: &TrainOptions, out: *mut H) -> TrainerCall {
        TrainerCall {
            model,
            joint_names: null(),
            joints: 0,
            parents: null(),
            parents_len: 0,
            layout: null(),
            options,
            out,
        }
    }
}

impl AddClipCall {
    /// `positions` `(frames, joints, 3)` with its valid frames and joints, at 120 fps.
    pub fn new(trainer: H, positions: &[f32], valid: &[u8], frames: usize) -> AddClipCall {
        AddClipCall {
            trainer,
            positions: positions.as_ptr(),
            positions_len: positions.len(),
            mask: valid.as_ptr(),
            mask_len: valid.len(),
            frames,
            fps: 120.0,
        }
    }
}

impl RunCall {
    /// A run of `trainer` telling `progress` each step (with `user`), its model into `out`.
    pub fn new(trainer: H, progress: Progress, user: *mut c_void, out: *mut H) -> RunCall {
        RunCall {
            trainer,
            progress,
            user,
            out,
        }
    }
}

impl SkeletonCall {
    /// Joints named `names` with their parents and offsets: no rest rotations, no ends.
    pub fn new(names: &[*const c_char], parents: &[i32], offsets: &[f32], out: *mut H) -> Self {
        SkeletonCall {
            names: names.as_ptr(),
            joints: names.len(),
            parents: parents.as_ptr(),
            parents_len: parents.len(),
            offsets: offsets.as_ptr(),
            offsets_len: offsets.len(),
            rest_orientations: null(),
            rest_orientations_len: 0,
            ends: null(),
            ends_len: 0,
            out,
        }
    }
}

impl DetectCall {
    /// `positions` `(frames, 31, 3)` (CMU's joints, whose parents the library knows), all
    /// observed, at 120 fps.
    pub fn new(positions: &[f32], frames: usize, options: &DetectOptions, out: *mut H) -> Self {
        DetectCall {
            positions: positions.as_ptr(),
            positions_len: positions.len(),
            mask: null(),
            mask_len: 0,
            frames,
            points: 31,
            parents: null(),
            parents_len: 0,
            fps: 120.0,
            options,
            out,
        }
    }
}

impl PositionsCall {
    /// The points of `skeleton` posed by `rotations` and `translations` over `frames`, into
    /// `out`.
    pub fn new(
        skeleton: H,
        rotations: &[f32],
        translations: &[f32],
        frames: usize,
        out: &mut [f32],
    ) -> Self {
        PositionsCall {
            skeleton,
            rotations: rotations.as_ptr(),
            rotations_len: rotations.len(),
            translations: translations.as_ptr(),
            translations_len: translations.len(),
            frames,
            out_positions: out.as_mut_ptr(),
            out_positions_len: out.len(),
        }
    }
}

impl DetectPosesCall {
    /// Detection on `skeleton` posed by `rotations` and `translations` over `frames`, every
    /// key present (`keyed` NULL), the default options.
    pub fn new(
        skeleton: H,
        rotations: &[f32],
        translations: &[f32],
        frames: usize,
        fps: f64,
        out: *mut H,
    ) -> Self {
        DetectPosesCall {
            skeleton,
            rotations: rotations.as_ptr(),
            rotations_len: rotations.len(),
            translations: translations.as_ptr(),
            translations_len: translations.len(),
            keyed: null(),
            keyed_len: 0,
            frames,
            fps,
            options: null(),
            out,
        }
    }
}

/// The ranges of a `mab_ranges` handle, in order.
pub fn ranges_of(h: H) -> Vec<Range> {
    let count = f!(mab_ranges_count: fn(H, *mut usize, *mut c_char, usize) -> Status);
    let get = f!(mab_ranges_get: fn(H, usize, *mut Range, *mut c_char, usize) -> Status);
    let mut e = Err::new();
    let mut n = 0usize;
    assert_ok(unsafe { count(h, &mut n, e.p(), e.len()) }, &e);
    (0..n)
        .map(|i| {
            let mut r = Range::default();
            assert_ok(unsafe { get(h, i, &mut r, e.p(), e.len()) }, &e);
            r
        })
        .collect()
}

/// A three-joint leg (hips, thigh, shin): the skeleton both suites build from arrays.
pub struct Leg {
    pub names: [CString; 3],
    pub parents: [i32; 3],
    pub offsets: [f32; 9],
    pub ends: [f32; 9],
}

impl Leg {
    pub fn new() -> Leg {
        Leg {
            names: [c("hips"), c("thigh"), c("shin")],
            parents: [-1, 0, 1],
            offsets: [0.0, 1.0, 0.0, 0.1, 0.0, 0.0, 0.0, -0.4, 0.0],
            ends: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.4, 0.0],
        }
    }

    /// The names as the C array `mab_skeleton_new` takes.
    pub fn name_ptrs(&self) -> Vec<*const c_char> {
        self.names.iter().map(|n| n.as_ptr()).collect()
    }
}

/// The layout names of a joint set: root, left and right shoulder, head, left and right foot.
pub fn layout_names(names: &[CString; 6]) -> LayoutNames {
    let [root, left_shoulder, right_shoulder, head, left_foot, right_foot] =
        names.each_ref().map(|n| n.as_ptr());
    LayoutNames {
        root,
        left_shoulder,
        right_shoulder,
        head,
        left_foot,
        right_foot,
    }
}

/// The largest absolute difference between `a` and `b`, entry by entry.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

/// A text by the string convention: the length asked for first (`get` with a NULL buffer),
/// then read into a buffer of that length and its NUL.
pub fn string_by_length(get: impl Fn(*mut c_char, usize, *mut usize) -> Status) -> String {
    let mut len = 0usize;
    assert_eq!(get(null_mut(), 0, &mut len), OK, "length query");
    let mut buf = vec![0 as c_char; len + 1];
    assert_eq!(get(buf.as_mut_ptr(), buf.len(), null_mut()), OK);
    unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_string_lossy()
        .into_owned()
}

/// The bit patterns of `v`, for comparisons that must be exact (NaN included).
pub fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}
