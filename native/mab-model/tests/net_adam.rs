//! The fused Adam against candle_nn's AdamW with weight decay 0 on the same gradients.

use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use mab_model::network::{init_varmap, Adam, DropoutRng};

mod common;

#[test]
fn adam_matches_candle_adamw() {
    let cfg = common::sized(3, 6, common::widths(&[10, 8], 2, 4, 5, &[7]));
    let (vm1, net1) = init_varmap(&cfg, 1).unwrap();
    let (vm2, net2) = init_varmap(&cfg, 1).unwrap();
    let sorted = |vm: &candle_nn::VarMap| {
        let d = vm.data().lock().unwrap();
        let mut v: Vec<_> = d.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let vars1: Vec<_> = sorted(&vm1).into_iter().map(|(_, v)| v).collect();
    let vars2: Vec<_> = sorted(&vm2).into_iter().map(|(_, v)| v).collect();
    let mut ours = Adam::new(vars1.clone(), 1e-2);
    let mut theirs = AdamW::new(
        vars2.clone(),
        ParamsAdamW {
            lr: 1e-2,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let mut rng = DropoutRng::new(5);
    let c = cfg.channels();
    let n = 2 * 6 * c;
    let x: Vec<f32> = (0..n).map(|_| 2.0 * rng.next_f32() - 1.0).collect();
    let m: Vec<f32> = (0..n).map(|i| (i % 3 != 0) as u8 as f32).collect();
    let target = Tensor::from_vec(x.clone(), (2, 6, c), &Device::Cpu).unwrap();
    let mask = Tensor::from_vec(m, (2, 6, c), &Device::Cpu).unwrap();
    let x = (&target * &mask).unwrap();
    for _ in 0..4 {
        let l1 = (net1.forward(&x, &mask, None).unwrap() - &target)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap();
        let l2 = (net2.forward(&x, &mask, None).unwrap() - &target)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap();
        ours.step(&l1.backward().unwrap()).unwrap();
        theirs.step(&l2.backward().unwrap()).unwrap();
    }
    let names: Vec<String> = sorted(&vm1).into_iter().map(|(k, _)| k).collect();
    for ((a, b), name) in vars1.iter().zip(&vars2).zip(&names) {
        let d = common::max_abs(&(a.as_tensor() - b.as_tensor()).unwrap());
        // The same arithmetic, fused; only rounding may differ.
        assert!(d < 1e-6, "{name}: weights differ by {d}");
    }
    // The weights moved.
    let (vm0, _) = init_varmap(&cfg, 1).unwrap();
    let moved = sorted(&vm0)
        .iter()
        .zip(&vars1)
        .any(|((_, a), b)| common::max_abs(&(a.as_tensor() - b.as_tensor()).unwrap()) > 1e-3);
    assert!(moved);
}

/// A training step is reproducible bit for bit: same seed, same data, same dropout → same
/// weights.
#[test]
fn training_steps_repeat_exactly() {
    let cfg = common::sized(4, 16, common::widths(&[64, 32], 2, 16, 16, &[32]));
    let run = || {
        let (vm, net) = init_varmap(&cfg, 3).unwrap();
        let mut opt = Adam::new(vm.all_vars(), 1e-3);
        let mut drop = DropoutRng::new(4);
        let mut rng = DropoutRng::new(6);
        let c = cfg.channels();
        let n = 8 * 16 * c;
        let target: Vec<f32> = (0..n).map(|_| 2.0 * rng.next_f32() - 1.0).collect();
        let m: Vec<f32> = (0..n)
            .map(|_| (rng.next_f32() < 0.7) as u8 as f32)
            .collect();
        let target = Tensor::from_vec(target, (8, 16, c), &Device::Cpu).unwrap();
        let mask = Tensor::from_vec(m, (8, 16, c), &Device::Cpu).unwrap();
        let x = (&target * &mask).unwrap();
        for _ in 0..3 {
            let y = net.forward(&x, &mask, Some(&mut drop)).unwrap();
            let loss = (y - &target).unwrap().sqr().unwrap().mean_all().unwrap();
            opt.step(&loss.backward().unwrap()).unwrap();
        }
        let d = vm.data().lock().unwrap();
        let mut v: Vec<(String, Vec<u32>)> = d
            .iter()
            .map(|(k, v)| {
                let vals = v
                    .as_tensor()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                (k.clone(), vals.iter().map(|x| x.to_bits()).collect())
            })
            .collect();
        v.sort();
        v
    };
    assert!(run() == run());
}
