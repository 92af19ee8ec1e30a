//! The fused network op (`Mab::forward`, hand-written backward) against the same network in
//! candle ops (`Mab::forward_reference`, candle's autograd): outputs to 1e-5, the gradient of
//! every weight, of the positions and of the mask to 1e-4 relative, with and without dropout.

use candle_core::{Device, Tensor, Var};
use mab_model::config::{Activation, Config};
use mab_model::network::{init_varmap, DropoutRng};

mod common;
use common::{max_abs, random};

fn check(cfg: &Config, b: usize, t: usize, seed: u64, dropout: bool) {
    let (vm, net) = init_varmap(cfg, seed).unwrap();
    let mut rng = DropoutRng::new(seed + 100);
    // Biases start at zero; give them values so their gradients are exercised on both paths.
    for (name, var) in vm.data().lock().unwrap().iter() {
        if name.ends_with("bias") {
            var.set(&random(&mut rng, var.dims(), 0.2)).unwrap();
        }
    }
    let c = cfg.channels();
    let shape = [b, t, c];
    let mvals: Vec<f32> = (0..b * t * c)
        .map(|_| (rng.next_f32() < 0.6) as u8 as f32)
        .collect();
    let mask =
        Var::from_tensor(&Tensor::from_vec(mvals, &shape[..], &Device::Cpu).unwrap()).unwrap();
    let mut x0 = (random(&mut rng, &shape, 1.0) * mask.as_tensor()).unwrap();
    if cfg.stacked > 0 {
        // The stacked fills follow the positions in each frame.
        let extra = random(&mut rng, &[b, t, cfg.stacked * c], 1.0);
        x0 = Tensor::cat(&[&x0, &extra], 2).unwrap();
    }
    let x = Var::from_tensor(&x0).unwrap();
    let probe = random(&mut rng, &[b, t, cfg.output_dim()], 1.0);

    let mut d1 = DropoutRng::new(seed + 7);
    let mut d2 = DropoutRng::new(seed + 7);
    let (o1, o2) = if dropout {
        (
            net.forward(x.as_tensor(), mask.as_tensor(), Some(&mut d1))
                .unwrap(),
            net.forward_reference(x.as_tensor(), mask.as_tensor(), Some(&mut d2))
                .unwrap(),
        )
    } else {
        (
            net.forward(x.as_tensor(), mask.as_tensor(), None).unwrap(),
            net.forward_reference(x.as_tensor(), mask.as_tensor(), None)
                .unwrap(),
        )
    };
    let case = format!("B={b} T={t} dropout {dropout}");
    common::assert_outputs_agree(&o1, &o2, &case);

    let g1 = common::gradients(&o1, &probe);
    let g2 = common::gradients(&o2, &probe);
    let mut vars = common::sorted_variables(&vm);
    vars.push(("x".into(), x.as_tensor().clone()));
    vars.push(("mask".into(), mask.as_tensor().clone()));
    for (name, var) in &vars {
        let (a, r) = common::gradient_pair(&g1, &g2, name, var);
        let scale = max_abs(r);
        // Softmax ignores a constant added to every key, so the key bias gets no gradient;
        // with one frame the recurrent weights only meet the zero initial state and the
        // attention has a single key (queries and keys get no gradient).
        let one_frame_zero = name.ends_with("w_hh")
            || name.starts_with("attention.q_proj")
            || name.starts_with("attention.k_proj");
        if name == "attention.k_proj.bias" || (t == 1 && one_frame_zero) {
            assert!(max_abs(a) < 1e-6, "{name}: {}", max_abs(a));
            continue;
        }
        assert!(scale > 1e-4, "{name}: reference gradient is ~0 ({scale})");
        let err = max_abs(&(a - r).unwrap()) / scale;
        assert!(err < 1e-4, "{name}: relative gradient error {err}");
    }
}

fn small() -> Config {
    common::sized(3, 6, common::widths(&[10, 8], 2, 4, 5, &[9, 7]))
}

#[test]
fn fused_matches_reference_with_stacked_fills() {
    let cfg = Config {
        stacked: 2,
        ..small()
    };
    check(&cfg, 3, 6, 5, false);
    check(&cfg, 2, 6, 6, true);
}

#[test]
fn fused_matches_reference() {
    check(&small(), 3, 6, 1, false);
}

#[test]
fn fused_matches_reference_with_dropout() {
    check(&small(), 2, 9, 2, true);
}

#[test]
fn fused_matches_reference_other_activations() {
    for act in [Activation::Relu, Activation::Tanh] {
        check(
            &Config {
                activation: act,
                ..small()
            },
            2,
            5,
            3,
            false,
        );
    }
}

#[test]
fn fused_matches_reference_one_frame() {
    check(&small(), 2, 1, 4, false);
}

#[test]
fn fused_matches_reference_wider() {
    let cfg = Config {
        points: 5,
        ..common::widths(&[32, 48], 4, 12, 24, &[40, 20])
    };
    check(&cfg, 4, 20, 5, true);
}

/// `forward_passes` (trunk once, decoder per pass) gives `forward`'s output without dropout
/// and, per generator, `forward`'s with dropout from the same seed: on the rows it is asked
/// for, and the output without dropout on the others. Each generator is left where `forward`
/// leaves it.
#[test]
fn dropout_passes_share_the_trunk() {
    let cfg = Config {
        stacked: 1,
        dropout: 0.3,
        ..small()
    };
    let (_, net) = init_varmap(&cfg, 11).unwrap();
    let (b, t, c) = (3, 6, cfg.channels());
    let mut rng = DropoutRng::new(12);
    let mvals: Vec<f32> = (0..b * t * c)
        .map(|_| (rng.next_f32() < 0.6) as u8 as f32)
        .collect();
    let mask = Tensor::from_vec(mvals, (b, t, c), &Device::Cpu).unwrap();
    let x = random(&mut rng, &[b, t, cfg.position_input()], 1.0);
    let rows: Vec<bool> = (0..b * t).map(|r| r % 4 != 1).collect();
    for pick in [None, Some(&rows[..])] {
        let mut rngs: Vec<DropoutRng> = (0..3).map(|i| DropoutRng::new(40 + i)).collect();
        let outs = net
            .forward_passes(&x, &mask, &mut rngs, pick, None)
            .unwrap();
        assert_eq!(outs.len(), 4);
        let plain = net.forward(&x, &mask, None).unwrap();
        assert!(max_abs(&(&outs[0] - &plain).unwrap()) < 1e-6);
        let ow = cfg.output_dim();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let plain = flat(&plain);
        for (i, out) in outs[1..].iter().enumerate() {
            let mut own = DropoutRng::new(40 + i as u64);
            let want = flat(&net.forward(&x, &mask, Some(&mut own)).unwrap());
            assert_eq!(own.state(), rngs[i].state(), "pass {i}: generator state");
            let got = flat(out);
            let mut moved = 0;
            for r in 0..b * t {
                let asked = pick.is_none_or(|p| p[r]);
                let reference = if asked { &want } else { &plain };
                for k in r * ow..(r + 1) * ow {
                    let d = (got[k] - reference[k]).abs();
                    assert!(d < 1e-5, "pass {i} row {r} value {k}: {d}");
                    moved += (asked && (want[k] - plain[k]).abs() > 1e-4) as usize;
                }
            }
            assert!(moved > 0, "pass {i}: dropout changed nothing");
        }
    }
}

fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max)
}

/// Overlapping windows cut from one clip (`forward_frames`: the per-frame layers once per
/// frame) give `forward`'s output to rounding, and the dropout passes' plain output is the
/// same; rows named the same frame with different inputs are refused. (Same bits at any
/// thread count: the unit test `grouped_inference_is_each_window_alone`.)
#[test]
fn shared_frames_give_the_windows_output() {
    let cfg = Config {
        stacked: 1,
        dropout: 0.3,
        ..small()
    };
    let (vm, net) = init_varmap(&cfg, 21).unwrap();
    let (t, hop, frames) = (6, 4, 19);
    let (xw, c) = (cfg.position_input(), cfg.channels());
    let mut rng = DropoutRng::new(22);
    let clip_x = random(&mut rng, &[frames, xw], 1.0)
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let clip_m: Vec<f32> = (0..frames * c)
        .map(|_| (rng.next_f32() < 0.6) as u8 as f32)
        .collect();
    // Windows every `hop` frames, the last flush with the end, and one repeated.
    let mut starts: Vec<usize> = (0..frames - t).step_by(hop).collect();
    starts.extend([frames - t, 0]);
    let labels: Vec<usize> = starts.iter().flat_map(|&s| s..s + t).collect();
    let b = starts.len();
    let gather = |src: &[f32], w: usize| -> Vec<f32> {
        labels
            .iter()
            .flat_map(|&f| src[f * w..(f + 1) * w].to_vec())
            .collect()
    };
    let x = Tensor::from_vec(gather(&clip_x, xw), (b, t, xw), &Device::Cpu).unwrap();
    let mask = Tensor::from_vec(gather(&clip_m, c), (b, t, c), &Device::Cpu).unwrap();
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let plain = flat(&net.forward(&x, &mask, None).unwrap());
    let shared = flat(&net.forward_frames(&x, &mask, &labels).unwrap());
    let worst = largest_difference(&plain, &shared);
    assert!(
        worst < 1e-5,
        "shared frames off the plain output by {worst}"
    );
    assert!(plain != shared, "the shared path was not taken");
    let mut rngs = [DropoutRng::new(5)];
    let passes = net
        .forward_passes(&x, &mask, &mut rngs, None, Some(&labels))
        .unwrap();
    let pass0 = flat(&passes[0]);
    assert!(pass0.iter().zip(&shared).all(|(a, s)| (a - s).abs() < 1e-6));
    // The last window names frames 0..t again; say one of them is another frame.
    let mut wrong = labels.clone();
    wrong[(b - 1) * t] = frames - 1;
    let err = net
        .forward_frames(&x, &mask, &wrong)
        .unwrap_err()
        .to_string();
    assert!(err.contains("inputs differ"), "{err}");
    let err = net
        .forward_frames(&x, &mask, &labels[1..])
        .unwrap_err()
        .to_string();
    assert!(err.contains("frame labels"), "{err}");
    // The positions' share of q, k and v is kept between calls: a weight changed in place
    // (as training does) must not meet the old share.
    for (name, var) in vm.data().lock().unwrap().iter() {
        if name.contains("k_proj.weight") {
            var.set(&random(&mut rng, var.dims(), 0.5)).unwrap();
        }
    }
    let plain = flat(&net.forward(&x, &mask, None).unwrap());
    let again = flat(&net.forward_frames(&x, &mask, &labels).unwrap());
    assert!(
        again != shared,
        "the changed weight did not reach the output"
    );
    let worst = largest_difference(&plain, &again);
    assert!(
        worst < 1e-5,
        "after the change: shared frames off by {worst}"
    );
}
