//! Fine-tuning: a trainer made from a model and the caller's clips.
//!
//! The trainer works on a copy of the model's weights, so the source model is never changed
//! (a cancelled run leaves nothing behind). Clips come with a validity mask; training needs
//! ground truth for every entry (it masks windows itself, as in training from scratch), so
//! each clip is cut into its runs of fully valid frames and runs shorter than a window are
//! dropped. With another joint set than the model's, the encoder's first and the decoder's
//! last layer are made anew for that set (seeded), every other layer is kept, and the
//! normalisation statistics are computed from the clips with the layout the caller names.

use crate::fill::{observed_arrays, parents_arg};
use crate::model::{from_parts, mab_model, note_model_use};
use crate::{guard, handle, handle_mut, input, mab_status, product, text, Fail, Res, Slot, Value};
use ::mab_model::data::{self, stream_seed, ClipData};
use ::mab_model::modelfile::ModelFile;
use ::mab_model::network::Adam;
use ::mab_model::network::{self, DropoutRng};
use ::mab_model::preprocess::{Layout, Normalisation};
use ::mab_model::train::{calibrate, train_step, LossSpace};
use ::mab_motion::masks::Rng;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use std::ffi::{c_char, c_void};
use std::time::Instant;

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
    file: ModelFile,
    vars: VarMap,
    joints: Vec<String>,
    layout: Layout,
    /// The clips' joint set is not the model's: new first and last layers, new statistics.
    new_set: bool,
    opts: mab_train_options,
    clips: Vec<ClipData>,
    /// Frames given, before cutting out invalid frames and short runs.
    frames_given: usize,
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

fn copy_vars(src: &VarMap) -> Res<Vec<(String, Tensor)>> {
    let data = src
        .data()
        .lock()
        .map_err(|_| Fail::new(mab_status::Internal, "the model's variable map is poisoned"))?;
    let mut out = Vec::with_capacity(data.len());
    for (name, var) in data.iter() {
        // A real copy: the trainer must never write into the source model's storage.
        let t = var
            .as_tensor()
            .copy()
            .map_err(|e| Fail::new(mab_status::Internal, e.to_string()))?;
        out.push((name.clone(), t));
    }
    Ok(out)
}

fn vars_from(
    cfg: &::mab_model::config::Config,
    tensors: &[(String, Tensor)],
    seed: u64,
) -> Res<(VarMap, network::Mab)> {
    let (vm, mab) = network::init_varmap(cfg, seed)?;
    {
        let data = vm
            .data()
            .lock()
            .map_err(|_| Fail::new(mab_status::Internal, "variable map lock poisoned"))?;
        for (name, t) in tensors {
            if let Some(var) = data.get(name) {
                var.set(t)
                    .map_err(|e| Fail::new(mab_status::Internal, format!("{name}: {e}")))?;
            }
        }
    }
    Ok((vm, mab))
}

/// The default fine-tuning settings.
#[no_mangle]
pub unsafe extern "C" fn mab_train_options_default(out: *mut mab_train_options) -> mab_status {
    guard(std::ptr::null_mut(), 0, || {
        unsafe { Value::new(out, "out") }?.put(mab_train_options::default());
        Ok(())
    })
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
        let opts = if options.is_null() {
            mab_train_options::default()
        } else {
            *unsafe { handle(options, "options") }?
        };
        check_options(&opts)?;
        note_model_use();
        let (names, parent_list) = if joint_names.is_null() && parents.is_null() {
            (m.file.joints.clone(), m.file.parents.clone())
        } else {
            let ptrs = unsafe { input(joint_names, joints, joints, "joint_names") }?;
            let mut names = Vec::with_capacity(joints);
            for (i, p) in ptrs.iter().enumerate() {
                names.push(unsafe { text(*p, &format!("joint_names[{i}]")) }?.to_string());
            }
            let p = unsafe { input(parents, parents_len, joints, "parents") }?;
            let p = parents_arg(Some(p), joints)?.unwrap_or_default();
            (names, p)
        };
        if names.is_empty() {
            return Err(Fail::new(
                mab_status::BadShape,
                "a joint set needs at least one joint",
            ));
        }
        let same = names == m.file.joints && parent_list == m.file.parents;
        let layout = if same {
            m.loaded.layout.clone()
        } else {
            let l = unsafe { handle(layout, "layout") }?;
            let get = |p: *const c_char, what: &str| -> Res<String> {
                Ok(unsafe { text(p, what) }?.to_string())
            };
            let root = get(l.root, "layout.root")?;
            let ls = get(l.left_shoulder, "layout.left_shoulder")?;
            let rs = get(l.right_shoulder, "layout.right_shoulder")?;
            let head = get(l.head, "layout.head")?;
            let feet = vec![
                get(l.left_foot, "layout.left_foot")?,
                get(l.right_foot, "layout.right_foot")?,
            ];
            Layout::from_names(&names, &parent_list, &root, [&ls, &rs], &head, &feet)
                .map_err(|e| Fail::new(mab_status::UnknownJoint, e.to_string()))?
        };
        let tensors = copy_vars(&m.vars)?;
        let (vars, file) = if same {
            let (vm, _) = vars_from(&m.file.config, &tensors, opts.seed)?;
            (vm, m.file.clone())
        } else {
            let (old, _) = vars_from(&m.file.config, &tensors, opts.seed)?;
            let (cfg, vm, _) =
                network::reinit_io_layers(&old, &m.file.config, names.len(), opts.seed)?;
            let mut file = ModelFile::new(cfg, names.clone(), parent_list.clone());
            file.training = m.file.training.clone();
            // The source's statistics until a run computes the new set's: the run keeps their
            // prior, on whose inputs the kept layers were trained.
            file.normalisation = m.file.normalisation.clone();
            (vm, file)
        };
        slot.put(mab_trainer {
            file,
            vars,
            joints: names,
            layout,
            new_set: !same,
            opts,
            clips: Vec::new(),
            frames_given: 0,
        });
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
        let joints = t.joints.len();
        if frames == 0 {
            return Err(Fail::new(mab_status::BadShape, "frames must be at least 1"));
        }
        if !(fps.is_finite() && fps > 0.0) {
            return Err(Fail::new(
                mab_status::InvalidValue,
                format!("fps must be positive, not {fps}"),
            ));
        }
        let p = unsafe {
            input(
                positions,
                positions_len,
                product(&[frames, joints, 3], "positions")?,
                "positions",
            )
        }?;
        let m = unsafe { input(mask, mask_len, product(&[frames, joints], "mask")?, "mask") }?;
        let (pos, mk) = observed_arrays(p, m, frames, joints)?;
        let window = t.file.config.window;
        let model_fps = t.file.config.fps as f64;
        let index = t.clips.len();
        let mut f = 0;
        while f < frames {
            if !(0..joints).all(|j| mk.observed(f, j)) {
                f += 1;
                continue;
            }
            let start = f;
            while f < frames && (0..joints).all(|j| mk.observed(f, j)) {
                f += 1;
            }
            let run = data::resample(&pos.slice_frames(start, f), fps, model_fps);
            if run.frames >= window {
                t.clips.push(ClipData {
                    name: format!("clip{index}:{start}-{}", f - 1),
                    positions: run,
                });
            }
        }
        t.frames_given += frames;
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
    guard(err, err_len, || {
        let t = unsafe { handle(trainer, "trainer") }?;
        let o = unsafe { Value::new(out, "out") }?;
        o.put(mab_trainer_info {
            clips: t.clips.len(),
            frames_given: t.frames_given,
            frames_used: t.clips.iter().map(|c| c.positions.frames).sum(),
            joints: t.joints.len(),
            new_joint_set: t.new_set as u8,
        });
        Ok(())
    })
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
        let model = run(t, &mut callback)?;
        slot.put(model);
        Ok(())
    })
}

fn run(t: &mab_trainer, callback: &mut dyn FnMut(usize, usize, f64) -> bool) -> Res<mab_model> {
    if t.clips.is_empty() {
        return Err(Fail::new(
            mab_status::NothingObserved,
            format!(
                "no clip has a run of fully valid frames at least a window ({} frames at {} fps) long",
                t.file.config.window, t.file.config.fps
            ),
        ));
    }
    let started = Instant::now();
    let o = &t.opts;
    let cfg = t.file.config.clone();
    // Fresh copies each run, so a run never starts from a cancelled run's weights.
    let tensors = copy_vars(&t.vars)?;
    let (vm, mab) = vars_from(&cfg, &tensors, o.seed)?;
    let norm = if t.new_set {
        let refs: Vec<&::mab_motion::Positions> = t.clips.iter().map(|c| &c.positions).collect();
        let mut fresh = Normalisation::from_training(&t.layout, &t.joints, &refs)?;
        // The kept layers were trained on this prior's inputs.
        fresh.prior = Normalisation::from_json(&t.file.normalisation)?.prior;
        fresh
    } else {
        Normalisation::from_json(&t.file.normalisation)?
    };
    let mut norm = norm;
    let mut cache = match o.mask_variants {
        0 => data::MaskCache::default(),
        n => data::MaskCache::cycling(n as u64),
    };
    // The loss's units from the first epoch's windows (and, for a new joint set, whose last
    // layer is new, its output scale).
    let first = data::epoch_windows(
        &t.clips, &mut cache, &t.layout, &norm, cfg.window, o.seed, 0,
    )?;
    let scales = calibrate(&first, &t.layout, &mut norm, t.new_set);
    // Epoch 0 trains on these windows.
    let mut first = Some(first);
    let space = LossSpace::new(&t.layout, &norm, scales, &Device::Cpu)?;
    let vars = {
        let data = vm
            .data()
            .lock()
            .map_err(|_| Fail::new(mab_status::Internal, "variable map lock poisoned"))?;
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        names.iter().map(|n| data[*n].clone()).collect()
    };
    let mut adam = Adam::new(vars, o.learning_rate);
    adam.eps = ::mab_model::train::ADAM_EPSILON;
    let mut history = Vec::new();
    for epoch in 0..o.epochs {
        let windows = match first.take().filter(|_| epoch == 0) {
            Some(w) => w,
            None => data::epoch_windows(
                &t.clips, &mut cache, &t.layout, &norm, cfg.window, o.seed, epoch,
            )?,
        };
        if windows.is_empty() {
            return Err(Fail::new(
                mab_status::NothingObserved,
                "no training windows could be cut from the clips",
            ));
        }
        let mut rng = Rng::new(stream_seed(o.seed, 3, epoch as u64));
        let order = data::shuffled(windows.len(), &mut rng);
        let mut steps = order.len().div_ceil(o.batch);
        if o.max_steps_per_epoch > 0 {
            steps = steps.min(o.max_steps_per_epoch);
        }
        let mut dropout = DropoutRng::new(stream_seed(o.seed, 2, epoch as u64));
        let mut sum = 0.0;
        for (s, chunk) in order.chunks(o.batch).take(steps).enumerate() {
            let b = windows.gather(chunk);
            let l = train_step(&mab, &mut adam, &space, &b, o.lambda, Some(&mut dropout))?.total;
            if !l.is_finite() {
                return Err(Fail::new(
                    mab_status::InvalidValue,
                    format!("the training loss became {l} at epoch {}, step {}; try a lower learning rate", epoch + 1, s + 1),
                ));
            }
            sum += l;
            if !callback(epoch, s + 1, l) {
                return Err(Fail::new(
                    mab_status::Cancelled,
                    format!(
                        "cancelled by the progress callback at epoch {}, step {}",
                        epoch + 1,
                        s + 1
                    ),
                ));
            }
        }
        history.push(serde_json::json!({"epoch": epoch + 1, "steps": steps, "train_loss": sum / steps.max(1) as f64}));
    }
    let mut file = t.file.clone();
    file.normalisation = norm.to_json();
    file.training = serde_json::json!({
        "init": "fine-tuned through the C ABI",
        "previous": t.file.training,
        "new_joint_set": t.new_set,
        "clips": t.clips.len(),
        "frames": t.clips.iter().map(|c| c.positions.frames).sum::<usize>(),
        "epochs": o.epochs,
        "batch": o.batch,
        "lr": o.learning_rate,
        "lambda": o.lambda,
        "seed": o.seed,
        "history": history,
        "loss_scales": scales,
        "wall_seconds": started.elapsed().as_secs_f64(),
    });
    from_parts(file, mab, vm)
}
