//! libmab: the C ABI of mab. The generated header `cbindings/mab.h` is its documentation.
//!
//! Conventions that hold for every exported function (the header repeats them where it
//! matters):
//! - Each export runs inside [`guard`]: panics are caught and become
//!   `MAB_STATUS_INTERNAL_PANIC`, never an abort of the host process.
//! - Every fallible function returns a `mab_status` and takes, last, an optional message
//!   buffer `char *err, size_t err_len` (NULL or 0 = no message). On failure the message is
//!   copied there, cut at a UTF-8 boundary to fit and NUL-terminated; on success the buffer is
//!   left untouched.
//! - Outputs are written only on success. Every array is followed by its length in elements.
//!   Output buffers must not overlap input buffers.
//! - Handles are opaque and owned by the caller once returned; each has one `*_free` that
//!   accepts NULL. A handle may be used from several threads at once for reading (every
//!   function that takes it `const`); the trainer is the one handle that is used by one thread
//!   at a time.
//!
//! Besides mab-alloc's one call setting an allocator option, this is the only crate of the
//! workspace with `unsafe`: each block is a pointer the caller handed over, checked for NULL,
//! alignment and length before it is turned into a slice.
#![allow(non_camel_case_types)]
#![allow(clippy::missing_safety_doc)]

mod detect;
mod fill;
mod model;
mod motion;
mod repair;
mod train;

/// libmab's own allocations go to mimalloc, not to the host's malloc: glibc returns the
/// network's large buffers to the system and faults them in again on every call, about a sixth
/// of a fill (bench/speed/README.md, "The allocator"); [`guard`] raises mimalloc's purge delay
/// on the first call. Every handle is freed by its own `*_free`, so no pointer crosses between
/// the two heaps.
#[cfg(not(feature = "system-allocator"))]
#[global_allocator]
static ALLOCATOR: mab_alloc::MiMalloc = mab_alloc::MiMalloc;

use std::ffi::{c_char, CStr};
use std::panic::{self, AssertUnwindSafe};

/// The ABI's version: raised whenever a signature, struct layout or status value changes
/// incompatibly. Adding a function does not raise it by itself.
///
/// Version 2: `mab_detect_options` ends with `spike_min_jump`; `mab_skeleton_map`;
/// `mab_fill`'s confidence under `MAB_METHOD_MAB` comes from dropout passes of the network
/// (`confidence_passes`, default 8) instead of shifted windows.
///
/// Version 3: `mab_train_options` ends with `mask_variants`; fine-tuning's loss is in units of
/// the prior's own error (the progress callback's loss is 1 for the prior alone). Within
/// version 3 (no signature or layout changed): `MAB_METHOD_MAB` ends with the bone-length
/// projection, and its confidence is calibrated (`MAB_NETWORK_CONFIDENCE_SCALE_M`, new);
/// `MAB_METHOD_BLEND` (value 4, new) and the method listing `mab_method_count` /
/// `mab_method_at` with `mab_method_info` (new), from the one registry the command line, the
/// add-on and the farm also read.
pub const MAB_ABI_VERSION: u32 = 3;

/// What a call did. The values are fixed forever; a retired value stays reserved.
#[repr(u32)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum mab_status {
    /// Success.
    Ok = 0,
    /// A required pointer argument was NULL.
    NullArgument = 1,
    /// An array's length does not match the shape it must have, or shapes disagree.
    BadShape = 2,
    /// A value is not acceptable: NaN/Inf in observed entries, an unknown option value, a
    /// string that is not UTF-8, a misaligned buffer.
    InvalidValue = 3,
    /// The mask observes nothing, so there is nothing to fill from.
    NothingObserved = 4,
    /// A joint or bone name (or index) that the skeleton or model does not have.
    UnknownJoint = 5,
    /// A mocap file that does not follow its format (the message names file and line).
    Parse = 6,
    /// A file could not be read or written.
    Io = 7,
    /// A model file or buffer that is not a valid mab model.
    CorruptModel = 8,
    /// This build of the library embeds no default model.
    NoDefaultModel = 9,
    /// A string output did not fit; the message says how many bytes it needs.
    BufferTooSmall = 10,
    /// The caller's progress callback asked to stop.
    Cancelled = 11,
    /// The call came too late to take effect (the thread count after the first model call).
    TooLate = 12,
    /// The call needs a model (method `MAB_METHOD_MAB`) and none was given.
    ModelRequired = 13,
    /// A panic inside the library, caught at the boundary. Please report it.
    InternalPanic = 14,
    /// Any other internal failure (a tensor operation that failed).
    Internal = 15,
}

impl mab_status {
    fn name(self) -> &'static CStr {
        match self {
            mab_status::Ok => c"MAB_STATUS_OK",
            mab_status::NullArgument => c"MAB_STATUS_NULL_ARGUMENT",
            mab_status::BadShape => c"MAB_STATUS_BAD_SHAPE",
            mab_status::InvalidValue => c"MAB_STATUS_INVALID_VALUE",
            mab_status::NothingObserved => c"MAB_STATUS_NOTHING_OBSERVED",
            mab_status::UnknownJoint => c"MAB_STATUS_UNKNOWN_JOINT",
            mab_status::Parse => c"MAB_STATUS_PARSE",
            mab_status::Io => c"MAB_STATUS_IO",
            mab_status::CorruptModel => c"MAB_STATUS_CORRUPT_MODEL",
            mab_status::NoDefaultModel => c"MAB_STATUS_NO_DEFAULT_MODEL",
            mab_status::BufferTooSmall => c"MAB_STATUS_BUFFER_TOO_SMALL",
            mab_status::Cancelled => c"MAB_STATUS_CANCELLED",
            mab_status::TooLate => c"MAB_STATUS_TOO_LATE",
            mab_status::ModelRequired => c"MAB_STATUS_MODEL_REQUIRED",
            mab_status::InternalPanic => c"MAB_STATUS_INTERNAL_PANIC",
            mab_status::Internal => c"MAB_STATUS_INTERNAL",
        }
    }
}

/// A failure on its way to the caller: the status and the message.
#[derive(Debug)]
pub(crate) struct Fail {
    pub status: mab_status,
    pub message: String,
}

impl Fail {
    pub fn new(status: mab_status, message: impl Into<String>) -> Fail {
        Fail {
            status,
            message: message.into(),
        }
    }
}

pub(crate) type Res<T> = Result<T, Fail>;

impl From<::mab_motion::Error> for Fail {
    fn from(e: ::mab_motion::Error) -> Fail {
        use ::mab_motion::Error as E;
        let status = match &e {
            E::Io { .. } => mab_status::Io,
            E::Parse { .. } => mab_status::Parse,
            E::Shape(_) => mab_status::BadShape,
            E::NothingObserved(_) => mab_status::NothingObserved,
            E::Invalid(_) => mab_status::InvalidValue,
        };
        Fail::new(status, e.to_string())
    }
}

impl From<::mab_model::error::Error> for Fail {
    fn from(e: ::mab_model::error::Error) -> Fail {
        use ::mab_model::error::Error as E;
        let status = match &e {
            E::Motion(_) => {
                let message = e.to_string();
                return match e {
                    E::Motion(m) => Fail::from(m),
                    _ => Fail::new(mab_status::Internal, message),
                };
            }
            E::Candle(_) => mab_status::Internal,
            E::Config(_) => mab_status::InvalidValue,
            E::Shape(_) => mab_status::BadShape,
            E::NothingObserved(_) => mab_status::NothingObserved,
            E::Invalid(_) => mab_status::InvalidValue,
            E::ModelFile(_) => mab_status::CorruptModel,
            E::Io { .. } => mab_status::Io,
        };
        Fail::new(status, e.to_string())
    }
}

impl From<::mab_core::Error> for Fail {
    fn from(e: ::mab_core::Error) -> Fail {
        use ::mab_core::Error as E;
        let status = match e {
            E::Motion(m) => return Fail::from(m),
            E::Model(m) => return Fail::from(m),
            E::ModelRequired(_) => mab_status::ModelRequired,
            // Only the built-in rules map nothing: a caller can pass its own map instead.
            E::NothingMapped { .. } => {
                return Fail::new(mab_status::UnknownJoint, format!("{e}; pass a joint map"))
            }
            E::UnknownJoint(_) => mab_status::UnknownJoint,
            E::Shape(_) => mab_status::BadShape,
            E::Invalid(_) => mab_status::InvalidValue,
            E::NothingObserved(_) => mab_status::NothingObserved,
            E::Cancelled(_) => mab_status::Cancelled,
        };
        Fail::new(status, e.to_string())
    }
}

/// Copies `message` into the caller's buffer (if any), cut to fit at a character boundary.
fn write_message(err: *mut c_char, err_len: usize, message: &str) {
    if err.is_null() || err_len == 0 {
        return;
    }
    let mut n = message.len().min(err_len - 1);
    while !message.is_char_boundary(n) {
        n -= 1;
    }
    // SAFETY: the caller promises `err` holds `err_len` bytes; we write `n + 1 <= err_len`.
    unsafe {
        std::ptr::copy_nonoverlapping(message.as_ptr(), err as *mut u8, n);
        *err.add(n) = 0;
    }
}

/// The one shape of every export: runs `body`, turns a failure or a panic into a status and a
/// message in the caller's buffer.
pub(crate) fn guard(
    err: *mut c_char,
    err_len: usize,
    body: impl FnOnce() -> Res<()>,
) -> mab_status {
    #[cfg(not(feature = "system-allocator"))]
    mab_alloc::tune();
    let fail = match panic::catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => return mab_status::Ok,
        Ok(Err(f)) => f,
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Fail::new(
                mab_status::InternalPanic,
                format!("internal error (a panic was caught at the ABI boundary): {what}"),
            )
        }
    };
    write_message(err, err_len, &fail.message);
    fail.status
}

/// `a × b × ...` without overflow, for expected buffer lengths.
pub(crate) fn product(dims: &[usize], what: &str) -> Res<usize> {
    dims.iter()
        .try_fold(1usize, |acc, d| acc.checked_mul(*d))
        .ok_or_else(|| {
            Fail::new(
                mab_status::BadShape,
                format!("{what}: the dimensions {dims:?} overflow"),
            )
        })
}

/// How many elements an array argument must have: a count, or the dimensions of its shape
/// (`[frames, joints, 4]`), multiplied without overflow.
pub(crate) trait Count {
    fn count(self, name: &str) -> Res<usize>;
}

impl Count for usize {
    fn count(self, _: &str) -> Res<usize> {
        Ok(self)
    }
}

impl<const N: usize> Count for [usize; N] {
    fn count(self, name: &str) -> Res<usize> {
        product(&self, name)
    }
}

/// `MAB_STATUS_NULL_ARGUMENT` naming `name` when `p` is NULL.
fn non_null<T>(p: *const T, name: &str) -> Res<()> {
    if p.is_null() {
        return Err(Fail::new(
            mab_status::NullArgument,
            format!("{name} is NULL"),
        ));
    }
    Ok(())
}

/// `MAB_STATUS_INVALID_VALUE` when `p` is not aligned for `T`; `what` is what it points to.
fn aligned<T>(p: *const T, name: &str, what: &str) -> Res<()> {
    if !p.is_aligned() {
        return Err(Fail::new(
            mab_status::InvalidValue,
            format!("{name} is not aligned for its {what}"),
        ));
    }
    Ok(())
}

fn check_pointer<T>(p: *const T, len: usize, expected: usize, name: &str) -> Res<()> {
    non_null(p, name)?;
    aligned(p, name, "element type")?;
    if len != expected {
        return Err(Fail::new(
            mab_status::BadShape,
            format!("{name} has {len} elements; {expected} were expected"),
        ));
    }
    Ok(())
}

/// An input array of exactly `expected` elements.
pub(crate) unsafe fn input<'a, T>(
    p: *const T,
    len: usize,
    expected: impl Count,
    name: &str,
) -> Res<&'a [T]> {
    check_pointer(p, len, expected.count(name)?, name)?;
    // SAFETY: non-NULL, aligned, and the caller promises `len` readable elements.
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

/// An optional input array: NULL gives `None`, otherwise as [`input`]. The expected length is
/// worked out (and can fail) either way.
pub(crate) unsafe fn optional_input<'a, T>(
    p: *const T,
    len: usize,
    expected: impl Count,
    name: &str,
) -> Res<Option<&'a [T]>> {
    let expected = expected.count(name)?;
    if p.is_null() {
        return Ok(None);
    }
    unsafe { input(p, len, expected, name) }.map(Some)
}

/// An output array, checked now and written later by [`Out::write`]. Made by
/// [`Out::optional`] from a NULL pointer it is not wanted, and writing it does nothing.
pub(crate) struct Out<T> {
    p: *mut T,
    len: usize,
}

impl<T: Copy> Out<T> {
    pub unsafe fn new(p: *mut T, len: usize, expected: impl Count, name: &str) -> Res<Out<T>> {
        check_pointer(p as *const T, len, expected.count(name)?, name)?;
        Ok(Out { p, len })
    }

    /// NULL is allowed and means "not wanted"; the expected length is worked out either way.
    pub unsafe fn optional(p: *mut T, len: usize, expected: impl Count, name: &str) -> Res<Out<T>> {
        let expected = expected.count(name)?;
        if p.is_null() {
            return Ok(Out { p, len: 0 });
        }
        unsafe { Out::new(p, len, expected, name) }
    }

    /// Whether the caller asked for this output.
    pub fn wanted(&self) -> bool {
        !self.p.is_null()
    }

    /// Writes `values` (exactly the checked length; anything else is a library bug), or
    /// nothing when the output is not wanted.
    pub fn write(self, values: impl IntoIterator<Item = T>) {
        if !self.wanted() {
            return;
        }
        // SAFETY: checked in `new`; inputs were copied out before any output is written.
        let out = unsafe { std::slice::from_raw_parts_mut(self.p, self.len) };
        let mut n = 0;
        for (slot, v) in out.iter_mut().zip(values) {
            *slot = v;
            n += 1;
        }
        debug_assert_eq!(n, self.len);
    }
}

/// A handle argument.
pub(crate) unsafe fn handle<'a, T>(p: *const T, name: &str) -> Res<&'a T> {
    non_null(p, name)?;
    // SAFETY: a non-NULL handle the library gave out and the caller has not freed.
    Ok(unsafe { &*p })
}

/// An optional handle argument: NULL gives `None`.
pub(crate) unsafe fn optional_handle<'a, T>(p: *const T, name: &str) -> Res<Option<&'a T>> {
    if p.is_null() {
        return Ok(None);
    }
    unsafe { handle(p, name) }.map(Some)
}

/// An options argument (named `options`): NULL gives the defaults, otherwise a copy.
pub(crate) unsafe fn options_or_default<T: Copy + Default>(p: *const T) -> Res<T> {
    Ok(unsafe { optional_handle(p, "options") }?
        .copied()
        .unwrap_or_default())
}

pub(crate) unsafe fn handle_mut<'a, T>(p: *mut T, name: &str) -> Res<&'a mut T> {
    non_null(p, name)?;
    // SAFETY: as `handle`; the caller uses a mutable handle from one thread at a time.
    Ok(unsafe { &mut *p })
}

/// Where a new handle goes; written only on success by [`Slot::put`].
pub(crate) struct Slot<T>(*mut *mut T);

impl<T> Slot<T> {
    pub unsafe fn new(p: *mut *mut T, name: &str) -> Res<Slot<T>> {
        non_null(p, name)?;
        Ok(Slot(p))
    }

    pub fn put(self, value: T) {
        // SAFETY: checked non-NULL; the caller promises room for one pointer.
        unsafe { *self.0 = Box::into_raw(Box::new(value)) };
    }
}

/// Writes a plain value into a non-NULL out-pointer, on success.
pub(crate) struct Value<T>(*mut T);

impl<T> Value<T> {
    pub unsafe fn new(p: *mut T, name: &str) -> Res<Value<T>> {
        non_null(p, name)?;
        aligned(p, name, "type")?;
        Ok(Value(p))
    }

    /// NULL is allowed and means "not wanted".
    pub unsafe fn optional(p: *mut T, name: &str) -> Res<Option<Value<T>>> {
        if p.is_null() {
            return Ok(None);
        }
        unsafe { Value::new(p, name) }.map(Some)
    }

    pub fn put(self, value: T) {
        // SAFETY: checked non-NULL and aligned.
        unsafe { self.0.write(value) };
    }
}

/// The body of every `mab_*_options_default`: the defaults into `*out` (NULL:
/// `MAB_STATUS_NULL_ARGUMENT`); there is no message buffer.
pub(crate) unsafe fn put_default<T: Default>(out: *mut T) -> mab_status {
    guard(std::ptr::null_mut(), 0, || {
        unsafe { Value::new(out, "out") }?.put(T::default());
        Ok(())
    })
}

/// The body of a getter that reads a handle and writes one value: `value(handle)` into
/// `*out`, the handle checked first (named `name`), then `out`.
pub(crate) unsafe fn get<H, T>(
    h: *const H,
    name: &str,
    out: *mut T,
    err: *mut c_char,
    err_len: usize,
    value: impl FnOnce(&H) -> Res<T>,
) -> mab_status {
    guard(err, err_len, || {
        let h = unsafe { handle(h, name) }?;
        let out = unsafe { Value::new(out, "out") }?;
        out.put(value(h)?);
        Ok(())
    })
}

/// Entry `index` of a handle's list; past the end: `status`, the message naming `what` (e.g.
/// "joint 40 does not exist; there are 31").
pub(crate) fn item<'a, T>(
    items: &'a [T],
    index: usize,
    what: &str,
    status: mab_status,
) -> Res<&'a T> {
    items.get(index).ok_or_else(|| {
        Fail::new(
            status,
            format!("{what} {index} does not exist; there are {}", items.len()),
        )
    })
}

/// Drops a handle the library gave out; NULL is ignored, a panic in a destructor is swallowed
/// (a free has no status to report it with).
pub(crate) unsafe fn free_handle<T>(p: *mut T) {
    if !p.is_null() {
        // SAFETY: `p` came from `Box::into_raw` in `Slot::put` and is freed once.
        let _ = panic::catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(p) })));
    }
}

/// A NUL-terminated UTF-8 string argument.
pub(crate) unsafe fn text<'a>(p: *const c_char, name: &str) -> Res<&'a str> {
    non_null(p, name)?;
    // SAFETY: the caller promises a NUL-terminated string.
    unsafe { CStr::from_ptr(p) }.to_str().map_err(|e| {
        Fail::new(
            mab_status::InvalidValue,
            format!("{name} is not UTF-8: {e}"),
        )
    })
}

/// An optional string argument: NULL gives `None`, otherwise as [`text`].
pub(crate) unsafe fn optional_text<'a>(p: *const c_char, name: &str) -> Res<Option<&'a str>> {
    if p.is_null() {
        return Ok(None);
    }
    unsafe { text(p, name) }.map(Some)
}

/// `count` strings (an array of `count` NUL-terminated UTF-8 strings named `name`), copied.
pub(crate) unsafe fn texts(p: *const *const c_char, count: usize, name: &str) -> Res<Vec<String>> {
    let ptrs = unsafe { input(p, count, count, name) }?;
    let mut owned = Vec::with_capacity(count);
    for (i, p) in ptrs.iter().enumerate() {
        owned.push(unsafe { text(*p, &format!("{name}[{i}]")) }?.to_string());
    }
    Ok(owned)
}

/// A `uint8_t[frames][columns]` array of 0 and 1 as a mask (1 = true); `what` names the
/// array and `column` its second axis in errors.
pub(crate) fn zero_one_mask(
    values: &[u8],
    frames: usize,
    columns: usize,
    what: &str,
    column: &str,
) -> Res<::mab_motion::Mask> {
    let mut mask = ::mab_motion::Mask::all_observed(frames, columns);
    for (k, v) in values.iter().enumerate() {
        match v {
            0 => mask.data[k] = false,
            1 => {}
            v => {
                return Err(Fail::new(
                    mab_status::InvalidValue,
                    format!(
                        "{what} of {column} {} in frame {} is {v}; it must be 0 or 1",
                        k % columns,
                        k / columns
                    ),
                ))
            }
        }
    }
    Ok(mask)
}

/// `MAB_STATUS_BAD_SHAPE` unless there is at least one frame.
pub(crate) fn some_frames(frames: usize) -> Res<()> {
    if frames == 0 {
        return Err(Fail::new(mab_status::BadShape, "frames must be at least 1"));
    }
    Ok(())
}

/// `MAB_STATUS_BAD_SHAPE` unless there is at least one frame and one point.
pub(crate) fn some_frames_and_points(frames: usize, points: usize) -> Res<()> {
    if frames == 0 || points == 0 {
        return Err(Fail::new(
            mab_status::BadShape,
            format!("frames ({frames}) and points ({points}) must both be at least 1"),
        ));
    }
    Ok(())
}

/// `MAB_STATUS_INVALID_VALUE` unless `fps` is finite and positive.
pub(crate) fn positive_fps(fps: f64) -> Res<()> {
    if !(fps.is_finite() && fps > 0.0) {
        return Err(Fail::new(
            mab_status::InvalidValue,
            format!("fps must be positive, not {fps}"),
        ));
    }
    Ok(())
}

/// The string-output convention: `buf == NULL && buf_len == 0` asks for the length only;
/// otherwise `value` and a NUL must fit in `buf_len` bytes (`MAB_STATUS_BUFFER_TOO_SMALL` if
/// not, with nothing written). `*out_len` (if not NULL) gets the length without the NUL.
pub(crate) unsafe fn put_string(
    value: &str,
    buf: *mut c_char,
    buf_len: usize,
    out_len: *mut usize,
    name: &str,
) -> Res<()> {
    let out_len = unsafe { Value::optional(out_len, "out_len") }?;
    if buf.is_null() {
        if buf_len != 0 {
            return Err(Fail::new(
                mab_status::NullArgument,
                format!("{name}: buf is NULL but buf_len is {buf_len}"),
            ));
        }
        if out_len.is_none() {
            return Err(Fail::new(
                mab_status::NullArgument,
                format!("{name}: buf and out_len are both NULL"),
            ));
        }
    } else {
        if value.len() + 1 > buf_len {
            return Err(Fail::new(
                mab_status::BufferTooSmall,
                format!(
                    "{name} needs {} bytes (with the NUL); the buffer has {buf_len}",
                    value.len() + 1
                ),
            ));
        }
        // SAFETY: the caller promises `buf_len` bytes; we write `value.len() + 1`.
        unsafe {
            std::ptr::copy_nonoverlapping(value.as_ptr(), buf as *mut u8, value.len());
            *buf.add(value.len()) = 0;
        }
    }
    if let Some(o) = out_len {
        o.put(value.len());
    }
    Ok(())
}

/// The ABI version this library implements (`MAB_ABI_VERSION` when it was built). Compare it
/// with the header's `MAB_ABI_VERSION` before any other call. Thread-safe; never fails.
#[no_mangle]
pub extern "C" fn mab_abi_version() -> u32 {
    MAB_ABI_VERSION
}

static VERSION: &CStr =
    match CStr::from_bytes_with_nul(concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes()) {
        Ok(v) => v,
        Err(_) => c"unknown",
    };

/// The library's version, e.g. "0.1.0": a static NUL-terminated string owned by the library,
/// valid for the life of the process; do not free it. Thread-safe; never fails.
#[no_mangle]
pub extern "C" fn mab_version() -> *const c_char {
    VERSION.as_ptr()
}

/// The name of a status, e.g. "MAB_STATUS_BAD_SHAPE": a static string owned by the library (do
/// not free). An unknown value gives "MAB_STATUS_UNKNOWN". Thread-safe; never fails.
#[no_mangle]
pub extern "C" fn mab_status_name(status: u32) -> *const c_char {
    let all = [
        mab_status::Ok,
        mab_status::NullArgument,
        mab_status::BadShape,
        mab_status::InvalidValue,
        mab_status::NothingObserved,
        mab_status::UnknownJoint,
        mab_status::Parse,
        mab_status::Io,
        mab_status::CorruptModel,
        mab_status::NoDefaultModel,
        mab_status::BufferTooSmall,
        mab_status::Cancelled,
        mab_status::TooLate,
        mab_status::ModelRequired,
        mab_status::InternalPanic,
        mab_status::Internal,
    ];
    all.iter()
        .find(|s| **s as u32 == status)
        .map_or(c"MAB_STATUS_UNKNOWN".as_ptr(), |s| s.name().as_ptr())
}

/// Sets how many threads the model calls use (matrix products and elementwise work).
///
/// Effective only before the first model call (loading a model, filling or training with
/// one): the thread pools read it when they start and cannot be resized afterwards; a later
/// call returns `MAB_STATUS_TOO_LATE` and changes nothing. `threads == 0` is
/// `MAB_STATUS_INVALID_VALUE`. Call it once, from one thread, before other threads use the
/// library. The classical fillers are single-threaded and unaffected.
#[no_mangle]
pub extern "C" fn mab_set_threads(threads: usize, err: *mut c_char, err_len: usize) -> mab_status {
    guard(err, err_len, || model::set_threads(threads))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_are_cut_at_character_boundaries() {
        let mut buf = [0x55 as c_char; 6];
        write_message(buf.as_mut_ptr(), buf.len(), "abcdé!");
        // "abcd" + "é" (2 bytes) does not fit in 5; the cut falls before it.
        let s = unsafe { CStr::from_ptr(buf.as_ptr()) }.to_str().unwrap();
        assert_eq!(s, "abcd");
        write_message(std::ptr::null_mut(), 10, "ignored");
    }

    #[test]
    fn panics_become_a_status() {
        let mut buf = [0 as c_char; 128];
        let s = guard(buf.as_mut_ptr(), buf.len(), || panic!("boom"));
        assert_eq!(s, mab_status::InternalPanic);
        let msg = unsafe { CStr::from_ptr(buf.as_ptr()) }.to_str().unwrap();
        assert!(msg.contains("boom"), "{msg}");
    }

    #[test]
    fn status_names_cover_every_value() {
        for v in 0..16u32 {
            let name = unsafe { CStr::from_ptr(mab_status_name(v)) }
                .to_str()
                .unwrap();
            assert!(
                name.starts_with("MAB_STATUS_") && name != "MAB_STATUS_UNKNOWN",
                "{v}"
            );
        }
        let unknown = unsafe { CStr::from_ptr(mab_status_name(99)) };
        assert_eq!(unknown.to_str().unwrap(), "MAB_STATUS_UNKNOWN");
    }
}
