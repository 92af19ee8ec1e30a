//! Fine-tuning: a trainer made from a model and the caller's clips. The work is
//! `mab_core::train::FineTune` (the training loop `mab train` runs too); this module reads
//! the caller's pointers and options, calls its progress function and returns statuses.

use crate::fill::{observed_arrays, parents_arg};
use crate::model::{from_parts, mab_model, note_model_use};
use crate::{
    get, guard, handle, handle_mut, input, mab_status, options_or_default, positive_fps,
    put_default, some_frames, text, texts, Fail, Res, Slot,
};
use ::mab_core::train::{FineTune, FineTuneOptions, LayoutNames};
use std::ffi::{c_char, c_void};

/// Fine-tuning settings; get the defaults from `mab_train_options_default`.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct mab_train_options {
    /// Passes over the clips. Default 1.
    pub epochs: usize,
    /// Windows per step. Default 96 (the paper's).
    pub batch: usize,
    /// Adam's learning rate. Default 1e-4 (a tenth of training from scratch).
    pub learning_rate: f64,
    /// λ of `λ·Loss_p + (1 − λ)·Loss_b`. Default 0.95.
    pub lambda: f64,
    /// Seeds the masks, the window order, dropout and any new layers. Default 0.
    pub seed: u64,
    /// At most this many steps per epoch; 0 = one pass over the epoch's windows (default).
    pub max_steps_per_epoch: usize,
    /// How many training masks each clip cycles through (epoch `e` uses mask `e mod n`);
    /// 0 = the default: 8 with the blend prior (whose fill is computed once per mask), a new
    /// mask every epoch with the others. 1 trains on one fixed mask per clip. (ABI 3.)
    pub mask_variants: usize,
}

impl Default for mab_train_options {
    fn default() -> Self {
        mab_train_options {
            epochs: 1,
            batch: 96,
            learning_rate: 1e-4,
            lambda: 0.95,
            seed: 0,
            max_steps_per_epoch: 0,
            mask_variants: 0,
        }
    }
}

/// The points the preprocessing needs for a new joint set: the root, the two shoulders (the
/// facing frame's x axis runs from left to right), the top of the height chain (the head) and
/// the bottoms of its legs (the ankles). Each a NUL-terminated joint name.
#[repr(C)]
#[derive(Copy, Clone, Debug)]
pub struct mab_layout_names {
    pub root: *const c_char,
    pub left_shoulder: *const c_char,
    pub right_shoulder: *const c_char,
    pub head: *const c_char,
    pub left_foot: *const c_char,
    pub right_foot: *const c_char,
}

/// Called after every training step with the 0-based epoch, the 1-based step within it and
/// the step's loss; return `false` to cancel. Runs on the thread that called
/// `mab_trainer_run`.
pub type mab_progress_fn =
    Option<unsafe extern "C" fn(user: *mut c_void, epoch: usize, step: usize, loss: f64) -> bool>;

/// A fine-tuning run being prepared: the starting weights (a copy), the joints and the clips.
/// Use it from one thread at a time.
pub struct mab_trainer {
    tune: FineTune,
}

/// Counts of a trainer's data.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct mab_trainer_info {
    pub clips: usize,
    pub frames_given: usize,
    /// Frames in runs of fully valid frames at least a window long: what training uses.
    pub frames_used: usize,
    pub joints: usize,
    /// 1 when the joint set differs from the model's (first and last layers made anew).
    pub new_joint_set: u8,
}

/// The default fine-tuning settings.
#[no_mangle]
pub unsafe extern "C" fn mab_train_options_default(out: *mut mab_train_options) -> mab_status {
    unsafe { put_default(out) }
}

/// Makes a trainer that starts from `model`'s weights (copied: `model` is never changed and
/// may be freed once this returns).
///
/// `joint_names` (`joints` NUL-terminated names) and `parents` (`int32_t[joints]`, -1 for the
/// root, parents before children) give the joint set of the clips; both NULL = the model's.
/// For another set than the model's, `layout` names the preprocessing's points (required,
/// `MAB_STATUS_NULL_ARGUMENT` without; a name not in the set: `MAB_STATUS_UNKNOWN_JOINT`);
/// for the model's own set it is ignored. `options` NULL = defaults. On success `*out`
/// receives a trainer the caller frees with `mab_trainer_free`. Thread-safe.
#[no_mangle]
pub unsafe extern "C" fn mab_trainer_new(
    model: *const mab_model,
    joint_names: *const *const c_char,
    joints: usize,
    parents: *const i32,
    parents_len: usize,
    layout: *const mab_layout_names,
    options: *const mab_train_options,
    out: *mut *mut mab_trainer,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let slot = unsafe { Slot::new(out, "out") }?;
        let m = unsafe { handle(model, "model") }?;
        let opts: mab_train_options = unsafe { options_or_default(options) }?;
        check_options(&opts)?;
        note_model_use();
        let (names, parent_list) = if joint_names.is_null() && parents.is_null() {
            (m.file.joints.clone(), m.file.parents.clone())
        } else {
            let names = unsafe { texts(joint_names, joints, "joint_names") }?;
            let p = unsafe { input(parents, parents_len, joints, "parents") }?;
            let p = parents_arg(Some(p), joints)?.unwrap_or_default();
            (names, p)
        };
        let names_of_layout = if !FineTune::needs_layout(&m.file, &names, &parent_list)? {
            None
        } else {
            let l = unsafe { handle(layout, "layout") }?;
            let get = |p: *const c_char, what: &str| -> Res<String> {
                Ok(unsafe { text(p, what) }?.to_string())
            };
            Some(LayoutNames {
                root: get(l.root, "layout.root")?,
                left_shoulder: get(l.left_shoulder, "layout.left_shoulder")?,
                right_shoulder: get(l.right_shoulder, "layout.right_shoulder")?,
                head: get(l.head, "layout.head")?,
                feet: [
                    get(l.left_foot, "layout.left_foot")?,
                    get(l.right_foot, "layout.right_foot")?,
                ],
            })
        };
        let tune = FineTune::new(
            &m.file,
            &m.vars,
            &m.loaded.layout,
            names,
            parent_list,
            names_of_layout.as_ref(),
            FineTuneOptions {
                epochs: opts.epochs,
                batch: opts.batch,
                lr: opts.learning_rate,
                lambda: opts.lambda,
                seed: opts.seed,
                max_steps_per_epoch: (opts.max_steps_per_epoch > 0)
                    .then_some(opts.max_steps_per_epoch),
                mask_variants: (opts.mask_variants > 0).then_some(opts.mask_variants as u64),
            },
        )?;
        slot.put(mab_trainer { tune });
        Ok(())
    })
}

fn check_options(o: &mab_train_options) -> Res<()> {
    let bad = |m: String| Err(Fail::new(mab_status::InvalidValue, m));
    if o.epochs == 0 {
        return bad("epochs must be at least 1".into());
    }
    if o.batch == 0 {
        return bad("batch must be at least 1".into());
    }
    if !(o.learning_rate.is_finite() && o.learning_rate > 0.0) {
        return bad(format!(
            "learning_rate must be positive, not {}",
            o.learning_rate
        ));
    }
    if !(0.0..=1.0).contains(&o.lambda) {
        return bad(format!("lambda must be in [0, 1], not {}", o.lambda));
    }
    Ok(())
}

/// Frees a trainer. NULL is ignored.
#[no_mangle]
pub unsafe extern "C" fn mab_trainer_free(trainer: *mut mab_trainer) {
    unsafe { crate::free_handle(trainer) }
}

/// Adds a clip: `positions` `float[frames][joints][3]` metres at `fps` frames per second
/// (resampled to the model's rate), `mask` `uint8_t[frames][joints]` 1 = valid ground truth.
/// Only runs of frames valid in every joint and at least a window long are used (see
/// `mab_trainer_get_info`). Errors as `mab_fill`. Not thread-safe for one trainer.
#[no_mangle]
pub unsafe extern "C" fn mab_trainer_add_clip(
    trainer: *mut mab_trainer,
    positions: *const f32,
    positions_len: usize,
    mask: *const u8,
    mask_len: usize,
    frames: usize,
    fps: f64,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let t = unsafe { handle_mut(trainer, "trainer") }?;
        let joints = t.tune.joints();
        some_frames(frames)?;
        positive_fps(fps)?;
        let p = unsafe { input(positions, positions_len, [frames, joints, 3], "positions") }?;
        let m = unsafe { input(mask, mask_len, [frames, joints], "mask") }?;
        let (pos, valid) = observed_arrays(p, m, frames, joints)?;
        t.tune.add_clip(&pos, &valid, fps)?;
        Ok(())
    })
}

/// Clips, frames given and used, joints, and whether the joint set is new.
#[no_mangle]
pub unsafe extern "C" fn mab_trainer_get_info(
    trainer: *const mab_trainer,
    out: *mut mab_trainer_info,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    unsafe {
        get(trainer, "trainer", out, err, err_len, |t| {
            let i = t.tune.info();
            Ok(mab_trainer_info {
                clips: i.clips,
                frames_given: i.frames_given,
                frames_used: i.frames_used,
                joints: i.joints,
                new_joint_set: i.new_joint_set as u8,
            })
        })
    }
}

/// Runs the fine-tuning and, on success, puts the trained model in `*out` (a new handle the
/// caller frees with `mab_model_free`; save it with `mab_model_save`). `progress` (may be
/// NULL) is called after every step with `user`; returning `false` stops the run:
/// `MAB_STATUS_CANCELLED`, `*out` untouched, the source model unchanged. The trainer can be
/// run again (it starts over from the source weights each time). No usable clip:
/// `MAB_STATUS_NOTHING_OBSERVED`. Blocks the calling thread; uses the library's thread pool.
#[no_mangle]
pub unsafe extern "C" fn mab_trainer_run(
    trainer: *const mab_trainer,
    progress: mab_progress_fn,
    user: *mut c_void,
    out: *mut *mut mab_model,
    err: *mut c_char,
    err_len: usize,
) -> mab_status {
    guard(err, err_len, || {
        let t = unsafe { handle(trainer, "trainer") }?;
        let slot = unsafe { Slot::new(out, "out") }?;
        let mut callback = |epoch: usize, step: usize, loss: f64| -> bool {
            match progress {
                // SAFETY: the caller's function, called as its documentation says.
                Some(f) => unsafe { f(user, epoch, step, loss) },
                None => true,
            }
        };
        slot.put(from_parts(t.tune.run(&mut callback)?)?);
        Ok(())
    })
}
