//! The network's entry points: input validation, seeded initialisation and dropout, new
//! input/output layers for another joint set, configuration checks.

use candle_core::{Device, Tensor};
use mab_model::config::Config;
use mab_model::error::Error;
use mab_model::network::{init_varmap, reinit_io_layers, DropoutRng};

mod common;

fn small() -> Config {
    common::sized(3, 6, common::widths(&[10, 8], 2, 4, 4, &[7]))
}

fn data(cfg: &Config, seed: u64) -> (Vec<f32>, Vec<f32>, (usize, usize, usize)) {
    common::random_batch(cfg, seed, 0.6)
}

fn t(v: Vec<f32>, shape: (usize, usize, usize)) -> Tensor {
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn vals(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn nan_in_observed_entries_is_an_error_naming_where() {
    let cfg = small();
    let (_, net) = init_varmap(&cfg, 1).unwrap();
    let (mut x, m, shape) = data(&cfg, 2);
    let i = (0..x.len()).rev().find(|&i| m[i] == 1.0).unwrap();
    x[i] = f32::NAN;
    let c = cfg.channels();
    let err = net.forward_checked(&t(x, shape), &t(m, shape)).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, Error::Invalid(_)), "{msg}");
    let (w, f) = (i / (cfg.window * c), (i % (cfg.window * c)) / c);
    assert!(msg.contains(&format!("window {w}, frame {f}")), "{msg}");
}

#[test]
fn values_under_the_mask_are_ignored() {
    let cfg = small();
    let (_, net) = init_varmap(&cfg, 3).unwrap();
    let (x, m, shape) = data(&cfg, 4);
    let clean = vals(
        &net.forward_checked(&t(x.clone(), shape), &t(m.clone(), shape))
            .unwrap(),
    );
    let mut dirty = x.clone();
    for (i, v) in dirty.iter_mut().enumerate() {
        if m[i] == 0.0 {
            *v = if i % 2 == 0 { f32::NAN } else { 1e30 };
        }
    }
    let y = vals(&net.forward_checked(&t(dirty, shape), &t(m, shape)).unwrap());
    assert_eq!(y, clean);
    assert!(y.iter().all(|v| v.is_finite()));
}

#[test]
fn bad_masks_and_shapes_are_errors() {
    let cfg = small();
    let (_, net) = init_varmap(&cfg, 5).unwrap();
    let (x, mut m, shape) = data(&cfg, 6);
    m[3] = 0.5;
    let err = net.forward_checked(&t(x.clone(), shape), &t(m.clone(), shape));
    assert!(matches!(err, Err(Error::Invalid(_))));
    // Wrong joint count.
    let c = cfg.channels() + 3;
    let z = Tensor::zeros((1, 4, c), candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(net.forward_checked(&z, &z), Err(Error::Shape(_))));
    assert!(matches!(net.forward(&z, &z, None), Err(Error::Shape(_))));
    // Mask and positions of different shapes.
    let m2 = Tensor::zeros(
        (2, 5, cfg.channels()),
        candle_core::DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    assert!(net.forward(&t(x, shape), &m2, None).is_err());
}

#[test]
fn initialisation_is_seeded() {
    let cfg = small();
    let dump = |seed| {
        let (vm, _) = init_varmap(&cfg, seed).unwrap();
        let data = vm.data().lock().unwrap();
        let mut v: Vec<(String, Vec<f32>)> = data
            .iter()
            .map(|(k, v)| (k.clone(), vals(v.as_tensor())))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let a = dump(10);
    assert_eq!(a, dump(10));
    let b = dump(11);
    assert_ne!(a, b);
    // Weights are spread, biases of dense layers start at zero.
    for (name, v) in &a {
        let max = v.iter().fold(0f32, |m, x| m.max(x.abs()));
        if name.ends_with(".bias") {
            assert_eq!(max, 0.0, "{name}");
        } else {
            assert!(max > 0.05, "{name}: {max}");
        }
    }
}

#[test]
fn dropout_is_seeded_and_only_in_training() {
    let cfg = small();
    let (_, net) = init_varmap(&cfg, 7).unwrap();
    let (x, m, shape) = data(&cfg, 8);
    let (x, m) = (t(x, shape), t(m, shape));
    let eval = vals(&net.forward(&x, &m, None).unwrap());
    assert_eq!(eval, vals(&net.forward(&x, &m, None).unwrap()));
    let a = vals(&net.forward(&x, &m, Some(&mut DropoutRng::new(1))).unwrap());
    let b = vals(&net.forward(&x, &m, Some(&mut DropoutRng::new(1))).unwrap());
    let c = vals(&net.forward(&x, &m, Some(&mut DropoutRng::new(2))).unwrap());
    assert_eq!(a, b);
    assert_ne!(a, c);
    assert_ne!(a, eval);
}

#[test]
fn dropout_mask_keeps_the_right_fraction() {
    let mut rng = DropoutRng::new(3);
    let m = vals(&rng.dropout_mask(&[100_000], 0.4, &Device::Cpu).unwrap());
    let kept = m.iter().filter(|&&v| v > 0.0).count() as f64 / m.len() as f64;
    assert!((kept - 0.6).abs() < 0.01, "{kept}");
    assert!(m.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.6).abs() < 1e-6));
    // The state round-trips, so a resumed run draws the same masks.
    let again = DropoutRng::from_state(rng.state());
    assert_eq!(again, rng);
}

#[test]
fn new_io_layers_keep_the_rest() {
    let cfg = small();
    let (old, _) = init_varmap(&cfg, 9).unwrap();
    let (cfg2, vm2, net2) = reinit_io_layers(&old, &cfg, 5, 10).unwrap();
    assert_eq!(cfg2.points, 5);
    let a = old.data().lock().unwrap();
    let b = vm2.data().lock().unwrap();
    assert_eq!(a.len(), b.len());
    for (name, v) in b.iter() {
        let fresh = name.starts_with("encoder.fc0.") || name.starts_with("decoder.fc1.");
        let o = &a[name];
        if fresh {
            if name.ends_with("weight") {
                assert_ne!(o.dims(), v.dims(), "{name}");
            }
        } else {
            assert_eq!(vals(o.as_tensor()), vals(v.as_tensor()), "{name}");
        }
    }
    drop((a, b));
    let (x, m, shape) = data(&cfg2, 11);
    let y = net2.forward(&t(x, shape), &t(m, shape), None).unwrap();
    assert_eq!(y.dims(), &[2, cfg2.window, 15]);
}

#[test]
fn configs_are_checked_and_round_trip() {
    let cfg = Config::default();
    assert_eq!(cfg.input_dim(), 186);
    assert_eq!(Config::from_json(&cfg.to_json()).unwrap(), cfg);
    let bad = Config {
        encoder_hidden: vec![256, 500],
        ..Config::default()
    };
    assert!(matches!(bad.validate(), Err(Error::Config(_))));
    assert!(init_varmap(&bad, 0).is_err());
    let bad = Config {
        dropout: 1.0,
        ..Config::default()
    };
    assert!(bad.validate().is_err());
    assert!(Config::from_json("{\"points\": \"many\"}").is_err());
    // Missing fields take the shipped values.
    assert_eq!(Config::from_json("{}").unwrap(), cfg);
}

#[test]
fn expected_shapes_match_the_built_network() {
    for cfg in [small(), Config::default()] {
        let (vm, _) = mab_model::network::zeroed_varmap(&cfg, &Device::Cpu).unwrap();
        let built = common::variable_shapes(&vm);
        assert_eq!(built, mab_model::network::expected_shapes(&cfg));
    }
}
