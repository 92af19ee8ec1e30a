//! Writes small valid model files (f32 and f16) into the folder given, as seeds for the
//! `modelfile` target: mutations of a file that loads reach past the container checks. The
//! weights are a seeded pattern, written by `modelfile::encode` (no candle), so the seeds are
//! the same bytes on every run.

use mab_model::modelfile::{self, ModelFile, Precision};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    // `seed_model --reseal IN OUT`: IN with its checksum recomputed, the form the modelfile
    // target's second pass ran (scripts/fuzz.sh keeps it beside a crashing input, so the
    // replay in hostile.rs reaches the same code).
    if let [flag, input, output] = &args[..] {
        if flag == "--reseal" {
            let bytes = std::fs::read(input).expect("read the input");
            match modelfile::reseal(&bytes) {
                Ok(sealed) => std::fs::write(output, sealed).expect("write the resealed input"),
                Err(e) => eprintln!("seed_model: {input} does not reseal: {e}"),
            }
            return;
        }
    }
    let [dir] = &args[..] else {
        panic!("usage: seed_model DIR | seed_model --reseal IN OUT");
    };
    std::fs::create_dir_all(dir).expect("create the seed folder");
    let cfg = modelfile::small_config();
    // A fixed generator state: the same seed bytes on every run.
    let weights = modelfile::pattern_weights(&cfg, 0x6D61_622D_6675_7A7A);
    let joints = vec!["a".into(), "b".into(), "c".into()];
    let mut mf = ModelFile::new(cfg, joints, vec![None, Some(0), Some(1)]);
    mf.normalisation = serde_json::json!({"scale": 0.5});
    for (name, precision) in [("small_f32", Precision::F32), ("small_f16", Precision::F16)] {
        let bytes = modelfile::encode(&mf, &weights, precision).expect("encode a seed");
        modelfile::decode(&bytes).expect("the seed decodes");
        std::fs::write(format!("{dir}/{name}"), &bytes).expect("write a seed");
        println!("seed_model: {dir}/{name} ({} bytes)", bytes.len());
    }
}
