//! The fill methods the commands offer, by name: the classical ones of mab-motion (also as
//! `NAME+bones`) and the MAB network (a model file, or the model embedded in the binary; also
//! as `mab-raw`), parsed into `mab_core::fill::Filler`; and the models already loaded.

pub use mab_core::fill::Filler;
use mab_core::fill::BONES;
use mab_model::infer::LoadedModel;
use mab_model::methods::{self, Kind};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::SystemTime;

/// Models already loaded, so that `mab batch` reads each once for all its jobs. A model file
/// is read again when its size or modification time changes (a model retrained during a run).
#[derive(Default)]
pub struct Models {
    loaded: HashMap<Option<PathBuf>, Loaded>,
}

/// A loaded model and, for a file, the size and modification time it was read at.
struct Loaded {
    stamp: Option<(u64, SystemTime)>,
    model: Arc<LoadedModel>,
}

impl Models {
    /// The model file at `path`, or the embedded default model for `None`.
    pub fn get(&mut self, path: Option<&Path>) -> Result<Arc<LoadedModel>, String> {
        let stamp = match path {
            Some(p) => {
                let meta = std::fs::metadata(p).map_err(|e| format!("{}: {e}", p.display()))?;
                Some((meta.len(), meta.modified().map_err(|e| e.to_string())?))
            }
            None => None,
        };
        let key = path.map(Path::to_path_buf);
        if let Some(hit) = self.loaded.get(&key) {
            if hit.stamp == stamp {
                return Ok(hit.model.clone());
            }
        }
        let model = Arc::new(load_model(path)?);
        self.loaded.insert(
            key,
            Loaded {
                stamp,
                model: model.clone(),
            },
        );
        Ok(model)
    }
}

fn load_model(path: Option<&Path>) -> Result<LoadedModel, String> {
    match path {
        Some(path) => LoadedModel::load(path).map_err(|e| e.to_string()),
        None => {
            let bytes = mab_model::default_model_bytes().ok_or(
                "this build has no embedded default model (it embeds \
                 native/mab-model/weights/default.safetensors when that file exists at \
                 build time); pass --model FILE",
            )?;
            LoadedModel::from_bytes(bytes).map_err(|e| format!("the embedded default model: {e}"))
        }
    }
}

/// `name` is a method of `mab_model::methods` (a classical one optionally with `+bones`), or
/// mab-raw; `model` is a model file for mab (default: the embedded one).
pub fn parse(name: &str, model: Option<&Path>) -> Result<Filler, String> {
    parse_with(name, model, &mut Models::default())
}

/// `parse`, taking the network's model from `models` (loading it there if it is not yet).
pub fn parse_with(name: &str, model: Option<&Path>, models: &mut Models) -> Result<Filler, String> {
    // mab-raw is the network without what `mab` adds to it: a variant for comparisons.
    let (base, keep_bones) = match name.strip_suffix(BONES) {
        Some(base) => (base, true),
        None => (name, false),
    };
    let info = match base {
        "mab-raw" if !keep_bones => methods::by_name("mab"),
        _ => methods::by_name(base),
    };
    let unknown = || {
        format!(
            "unknown fill method {name:?}: {} (the classical ones also as NAME{BONES}), or mab-raw",
            methods::names_list()
        )
    };
    match info.map(|i| i.kind) {
        Some(Kind::Classical(method)) => {
            if model.is_some() {
                return Err("--model only applies to --method mab".into());
            }
            Ok(Filler::classical(method, keep_bones))
        }
        Some(Kind::Network) if !keep_bones => Ok(Filler::Mab {
            model: models.get(model)?,
            raw: base == "mab-raw",
        }),
        _ => Err(unknown()),
    }
}
