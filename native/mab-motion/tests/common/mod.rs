//! What the mab-motion suites share: the shared data folder (or the decision to skip without
//! it), the files of a kind under a folder, and PROTOCOL.md's joint order. Each suite uses
//! part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// The shared data folder (`$MAB_DATA`, else `<repo>/../shared/data`) when it holds `needs`
/// (`cmu`, `c3d`, …). Without it the test fails, unless `MAB_ALLOW_NO_DATA=1` says that is
/// expected: then it is skipped (`None`, with a note).
pub fn data_with(needs: &str) -> Option<PathBuf> {
    let dir = mab_motion::cmu::data_dir();
    if dir.join(needs).is_dir() {
        return Some(dir);
    }
    if std::env::var("MAB_ALLOW_NO_DATA").as_deref() == Ok("1") {
        eprintln!(
            "skipping: no {needs}/ in the shared data at {} (MAB_ALLOW_NO_DATA=1)",
            dir.display()
        );
        return None;
    }
    panic!(
        "shared data not found at {} (expected its {needs}/ folder): set MAB_DATA to the data \
         folder, or MAB_ALLOW_NO_DATA=1 to skip the tests that need it",
        dir.display()
    );
}

/// The shared data folder with its CMU clips, as [`data_with`].
pub fn data_dir() -> Option<PathBuf> {
    data_with("cmu")
}

/// Every file under `dir` whose extension is `ext` in any case, sorted (a folder that cannot
/// be read fails the test).
pub fn files_with(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        let entries = std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
        for e in entries {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else if p
                .extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| x.eq_ignore_ascii_case(ext))
            {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// PROTOCOL.md's joint order of a CMU skeleton, written out from the document (not taken from
/// `masks::CMU_JOINTS`), so that the suites hold the readers and that list to it.
#[rustfmt::skip]
pub const CMU_ORDER: [&str; 31] = [
    "root",
    "lhipjoint", "lfemur", "ltibia", "lfoot", "ltoes",
    "rhipjoint", "rfemur", "rtibia", "rfoot", "rtoes",
    "lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head",
    "lclavicle", "lhumerus", "lradius", "lwrist", "lhand", "lfingers", "lthumb",
    "rclavicle", "rhumerus", "rradius", "rwrist", "rhand", "rfingers", "rthumb",
];
