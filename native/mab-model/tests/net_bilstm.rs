//! The custom-op BiLSTM against the step loop of candle ops: same weights, same input; outputs
//! and the gradients of every weight and of the input must agree.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use mab_model::bilstm::BiLstm;
use mab_model::network::DropoutRng;

mod common;
use common::{max_abs, random};

fn layer(input: usize, hidden: usize, seed: u64) -> (VarMap, BiLstm) {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let lstm = BiLstm::new(input, hidden, vb.pp("bilstm")).unwrap();
    let mut rng = DropoutRng::new(seed);
    for (_, var) in vm.data().lock().unwrap().iter() {
        // Larger than the default init so the gates leave their linear range.
        var.set(&random(&mut rng, var.dims(), 0.6)).unwrap();
    }
    (vm, lstm)
}

fn check(b: usize, t: usize, input: usize, hidden: usize, seed: u64) {
    let (vm, lstm) = layer(input, hidden, seed);
    let mut rng = DropoutRng::new(seed + 1);
    let x = Var::from_tensor(&random(&mut rng, &[b, t, input], 1.5)).unwrap();
    // A random linear functional of the output, so every output entry gets its own gradient.
    let probe = random(&mut rng, &[b, t, 2 * hidden], 1.0);

    let fast = lstm.forward(x.as_tensor()).unwrap();
    let slow = lstm.forward_reference(x.as_tensor()).unwrap();
    assert_eq!(fast.dims(), &[b, t, 2 * hidden]);
    common::assert_outputs_agree(&fast, &slow, &format!("B={b} T={t}"));

    let g_fast = common::gradients(&fast, &probe);
    let g_slow = common::gradients(&slow, &probe);
    let mut vars = common::sorted_variables(&vm);
    vars.push(("input".into(), x.as_tensor().clone()));
    assert_eq!(vars.len(), 9);
    for (name, var) in &vars {
        let (a, r) = common::gradient_pair(&g_fast, &g_slow, name, var);
        let scale = max_abs(r);
        if t == 1 && name.ends_with("w_hh") {
            // One frame: the recurrent weights only ever meet the zero initial state.
            assert_eq!(max_abs(a), 0.0, "{name}");
            continue;
        }
        assert!(scale > 1e-3, "{name}: reference gradient is ~0 ({scale})");
        let err = max_abs(&(a - r).unwrap()) / scale;
        assert!(
            err < 1e-4,
            "{name}: relative gradient error {err} (B={b} T={t})"
        );
    }
}

#[test]
fn custom_op_matches_reference_small() {
    check(3, 7, 5, 4, 11);
}

#[test]
fn custom_op_matches_reference_one_frame() {
    check(2, 1, 3, 2, 12);
}

#[test]
fn custom_op_matches_reference_larger() {
    check(4, 33, 16, 32, 13);
}

/// The backward direction really runs from the end: changing only the last frame changes the
/// backward half of the first frame's output and leaves its forward half alone.
#[test]
fn directions_see_the_right_context() {
    let (_, lstm) = layer(3, 4, 21);
    let mut rng = DropoutRng::new(22);
    let x = random(&mut rng, &[1, 6, 3], 1.0);
    let mut v = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for e in &mut v[15..18] {
        *e += 1.0;
    }
    let x2 = Tensor::from_vec(v, (1, 6, 3), &Device::Cpu).unwrap();
    let a = lstm.forward(&x).unwrap().get(0).unwrap().get(0).unwrap();
    let b = lstm.forward(&x2).unwrap().get(0).unwrap().get(0).unwrap();
    let d = (&a - &b).unwrap().abs().unwrap().to_vec1::<f32>().unwrap();
    assert!(
        d[..4].iter().all(|&e| e == 0.0),
        "forward half moved: {d:?}"
    );
    assert!(
        d[4..].iter().any(|&e| e > 1e-4),
        "backward half did not move: {d:?}"
    );
}

#[test]
fn wrong_input_width_is_an_error() {
    let (_, lstm) = layer(3, 4, 31);
    let x = Tensor::zeros((1, 5, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(lstm.forward(&x).is_err());
    assert!(lstm.forward_reference(&x).is_err());
}
