//! The custom-op BiLSTM against the step loop of candle ops: same weights, same input; outputs
//! and the gradients of every weight and of the input must agree.

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use mab_model::bilstm::BiLstm;
use mab_model::network::DropoutRng;

fn random(rng: &mut DropoutRng, shape: &[usize], scale: f32) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| (2.0 * rng.next_f32() - 1.0) * scale)
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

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

fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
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
    let diff = max_abs(&(&fast - &slow).unwrap());
    assert!(diff < 1e-5, "outputs differ by {diff} (B={b} T={t})");
    // Not a trivially small output: the check would pass on zeros otherwise.
    assert!(max_abs(&slow) > 0.05);

    let g_fast = (&fast * &probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g_slow = (&slow * &probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let mut vars: Vec<(String, Tensor)> = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.push(("input".into(), x.as_tensor().clone()));
    assert_eq!(vars.len(), 9);
    for (name, var) in &vars {
        let a = g_fast
            .get(var)
            .unwrap_or_else(|| panic!("no fast gradient for {name}"));
        let r = g_slow
            .get(var)
            .unwrap_or_else(|| panic!("no reference gradient for {name}"));
        assert_eq!(a.dims(), var.dims(), "{name}");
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
