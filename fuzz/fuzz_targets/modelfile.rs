#![no_main]
//! Any bytes given to the model-file decoder (`modelfile::decode`, the byte handling of
//! `modelfile::load_bytes`, built without candle) are a model or an error, never a panic; a
//! model that decodes saves and decodes again to the same description and weights.
//!
//! Each input runs twice: as it is, and resealed (`modelfile::reseal`: its checksum
//! recomputed), since a mutation of the weights or metadata almost never carries a matching
//! checksum and would otherwise never reach the checks after it. A crash on the resealed form
//! is replayed from the resealed bytes (see fuzz/regressions/README.md).

use libfuzzer_sys::fuzz_target;
use mab_model::modelfile::{self, Precision};

fn check(data: &[u8]) {
    let Ok((mf, weights)) = modelfile::decode(data) else {
        return;
    };
    // f32 holds every decoded value (f32 or widened f16) exactly.
    let bytes = modelfile::encode(&mf, &weights, Precision::F32)
        .unwrap_or_else(|e| panic!("a decoded model does not encode: {e}"));
    let (mf2, weights2) =
        modelfile::decode(&bytes).unwrap_or_else(|e| panic!("a saved model does not load: {e}"));
    assert_eq!((&mf2.joints, &mf2.parents), (&mf.joints, &mf.parents));
    assert_eq!(mf2.config, mf.config);
    assert_eq!(weights2.len(), weights.len());
    for (name, t) in &weights {
        let t2 = &weights2[name];
        assert_eq!(t2.shape, t.shape, "{name}");
        assert!(
            t2.values
                .iter()
                .map(|v| v.to_bits())
                .eq(t.values.iter().map(|v| v.to_bits())),
            "{name}: values changed through a save"
        );
    }
}

fuzz_target!(|data: &[u8]| {
    check(data);
    if let Ok(sealed) = modelfile::reseal(data) {
        check(&sealed);
    }
});
