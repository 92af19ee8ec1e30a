//! Writes small valid model files (f32 and f16) into the folder given, as seeds for the
//! `modelfile` target: mutations of a file that loads reach past the container checks.

use mab_model::config::Config;
use mab_model::modelfile::{self, ModelFile};
use mab_model::network::init_varmap;

fn main() {
    let dir = std::env::args().nth(1).expect("usage: seed_model DIR");
    std::fs::create_dir_all(&dir).expect("create the seed folder");
    let cfg = Config {
        points: 2,
        encoder_hidden: vec![4],
        attention_heads: 2,
        head_dim: 2,
        lstm_hidden: 2,
        decoder_hidden: vec![4],
        window: 4,
        ..Config::default()
    };
    let (vm, _) = init_varmap(&cfg, 1).expect("a small network");
    let mf = ModelFile::new(cfg, vec!["a".into(), "b".into()], vec![None, Some(0)]);
    let f32_bytes = modelfile::to_bytes(&mf, &vm).expect("encode f32");
    let f16_bytes = modelfile::to_bytes_f16(&mf, &vm).expect("encode f16");
    for (name, bytes) in [("small_f32", &f32_bytes), ("small_f16", &f16_bytes)] {
        modelfile::load_bytes(bytes).expect("the seed loads");
        std::fs::write(format!("{dir}/{name}"), bytes).expect("write a seed");
    }
}
