//! Filling positions: the classical fillers of mab-motion and the network, with the maximum
//! gap, the edge policy and an optional confidence per sample.

use crate::model::mab_model;
use crate::{
    guard, input, mab_status, optional_handle, optional_input, options_or_default, positive_fps,
    product, put_default, some_frames_and_points, Fail, Out, Res, Value,
};
use ::mab_core::fill::Filler;
use ::mab_model::methods::{self, Kind};
use ::mab_motion::fill::{FillOptions, Filled, Method};
use ::mab_motion::repair::{open_gaps, EdgePolicy};
use ::mab_motion::{Mask, Positions};
use std::ffi::c_char;

/// Fill methods (values of `mab_fill_options.method`). The list, with names and descriptions
/// for a menu, is also at run time: `mab_method_count`, `mab_method_at`. Both come from one
/// registry (mab-model's `methods`), and a test holds these constants to it.
#[repr(u32)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
#[allow(dead_code)] // the header's constants; calls read the value through the registry
pub enum mab_method {
    /// Cubic spline per coordinate track.
    Spline = 0,
    /// Linear interpolation per track.
    Linear = 1,
    /// Low-rank reconstruction from the other points (Gløersen & Federolf 2016).
    Pca = 2,
    /// The MAB network, its fill then projected onto the bone lengths that the take's
    /// observed frames measure (as `mab fill --method mab`); needs a model.
    Mab = 3,
    /// The spline and the PCA fill mixed with weights measured on the take itself.
    Blend = 4,
}

/// What happens to a gap that touches the first or last frame (`mab_fill_options.edge`).
#[repr(u32)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum mab_edge {
    /// The method's own rule: the classical fillers hold the nearest observed value, the
    /// network fills from the frames it has.
    Fill = 0,
    /// Left unfilled and unmarked, like a gap longer than `max_gap`.
    Leave = 1,
}

/// The classical methods' confidence is `exp(-spread / MAB_CONFIDENCE_SCALE_M)`: a spread of
/// 2 cm gives 1/e. Not calibrated against real error.
pub const MAB_CONFIDENCE_SCALE_M: f64 = 0.02;

/// `MAB_METHOD_MAB`'s confidence is `exp(-spread / MAB_NETWORK_CONFIDENCE_SCALE_M)`, the
/// spread that of its dropout passes. Calibrated on the shipped model and the 16 validation
/// clips under protocols A and B (docs/abi_notes.md, mab-model's `examples/confidence.rs`): a confidence
/// `c` means a chance of about `c` that the filled point is within 2 cm of the truth (each
/// tenth of the filled entries, by spread, within 4 points of it). A fine-tuned model may
/// need another scale.
pub const MAB_NETWORK_CONFIDENCE_SCALE_M: f64 = 0.003;

/// Dropout pass `i` of the confidence draws its masks from the generator seeded with
/// `CONFIDENCE_SEED + i`: fixed, so the confidence of a call never varies.
const CONFIDENCE_SEED: u64 = 0x6d61_6263_6f6e_6669;

/// Options of `mab_fill` and `mab_repair`; get the defaults from `mab_fill_options_default`
/// and change what you need.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct mab_fill_options {
    /// A `mab_method` value. Default `MAB_METHOD_SPLINE`.
    pub method: u32,
    /// A `mab_edge` value. Default `MAB_EDGE_FILL`.
    pub edge: u32,
    /// Gaps longer than this many frames stay unfilled and unmarked; 0 = no limit (default).
    pub max_gap: usize,
    /// Dropout passes of the network behind the confidence output with `MAB_METHOD_MAB` (at
    /// least 2; default 8; only when the confidence is asked for; each repeats only the
    /// network's decoder, so 8 cost about 0.3–0.5 of a plain fill more).
    /// The classical methods ignore it: they always compare their three fills.
    pub confidence_passes: u32,
    /// Frames per second of the data (the network resamples to its own rate). Default 120.
    pub fps: f64,
}

impl Default for mab_fill_options {
    fn default() -> Self {
        mab_fill_options {
            method: mab_method::Spline as u32,
            edge: mab_edge::Fill as u32,
            max_gap: 0,
            confidence_passes: 8,
            fps: 120.0,
        }
    }
}

/// The options' checked form.
pub(crate) struct Settings {
    pub method: Kind,
    pub edge: EdgePolicy,
    pub max_gap: usize,
    pub passes: usize,
    pub fps: f64,
}

pub(crate) fn settings(o: &mab_fill_options) -> Res<Settings> {
    let method = methods::by_abi(o.method).map(|m| m.kind).ok_or_else(|| {
        let mut by_value: Vec<_> = methods::METHODS.iter().collect();
        by_value.sort_by_key(|m| m.abi);
        let known: Vec<String> = by_value
            .iter()
            .map(|m| format!("{} {}", m.abi, m.name))
            .collect();
        Fail::new(
            mab_status::InvalidValue,
            format!("unknown fill method {} ({})", o.method, known.join(", ")),
        )
    })?;
    let edge = match [mab_edge::Fill, mab_edge::Leave]
        .into_iter()
        .find(|e| *e as u32 == o.edge)
    {
        Some(mab_edge::Fill) => EdgePolicy::Fill,
        Some(mab_edge::Leave) => EdgePolicy::Leave,
        None => {
            return Err(Fail::new(
                mab_status::InvalidValue,
                format!("unknown edge policy {} (0 fill, 1 leave)", o.edge),
            ))
        }
    };
    positive_fps(o.fps)?;
    if method == Kind::Network && o.confidence_passes < 2 {
        return Err(Fail::new(
            mab_status::InvalidValue,
            format!(
                "confidence_passes must be at least 2, not {}",
                o.confidence_passes
            ),
        ));
    }
    Ok(Settings {
        method,
        edge,
        max_gap: o.max_gap,
        passes: o.confidence_passes as usize,
        fps: o.fps,
    })
}

/// Positions and mask from ABI arrays: mask values must be 0 or 1, observed values finite,
/// something observed. Values under the mask are not read.
pub(crate) fn observed_arrays(
    positions: &[f32],
    mask: &[u8],
    frames: usize,
    points: usize,
) -> Res<(Positions, Mask)> {
    let mut p = Positions::zeros(frames, points);
    let mut m = Mask::all_observed(frames, points);
    for f in 0..frames {
        for j in 0..points {
            let k = f * points + j;
            match mask[k] {
                0 => {
                    m.data[k] = false;
                    p.data[3 * k..3 * k + 3].fill(f64::NAN);
                }
                1 => {
                    let v = &positions[3 * k..3 * k + 3];
                    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
                        return Err(Fail::new(
                            mab_status::InvalidValue,
                            format!("observed point {j} in frame {f} holds {x}; mark missing entries 0 in the mask"),
                        ));
                    }
                    for (a, x) in v.iter().enumerate() {
                        p.data[3 * k + a] = *x as f64;
                    }
                }
                v => {
                    return Err(Fail::new(
                        mab_status::InvalidValue,
                        format!("mask of point {j} in frame {f} is {v}; it must be 0 (missing) or 1 (observed)"),
                    ))
                }
            }
        }
    }
    if m.data.iter().all(|o| !o) {
        return Err(Fail::new(
            mab_status::NothingObserved,
            "nothing is observed: the mask is all missing",
        ));
    }
    Ok((p, m))
}

/// The filler of `method`, with `model`'s network for `MAB_METHOD_MAB`.
pub(crate) fn filler(model: Option<&mab_model>, method: Kind) -> Res<Filler> {
    Ok(Filler::of_kind(method, model.map(|m| m.loaded.clone()))?)
}

/// One fill by `method`, with gaps reopened per the settings.
pub(crate) fn fill_once(
    model: Option<&mab_model>,
    s: &Settings,
    method: Kind,
    positions: &Positions,
    mask: &Mask,
    parents: Option<&[Option<usize>]>,
) -> Res<Filled> {
    let opts = FillOptions {
        max_gap: 0,
        parents: parents.map(|p| p.to_vec()),
    };
    let mut filled = filler(model, method)?.fill(positions, mask, &opts, s.fps)?;
    open_gaps(&mut filled, mask, s.max_gap, s.edge);
    Ok(filled)
}

/// The fill of `s.method`, and when asked the spread per sample (metres): for the network the
/// standard deviation of `s.passes` seeded dropout passes
/// ([`::mab_model::infer::fill_with_spread`]), for the classical methods the RMS distance of
/// the spline, linear and pca fills from their mean. The fill is the same either way.
pub(crate) fn fill_with_spread(
    model: Option<&mab_model>,
    s: &Settings,
    positions: &Positions,
    mask: &Mask,
    parents: Option<&[Option<usize>]>,
    want_spread: bool,
) -> Res<(Filled, Option<Vec<f64>>)> {
    if !want_spread {
        return Ok((
            fill_once(model, s, s.method, positions, mask, parents)?,
            None,
        ));
    }
    if let Some(network) = filler(model, s.method)?.model() {
        let (out, spread) = ::mab_model::infer::fill_with_spread(
            network,
            positions,
            mask,
            s.fps,
            &::mab_model::infer::InferOptions::default(),
            s.passes,
            CONFIDENCE_SEED,
        )?;
        let mut filled = methods::network_filled(out, mask);
        open_gaps(&mut filled, mask, s.max_gap, s.edge);
        return Ok((filled, Some(spread)));
    }
    let main = fill_once(model, s, s.method, positions, mask, parents)?;
    let mut others = Vec::new();
    // The classical spread: the three interpolating fills (and the method's own).
    for m in [Method::Spline, Method::Linear, Method::Pca].map(Kind::Classical) {
        if m != s.method {
            others.push(fill_once(model, s, m, positions, mask, parents)?);
        }
    }
    let (frames, points) = (mask.frames, mask.points);
    let mut spread = vec![0.0; frames * points];
    for f in 0..frames {
        for j in 0..points {
            if !main.filled.observed(f, j) {
                continue;
            }
            let all: Vec<glam::DVec3> = std::iter::once(&main)
                .chain(others.iter())
                .map(|x| x.positions.get(f, j))
                .collect();
            let mean = all.iter().copied().sum::<glam::DVec3>() / all.len() as f64;
            let var = all.iter().map(|p| p.distance_squared(mean)).sum::<f64>() / all.len() as f64;
            spread[f * points + j] = var.sqrt();
        }
    }
    Ok((main, Some(spread)))
}

/// An optional `int32_t[points]` parents argument, checked as by [`parents_arg`].
pub(crate) unsafe fn parents_input(
    parents: *const i32,
    parents_len: usize,
    points: usize,
) -> Res<Option<Vec<Option<usize>>>> {
    parents_arg(
        unsafe { optional_input(parents, parents_len, points, "parents") }?,
        points,
    )
}

/// Parent indices as the ABI takes them (-1 for a root, else another point's index).
pub(crate) fn parents_arg(
    parents: Option<&[i32]>,
    points: usize,
) -> Res<Option<Vec<Option<usize>>>> {
    let Some(parents) = parents else {
        return Ok(None);
    };
    let mut out = Vec::with_capacity(points);
    for (i, p) in parents.iter().enumerate() {
        out.push(match *p {
            -1 => None,
            p if p >= 0 && (p as usize) < points && p as usize != i => Some(p as usize),
            p => {
                return Err(Fail::new(
                    mab_status::InvalidValue,
                    format!(
                    "parents[{i}] is {p}; it must be -1 or another point's index below {points}"
                ),
                ))
            }
        });
    }
    Ok(Some(out))
}

/// One fill method, as `mab_method_at` describes it. The strings are the library's, UTF-8,
/// NUL-terminated, valid for the life of the process: never free them.
#[repr(C)]
#[derive(Copy, Clone, Debug)]
pub struct mab_method_info {
    /// Its `mab_method` value (`mab_fill_options.method`).
    pub value: u32,
    /// Its identifier: `"spline"`, `"mab"`, ... (as `mab --method` takes it).
    pub name: *const c_char,
    /// Its name in a menu: `"Spline"`, `"MAB"`, ...
    pub label: *const c_char,
    /// One line on what it does.
    pub description: *const c_char,
    /// 1 when it needs a model (`MAB_STATUS_MODEL_REQUIRED` without one), else 0.
    pub needs_model: u8,
}

/// The registry's strings as C strings, made once.
fn method_strings() -> &'static [[std::ffi::CString; 3]] {
    static STRINGS: std::sync::OnceLock<Vec<[std::ffi::CString; 3]>> = std::sync::OnceLock::new();
    STRINGS.get_or_init(|| {
        let c = |s: &str| std::ffi::CString::new(s).expect("registry strings hold no NUL");
        methods::METHODS
            .iter()
            .map(|m| [c(m.name), c(m.label), c(m.description)])
            .collect()
    })
}

/// How many fill methods this library offers (`mab_method_at` 0 to count − 1, in the order a
/// menu should list them). Thread-safe; never fails.
#[no_mangle]
pub extern "C" fn mab_method_count() -> usize {
    methods::METHODS.len()
}

/// Fill method `index` (0 ≤ index < `mab_method_count()`) into `out`. NULL `out`:
/// `MAB_STATUS_NULL_ARGUMENT`; an index past the end: `MAB_STATUS_INVALID_VALUE`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_method_at(
    index: usize,
    out: *mut mab_method_info,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let out = unsafe { Value::new(out, "out") }?;
        let (m, strings) = methods::METHODS
            .iter()
            .zip(method_strings())
            .nth(index)
            .ok_or_else(|| {
                Fail::new(
                    mab_status::InvalidValue,
                    format!(
                        "method index {index} is past the end ({} methods)",
                        methods::METHODS.len()
                    ),
                )
            })?;
        out.put(mab_method_info {
            value: m.abi,
            name: strings[0].as_ptr(),
            label: strings[1].as_ptr(),
            description: strings[2].as_ptr(),
            needs_model: m.needs_model() as u8,
        });
        Ok(())
    })
}

/// The default options: spline, edge fill, no gap limit, 8 confidence (dropout) passes, 120 fps.
/// NULL `out`: `MAB_STATUS_NULL_ARGUMENT`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_fill_options_default(out: *mut mab_fill_options) -> mab_status {
    unsafe { put_default(out) }
}

/// Fills the missing entries of a position array.
///
/// - `model`: needed for `MAB_METHOD_MAB` (`MAB_STATUS_MODEL_REQUIRED` without), ignored
///   otherwise (may be NULL). With a model, `points` must be the model's joint count.
/// - `positions`: `float[frames][points][3]`, metres, y up; values under the mask are not
///   read (NaN allowed there). `mask`: `uint8_t[frames][points]`, 1 = observed, 0 = missing;
///   any other value is `MAB_STATUS_INVALID_VALUE`.
/// - `parents`: `int32_t[points]` (-1 for a root), used by the classical methods for points
///   missing in every frame (they take their parent's track); NULL = the CMU hierarchy when
///   `points` is 31, otherwise none (such a point is then an error).
/// - `options`: NULL = the defaults of `mab_fill_options_default`.
/// - `out_positions`: `float[frames][points][3]`: observed entries copied bit for bit, filled
///   entries written, gaps left open (longer than `max_gap`, or at an edge under
///   `MAB_EDGE_LEAVE`) NaN. `out_filled`: `uint8_t[frames][points]`, 1 where a value was
///   filled. `out_confidence` (may be NULL): `float[frames][points]`, 1 for observed entries,
///   0 for gaps left open, and for filled entries `exp(-spread / scale)` with
///   `MAB_NETWORK_CONFIDENCE_SCALE_M` (3 mm, calibrated: the chance that the point is within
///   2 cm) for `MAB_METHOD_MAB` and `MAB_CONFIDENCE_SCALE_M` (2 cm, not calibrated) for the
///   classical methods, where the spread (metres) is the RMS distance of several
///   fills of the entry from their mean, `sqrt(mean_i |p_i - mean|^2)`. For the network, the
///   fills are `confidence_passes` passes with its training dropout switched on (Monte Carlo
///   dropout), pass `i` seeded with a fixed seed + `i`, so the confidence is deterministic;
///   `out_positions` stays the plain fill without dropout, the same as when `out_confidence`
///   is NULL. The passes repeat only the network's decoder (8 cost 0.3–0.5 of a plain fill
///   more), and a model without dropout is
///   `MAB_STATUS_INVALID_VALUE`. For the classical methods the fills are the spline, linear
///   and pca fills (whatever `method` is), two extra fills.
///
/// NaN/Inf in an observed entry: `MAB_STATUS_INVALID_VALUE` naming frame and point; a mask with
/// nothing observed: `MAB_STATUS_NOTHING_OBSERVED`; `frames` or `points` 0 or a length that
/// does not match: `MAB_STATUS_BAD_SHAPE`. Outputs are written only on success. Thread-safe:
/// one model may serve many threads at once, and the result does not depend on the thread.
#[no_mangle]
pub unsafe extern "C" fn mab_fill(
    model: *const mab_model,
    positions: *const f32,
    positions_len: usize,
    mask: *const u8,
    mask_len: usize,
    frames: usize,
    points: usize,
    parents: *const i32,
    parents_len: usize,
    options: *const mab_fill_options,
    out_positions: *mut f32,
    out_positions_len: usize,
    out_filled: *mut u8,
    out_filled_len: usize,
    out_confidence: *mut f32,
    out_confidence_len: usize,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        some_frames_and_points(frames, points)?;
        let n3 = product(&[frames, points, 3], "positions")?;
        let n = product(&[frames, points], "mask")?;
        let model = unsafe { optional_handle(model, "model") }?;
        let s = settings(&unsafe { options_or_default(options) }?)?;
        let op = unsafe { Out::new(out_positions, out_positions_len, n3, "out_positions") }?;
        let of = unsafe { Out::new(out_filled, out_filled_len, n, "out_filled") }?;
        let oc = unsafe { Out::optional(out_confidence, out_confidence_len, n, "out_confidence") }?;
        let (p, m) = {
            let positions = unsafe { input(positions, positions_len, n3, "positions") }?;
            let mask = unsafe { input(mask, mask_len, n, "mask") }?;
            observed_arrays(positions, mask, frames, points)?
        };
        let parents = unsafe { parents_input(parents, parents_len, points) }?;
        let (filled, spread) =
            fill_with_spread(model, &s, &p, &m, parents.as_deref(), oc.wanted())?;
        op.write(filled.positions.data.iter().map(|v| *v as f32));
        of.write(filled.filled.data.iter().map(|f| *f as u8));
        if let Some(spread) = spread {
            let scale = if s.method == Kind::Network {
                MAB_NETWORK_CONFIDENCE_SCALE_M
            } else {
                MAB_CONFIDENCE_SCALE_M
            };
            oc.write((0..n).map(|k| {
                if m.data[k] {
                    1.0
                } else if filled.filled.data[k] {
                    (-spread[k] / scale).exp() as f32
                } else {
                    0.0
                }
            }));
        }
        Ok(())
    })
}
