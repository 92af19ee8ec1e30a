//! Building the network's variables: zeroed for loading, seeded for training, and the
//! input and output layers made fresh for a new joint set.

use super::*;

/// The variables of `vm` by name, locked for the caller (a poisoned lock is an
/// [`Error::Invalid`]).
pub fn locked_vars(
    vm: &VarMap,
) -> Result<std::sync::MutexGuard<'_, std::collections::HashMap<String, candle_core::Var>>> {
    vm.data()
        .lock()
        .map_err(|_| Error::Invalid("variable map lock poisoned".into()))
}

/// Checks that tensor `name` as `source` (a model file, a checkpoint, the old model) holds it
/// has the dims `want` of the network's variable; else a shape error saying both.
pub fn same_dims(name: &str, source: &str, got: &[usize], want: &[usize]) -> Result<()> {
    if got == want {
        return Ok(());
    }
    Err(Error::Shape(format!(
        "{name} is {got:?} in {source}, {want:?} in the network"
    )))
}

/// Builds the network on a fresh `VarMap` with all weights zero (loading fills them in).
pub fn zeroed_varmap(cfg: &Config, device: &Device) -> Result<(VarMap, Mab)> {
    cfg.validate()?;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
    let mab = Mab::new(cfg, vb)?;
    Ok((vm, mab))
}

/// A fresh network with seeded weights on the CPU (see [`init_varmap_on`]).
pub fn init_varmap(cfg: &Config, seed: u64) -> Result<(VarMap, Mab)> {
    init_varmap_on(cfg, seed, &Device::Cpu)
}

/// A fresh network with seeded weights: fully connected and attention weights Xavier-uniform
/// (`±√(6 / (fan_in + fan_out))`), their biases zero; LSTM weights and biases uniform in
/// `±1/√H` (PyTorch's default). Each tensor draws from its own stream, seeded from `seed` and
/// its name, so the result does not depend on the order of the map.
pub fn init_varmap_on(cfg: &Config, seed: u64, device: &Device) -> Result<(VarMap, Mab)> {
    let (vm, mab) = zeroed_varmap(cfg, device)?;
    reseed_vars(&vm, cfg, seed, |_| true)?;
    Ok((vm, mab))
}

fn name_hash(name: &str) -> u64 {
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01B3);
    }
    h
}

/// The seeded initial value of one named tensor.
pub fn initial_tensor(
    name: &str,
    shape: &[usize],
    cfg: &Config,
    seed: u64,
    device: &Device,
) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut rng = DropoutRng::new(seed ^ name_hash(name));
    let bound = if name.starts_with("bilstm.") {
        1.0 / (cfg.lstm_hidden as f32).sqrt()
    } else if name.ends_with(".bias") {
        0.0
    } else if let [fan_out, fan_in] = shape {
        (6.0 / (*fan_in + *fan_out) as f32).sqrt()
    } else {
        return Err(Error::Config(format!(
            "no initialisation rule for {name} {shape:?}"
        )));
    };
    let v: Vec<f32> = if bound == 0.0 {
        vec![0.0; n]
    } else {
        (0..n)
            .map(|_| (2.0 * rng.next_f32() - 1.0) * bound)
            .collect()
    };
    Ok(Tensor::from_vec(v, shape, device)?)
}

fn reseed_vars(vm: &VarMap, cfg: &Config, seed: u64, pick: impl Fn(&str) -> bool) -> Result<()> {
    let data = locked_vars(vm)?;
    for (name, var) in data.iter() {
        if pick(name) {
            let t = initial_tensor(name, var.dims(), cfg, seed, var.device())?;
            var.set(&t)?;
        }
    }
    Ok(())
}

/// Names of the layers that depend on the joint set: the encoder's first and the decoder's
/// last.
pub fn io_layer_prefixes(cfg: &Config) -> [String; 2] {
    [
        "encoder.fc0.".to_string(),
        format!("decoder.fc{}.", cfg.decoder_hidden.len()),
    ]
}

/// A network for a different joint set that keeps everything it can from `old`: the encoder's
/// first and the decoder's last layer are made anew (seeded by `seed`) for `points` points,
/// every other tensor is copied. Returns the new configuration, map and network (fine-tuning
/// starts from there).
pub fn reinit_io_layers(
    old: &VarMap,
    old_cfg: &Config,
    points: usize,
    seed: u64,
) -> Result<(Config, VarMap, Mab)> {
    let mut cfg = old_cfg.clone();
    cfg.points = points;
    let device = {
        let data = locked_vars(old)?;
        data.values()
            .next()
            .map(|v| v.device().clone())
            .unwrap_or(Device::Cpu)
    };
    let (vm, mab) = init_varmap_on(&cfg, seed, &device)?;
    let io = io_layer_prefixes(&cfg);
    {
        let src = locked_vars(old)?;
        let dst = locked_vars(&vm)?;
        for (name, var) in dst.iter() {
            if io.iter().any(|p| name.starts_with(p.as_str())) {
                continue;
            }
            let from = src
                .get(name)
                .ok_or_else(|| Error::Shape(format!("the old model has no tensor {name}")))?;
            same_dims(name, "the old model", from.dims(), var.dims())?;
            var.set(from.as_tensor())?;
        }
    }
    Ok((cfg, vm, mab))
}
