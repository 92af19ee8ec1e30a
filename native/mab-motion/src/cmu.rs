//! The CMU motion capture database as mab uses it: where clips live, and PROTOCOL.md's
//! suggested test split (whole clips; never frames of a test clip in training).

use std::path::{Path, PathBuf};

/// Test clips per motion category, as in PROTOCOL.md.
pub const TEST_SPLIT: [(&str, &[&str]); 4] = [
    ("walking", &["02_01", "02_02", "16_15", "16_16", "16_21"]),
    ("basketball", &["29_02", "29_07"]),
    ("boxing", &["13_17", "14_02"]),
    ("everyday", &["13_29", "14_04", "14_10"]),
];

/// CMU's capture rate; AMC files do not store one.
pub const CMU_FPS: f64 = 120.0;

/// Whether `clip` (a name like `02_01`) is one of the suggested test clips.
pub fn is_test_clip(clip: &str) -> bool {
    TEST_SPLIT.iter().any(|(_, clips)| clips.contains(&clip))
}

/// The shared data folder: `$MAB_DATA`, else `../shared/data` beside the repository.
pub fn data_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("MAB_DATA") {
        return PathBuf::from(d);
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data")
}

/// `(asf, amc)` paths of a clip `NN_MM` under a data folder (which holds `cmu/subjects`).
pub fn clip_paths(data: &Path, clip: &str) -> (PathBuf, PathBuf) {
    let subject = clip.split('_').next().unwrap_or(clip);
    let dir = data.join("cmu").join("subjects").join(subject);
    (
        dir.join(format!("{subject}.asf")),
        dir.join(format!("{clip}.amc")),
    )
}

/// Every clip name (`NN_MM`) under `data/cmu/subjects`, sorted.
pub fn all_clips(data: &Path) -> std::io::Result<Vec<String>> {
    let mut out = Vec::new();
    for subject in std::fs::read_dir(data.join("cmu").join("subjects"))? {
        let subject = subject?;
        if !subject.file_type()?.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(subject.path())? {
            let path = f?.path();
            let is_amc = path
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| e.eq_ignore_ascii_case("amc"));
            if let (true, Some(stem)) = (is_amc, path.file_stem().and_then(|s| s.to_str())) {
                out.push(stem.to_string());
            }
        }
    }
    out.sort();
    Ok(out)
}
