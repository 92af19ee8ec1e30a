//! Reading a motion file of any supported text format by its extension (the readers' shared
//! text helpers are in `text`).

use crate::skeleton::{Clip, Skeleton};
use crate::{amc, asf, bvh, Error, Result};
use std::path::{Path, PathBuf};

/// Reads a take: `.bvh` on its own, or `.amc` with its skeleton (extensions in any case).
///
/// For `.amc` the skeleton is `asf` when given; otherwise the subject's skeleton is looked for
/// in the same folder by CMU's naming (`NN_MM.amc` belongs to `NN.asf`, the name compared
/// without regard to case).
pub fn read_motion(path: &Path, asf: Option<&Path>) -> Result<(Skeleton, Clip)> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "bvh" => bvh::read_bvh(path),
        "amc" => {
            let asf_path = match asf {
                Some(p) => p.to_path_buf(),
                None => find_subject_asf(path)?,
            };
            let skel = asf::read_asf(&asf_path)?;
            let clip = amc::read_amc(path, &skel)?;
            Ok((skel, clip))
        }
        "asf" => Err(Error::Invalid(format!(
            "{}: an .asf file is a skeleton without motion; read one of its .amc clips \
             (with this file as the skeleton)",
            path.display()
        ))),
        _ => Err(Error::Invalid(format!(
            "{}: unsupported motion file extension {:?}; expected .bvh, or .amc with its .asf",
            path.display(),
            ext
        ))),
    }
}

/// The `NN.asf` next to a CMU clip `NN_MM.amc`.
fn find_subject_asf(amc_path: &Path) -> Result<PathBuf> {
    let stem = amc_path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or_default();
    let subject = stem.split('_').next().unwrap_or_default();
    let folder = match amc_path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let wanted = format!("{subject}.asf");
    let not_found = || {
        Error::Invalid(format!(
            "{}: no skeleton given and no {wanted} found in {} (CMU names a clip NN_MM.amc \
             after its subject's skeleton NN.asf in the same folder); give the .asf explicitly",
            amc_path.display(),
            folder.display()
        ))
    };
    if subject.is_empty() {
        return Err(not_found());
    }
    let direct = folder.join(&wanted);
    if direct.is_file() {
        return Ok(direct);
    }
    // Case-insensitive file systems answered above; elsewhere scan for `NN.ASF` and the like.
    let entries = std::fs::read_dir(&folder).map_err(|e| Error::io(&folder, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name();
        if name
            .to_str()
            .is_some_and(|n| n.eq_ignore_ascii_case(&wanted))
            && entry.path().is_file()
        {
            return Ok(entry.path());
        }
    }
    Err(not_found())
}
