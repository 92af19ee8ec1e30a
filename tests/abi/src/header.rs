//! Writes `cbindings/mab.h` from the mab-ffi sources, or with `--check` fails when the
//! committed header differs from what the sources generate (CI runs the check).

use std::path::PathBuf;
use std::process::ExitCode;

fn main() -> ExitCode {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let check = std::env::args().any(|a| a == "--check");
    let config = match cbindgen::Config::from_file(root.join("cbindings/cbindgen.toml")) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("mab-header: cbindings/cbindgen.toml: {e}");
            return ExitCode::FAILURE;
        }
    };
    let bindings = match cbindgen::Builder::new()
        .with_crate(root.join("native/mab-ffi"))
        .with_config(config)
        .generate()
    {
        Ok(b) => b,
        Err(e) => {
            eprintln!("mab-header: generating the header failed: {e}");
            return ExitCode::FAILURE;
        }
    };
    let mut generated = Vec::new();
    bindings.write(&mut generated);
    let path = root.join("cbindings/mab.h");
    if check {
        let committed = std::fs::read(&path).unwrap_or_default();
        if committed != generated {
            eprintln!(
                "mab-header: {} is out of date with native/mab-ffi; run scripts/check_header.sh --write and commit it",
                path.display()
            );
            return ExitCode::FAILURE;
        }
        println!("mab-header: {} is current", path.display());
    } else if let Err(e) = std::fs::write(&path, &generated) {
        eprintln!("mab-header: {}: {e}", path.display());
        return ExitCode::FAILURE;
    } else {
        println!("mab-header: wrote {}", path.display());
    }
    ExitCode::SUCCESS
}
