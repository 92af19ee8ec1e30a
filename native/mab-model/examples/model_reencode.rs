//! Writes a model file in its canonical form: decoded and encoded again at f16, which is what
//! `modelfile::tests::the_default_model_is_a_fixed_point` asks of the shipped model.
//!
//! ```text
//! cargo run --release -p mab-model --example model_reencode -- IN.safetensors OUT.safetensors
//! ```
//!
//! A training run writes its record's JSON objects in the order it builds them; the canonical
//! form has them as the model-file reader holds them. Weights are unchanged (f16 → f32 → f16
//! is exact).

use mab_model::modelfile::{decode, encode, Precision};

fn main() {
    let mut args = std::env::args().skip(1);
    let (Some(input), Some(output)) = (args.next(), args.next()) else {
        eprintln!("usage: model_reencode IN.safetensors OUT.safetensors");
        std::process::exit(2);
    };
    let bytes = std::fs::read(&input).expect("read the model file");
    let (mf, w) = decode(&bytes).expect("decode");
    let out = encode(&mf, &w, Precision::F16).expect("encode");
    let (_, w2) = decode(&out).expect("decode the canonical form");
    assert_eq!(w, w2, "the weights changed");
    eprintln!(
        "{input}: {} bytes -> {} bytes ({})",
        bytes.len(),
        out.len(),
        if out == bytes {
            "already canonical"
        } else {
            "re-encoded"
        }
    );
    std::fs::write(&output, out).expect("write");
}
