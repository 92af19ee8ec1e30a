//! Embeds the default model when there is one: `$MAB_DEFAULT_MODEL` (a model file) at build
//! time, else `weights/default.safetensors` of this crate. Without either the crate is built
//! without it and `default_model_bytes` returns `None` (libmab's `mab_model_load_default`
//! and `mab fill --method mab` then say so).

use std::path::PathBuf;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(mab_default_model)");
    println!("cargo::rerun-if-env-changed=MAB_DEFAULT_MODEL");
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default());
    let shipped = manifest.join("weights/default.safetensors");
    // The folder, so that a model file appearing there is noticed.
    println!(
        "cargo::rerun-if-changed={}",
        manifest.join("weights").display()
    );
    let chosen = std::env::var_os("MAB_DEFAULT_MODEL")
        .map(PathBuf::from)
        .or_else(|| shipped.is_file().then_some(shipped));
    if let Some(path) = chosen {
        if path.is_file() {
            println!("cargo::rustc-cfg=mab_default_model");
            println!("cargo::rustc-env=MAB_DEFAULT_MODEL_PATH={}", path.display());
        } else {
            println!(
                "cargo::warning=MAB_DEFAULT_MODEL={} is not a file; no default model embedded",
                path.display()
            );
        }
    }
}
