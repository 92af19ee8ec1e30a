//! The model file: save → load → forward is bit-identical; f16 storage; any damage to the
//! bytes (truncation, flipped bits, garbage) is an error that says what is wrong, never a panic.

use candle_core::{Device, Tensor};
use mab_model::config::Config;
use mab_model::error::Error;
use mab_model::modelfile::{self, ModelFile};
use mab_model::network::{init_varmap, DropoutRng};

mod common;

fn small() -> Config {
    common::sized(4, 8, common::widths(&[16, 12], 3, 4, 5, &[10]))
}

fn description(cfg: &Config) -> ModelFile {
    let joints: Vec<String> = (0..cfg.points).map(|i| format!("joint{i}")).collect();
    let parents = (0..cfg.points).map(|i| i.checked_sub(1)).collect();
    let mut mf = ModelFile::new(cfg.clone(), joints, parents);
    mf.normalisation = serde_json::json!({"scale": 0.5, "mean": [1.0, 2.0]});
    mf.training = serde_json::json!({"epochs": 3, "seed": 9});
    mf
}

fn batch(cfg: &Config, seed: u64) -> (Tensor, Tensor) {
    let (x, m, shape) = common::random_batch(cfg, seed, 0.7);
    (
        Tensor::from_vec(x, shape, &Device::Cpu).unwrap(),
        Tensor::from_vec(m, shape, &Device::Cpu).unwrap(),
    )
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|v| v.to_bits())
        .collect()
}

#[test]
fn save_load_forward_is_bit_identical() {
    let cfg = small();
    let (vm, net) = init_varmap(&cfg, 5).unwrap();
    let mf = description(&cfg);
    let dir = std::env::temp_dir().join(format!("mab-net-modelfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    modelfile::save(&path, &mf, &vm).unwrap();
    let (mf2, net2, _) = modelfile::load(&path).unwrap();
    assert_eq!(mf2, mf);
    let (x, m) = batch(&cfg, 1);
    let a = net.forward(&x, &m, None).unwrap();
    let b = net2.forward(&x, &m, None).unwrap();
    assert_eq!(bits(&a), bits(&b));
    // And bytes → load → bytes is a fixed point.
    let bytes = std::fs::read(&path).unwrap();
    let (mf3, _, vm3) = modelfile::load_bytes(&bytes).unwrap();
    assert_eq!(modelfile::to_bytes(&mf3, &vm3).unwrap(), bytes);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn shipped_config_round_trips() {
    let cfg = Config::default();
    let (vm, net) = init_varmap(&cfg, 1).unwrap();
    let bytes = modelfile::to_bytes(&description(&cfg), &vm).unwrap();
    let (_, net2, _) = modelfile::load_bytes(&bytes).unwrap();
    let (x, m) = batch(
        &Config {
            window: 16,
            ..cfg.clone()
        },
        2,
    );
    assert_eq!(
        bits(&net.forward(&x, &m, None).unwrap()),
        bits(&net2.forward(&x, &m, None).unwrap())
    );
    let f16 = modelfile::to_bytes_f16(&description(&cfg), &vm).unwrap();
    assert!(
        f16.len() * 10 < bytes.len() * 6,
        "{} vs {}",
        f16.len(),
        bytes.len()
    );
}

#[test]
fn f16_storage_is_close() {
    let cfg = small();
    let (vm, net) = init_varmap(&cfg, 6).unwrap();
    let bytes = modelfile::to_bytes_f16(&description(&cfg), &vm).unwrap();
    let (_, net2, _) = modelfile::load_bytes(&bytes).unwrap();
    let (x, m) = batch(&cfg, 3);
    let a = net.forward(&x, &m, None).unwrap();
    let b = net2.forward(&x, &m, None).unwrap();
    let d = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap();
    let d = d.to_scalar::<f32>().unwrap();
    assert!(d < 5e-3, "f16 weights moved the output by {d}");
}

fn expect_corrupt(bytes: &[u8], what: &str) -> String {
    match modelfile::load_bytes(bytes) {
        Err(Error::ModelFile(m)) => m,
        Err(e) => panic!("{what}: wrong error kind: {e}"),
        Ok(_) => panic!("{what}: damaged bytes loaded"),
    }
}

#[test]
fn truncated_files_are_errors() {
    let cfg = small();
    let (vm, _) = init_varmap(&cfg, 7).unwrap();
    let bytes = modelfile::to_bytes(&description(&cfg), &vm).unwrap();
    let step = (bytes.len() / 300).max(1);
    for n in (0..bytes.len()).step_by(step).chain([bytes.len() - 1]) {
        expect_corrupt(&bytes[..n], &format!("truncated to {n}"));
    }
    let mut longer = bytes.clone();
    longer.extend_from_slice(b"junk");
    expect_corrupt(&longer, "trailing junk");
}

#[test]
fn flipped_bits_are_errors() {
    let cfg = small();
    let (vm, _) = init_varmap(&cfg, 8).unwrap();
    let bytes = modelfile::to_bytes(&description(&cfg), &vm).unwrap();
    let header = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    // Every byte of the header (one bit each, rotating), and a spread of the weights.
    let data_step = ((bytes.len() - header) / 200).max(1);
    let positions = (0..header).chain((header..bytes.len()).step_by(data_step));
    let mut checksum_hits = 0;
    for (k, pos) in positions.enumerate() {
        let mut b = bytes.clone();
        b[pos] ^= 1 << (k % 8);
        let msg = expect_corrupt(&b, &format!("bit {} of byte {pos}", k % 8));
        if msg.contains("checksum") {
            checksum_hits += 1;
        }
    }
    // Flips in the weights can only be caught by the checksum.
    assert!(checksum_hits >= 150, "{checksum_hits}");
}

#[test]
fn garbage_and_wrong_content_are_errors() {
    let mut rng = DropoutRng::new(4);
    for len in [0usize, 1, 7, 8, 9, 64, 1000] {
        let g: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
        expect_corrupt(&g, &format!("{len} random bytes"));
    }
    // A plausible length prefix followed by junk.
    let mut g = 50u64.to_le_bytes().to_vec();
    g.extend_from_slice(&[b'{'; 50]);
    expect_corrupt(&g, "braces");
    // A valid safetensors file that is not a mab model.
    let t = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
    let st = safetensors::serialize([("x", &t)], None).unwrap();
    let msg = expect_corrupt(&st, "foreign safetensors");
    assert!(msg.contains("metadata"), "{msg}");
}

#[test]
fn missing_file_names_the_path() {
    let Err(err) = modelfile::load("/nonexistent/dir/model.safetensors") else {
        panic!("a missing file loaded");
    };
    assert!(
        err.to_string()
            .contains("/nonexistent/dir/model.safetensors"),
        "{err}"
    );
}

#[test]
fn inconsistent_descriptions_are_refused_at_save() {
    let cfg = small();
    let (vm, _) = init_varmap(&cfg, 9).unwrap();
    let mut mf = description(&cfg);
    mf.joints.pop();
    assert!(modelfile::to_bytes(&mf, &vm).is_err());
    let mut mf = description(&cfg);
    mf.parents[2] = Some(17);
    assert!(modelfile::to_bytes(&mf, &vm).is_err());
    // A map from another configuration.
    let (other, _) = init_varmap(
        &Config {
            lstm_hidden: 6,
            ..cfg.clone()
        },
        9,
    )
    .unwrap();
    assert!(modelfile::to_bytes(&description(&cfg), &other).is_err());
}

/// Sizes in the metadata are checked against the file's tensors before anything is allocated:
/// a file claiming an enormous network fails fast instead of exhausting memory.
#[test]
fn huge_claimed_sizes_fail_before_allocating() {
    let cfg = Config {
        lstm_hidden: 1_000_000,
        ..Config::default()
    };
    let joints: Vec<String> = (0..31).map(|i| format!("j{i}")).collect();
    let parents: Vec<Option<usize>> = vec![None; 31];
    let meta: std::collections::HashMap<String, String> = [
        ("format", "mab-model/1".to_string()),
        ("config", cfg.to_json()),
        ("joints", serde_json::to_string(&joints).unwrap()),
        ("parents", serde_json::to_string(&parents).unwrap()),
        ("normalisation", "null".to_string()),
        ("training", "null".to_string()),
        ("checksum", "0000000000000000".to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let t = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
    let bytes = safetensors::serialize([("encoder.fc0.bias", &t)], Some(meta)).unwrap();
    let msg = expect_corrupt(&bytes, "huge claimed network");
    assert!(
        msg.contains("encoder.fc0.bias") || msg.contains("missing"),
        "{msg}"
    );
}
