//! The fill methods, declared once: the `mab` command line (`--method`, `mab methods`), the C
//! ABI (`mab_method` values, `mab_method_count` / `mab_method_at`), the Blender add-on's menu
//! and `batch.py --method` (both read the ABI's list) and the farm (`mab methods --json`) all
//! take their list from [`METHODS`].
//!
//! A classical method is a [`Method`] of mab-motion (its file under `mab_motion::fill`, its
//! variant and dispatch arm) and one line here; a test fails while a `Method` has no line.

use mab_motion::fill::Method;
#[cfg(feature = "network")]
use mab_motion::{
    fill::{FillOptions, Filled},
    repair::{open_gaps, EdgePolicy},
    Mask, Positions,
};

/// How a method fills.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A classical filler of mab-motion.
    Classical(Method),
    /// The MAB network (needs a model), its fill projected onto the take's bone lengths.
    Network,
}

/// One fill method as every front end shows it.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct MethodInfo {
    /// What users type: `--method NAME`, the add-on's identifier.
    pub name: &'static str,
    /// Its name in a menu.
    pub label: &'static str,
    /// One line on what it does.
    pub description: &'static str,
    /// Its `mab_method` value in the C ABI: fixed forever once released.
    pub abi: u32,
    pub kind: Kind,
}

impl MethodInfo {
    pub fn needs_model(&self) -> bool {
        self.kind == Kind::Network
    }
}

/// Every method, in the order menus list them.
pub const METHODS: &[MethodInfo] = &[
    MethodInfo {
        name: "mab",
        label: "MAB",
        description: "The learned filler (a model: the library's default or a model file), \
                      projected onto the take's bone lengths",
        abi: 3,
        kind: Kind::Network,
    },
    MethodInfo {
        name: "blend",
        label: "Blend",
        description: "Spline and PCA mixed with weights measured on the take itself",
        abi: 4,
        kind: Kind::Classical(Method::Blend),
    },
    MethodInfo {
        name: "pca",
        label: "PCA",
        description: "Low-rank reconstruction from the other points (Gløersen & Federolf 2016)",
        abi: 2,
        kind: Kind::Classical(Method::Pca),
    },
    MethodInfo {
        name: "spline",
        label: "Spline",
        description: "Cubic spline through the frames around each gap",
        abi: 0,
        kind: Kind::Classical(Method::Spline),
    },
    MethodInfo {
        name: "linear",
        label: "Linear",
        description: "Straight lines between the frames around each gap",
        abi: 1,
        kind: Kind::Classical(Method::Linear),
    },
];

/// The method called `name`.
pub fn by_name(name: &str) -> Option<&'static MethodInfo> {
    METHODS.iter().find(|m| m.name == name)
}

/// The method whose `mab_method` value is `abi`.
pub fn by_abi(abi: u32) -> Option<&'static MethodInfo> {
    METHODS.iter().find(|m| m.abi == abi)
}

/// The names, for messages: `mab, blend, pca, spline or linear`.
pub fn names_list() -> String {
    let names: Vec<&str> = METHODS.iter().map(|m| m.name).collect();
    match names.split_last() {
        Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
        _ => names.join(""),
    }
}

/// Fills the missing entries of `positions` (captured at `fps`) by `kind`: the one dispatch
/// the command line and the C ABI share. The network needs `model`, runs under `infer` and
/// fills every missing entry; gaps longer than `opts.max_gap` (0 = no limit) are left open
/// (NaN, unmarked) by every method.
#[cfg(feature = "network")]
pub fn fill(
    kind: Kind,
    model: Option<&crate::infer::LoadedModel>,
    positions: &Positions,
    mask: &Mask,
    opts: &FillOptions,
    fps: f64,
    infer: &crate::infer::InferOptions,
) -> crate::error::Result<Filled> {
    match kind {
        Kind::Classical(method) => Ok(mab_motion::fill::fill(method, positions, mask, opts)?),
        Kind::Network => {
            let model = model.ok_or_else(|| {
                crate::error::Error::Invalid("the network (method mab) needs a model".into())
            })?;
            let (out, _) = crate::infer::fill_with(model, positions, mask, fps, infer)?;
            let mut filled = network_filled(out, mask);
            open_gaps(&mut filled, mask, opts.max_gap, EdgePolicy::Fill);
            Ok(filled)
        }
    }
}

/// The network's output as a fill: it writes every missing entry.
#[cfg(feature = "network")]
pub fn network_filled(positions: Positions, mask: &Mask) -> Filled {
    let mut filled = mask.clone();
    for o in filled.data.iter_mut() {
        *o = !*o;
    }
    Filled { positions, filled }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_classical_method_has_one_line_and_values_are_unique() {
        for m in Method::ALL {
            let lines: Vec<_> = METHODS
                .iter()
                .filter(|i| i.kind == Kind::Classical(m))
                .collect();
            assert_eq!(lines.len(), 1, "{m}: one registry line");
            assert_eq!(
                lines[0].name,
                m.name(),
                "the registry names {m} as mab-motion does"
            );
        }
        assert_eq!(METHODS.iter().filter(|m| m.needs_model()).count(), 1);
        for (i, a) in METHODS.iter().enumerate() {
            for b in &METHODS[i + 1..] {
                assert!(a.name != b.name && a.abi != b.abi, "{a:?} / {b:?}");
            }
        }
        // The values the ABI released with stay what they were.
        for (name, abi) in [("spline", 0), ("linear", 1), ("pca", 2), ("mab", 3)] {
            assert_eq!(by_name(name).unwrap().abi, abi);
            assert_eq!(by_abi(abi).unwrap().name, name);
        }
        assert_eq!(names_list(), "mab, blend, pca, spline or linear");
    }
}
