use super::*;
use candle_core::{Device, Var};

/// Max |a - b| / (1 + max |b|): relative to the reference's scale.
fn rel(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b).unwrap().abs().unwrap().flatten_all().unwrap();
    let m = b.abs().unwrap().flatten_all().unwrap();
    let d = d.max(0).unwrap().to_scalar::<f32>().unwrap();
    d / (1.0 + m.max(0).unwrap().to_scalar::<f32>().unwrap())
}

fn randn(shape: &[usize], mean: f32) -> Tensor {
    Tensor::randn(mean, 1f32, shape, &Device::Cpu).unwrap()
}

/// Runs `f` on Vars made from `inputs` under a loss with structure (a weighted sum through
/// tanh), returning the output and each input's gradient.
fn value_and_grads(inputs: &[Tensor], f: &dyn Fn(&[Tensor]) -> Tensor) -> (Tensor, Vec<Tensor>) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let y = f(&ts);
    let weights = Tensor::arange(0f32, y.elem_count() as f32, &Device::Cpu)
        .unwrap()
        .reshape(y.shape())
        .unwrap()
        .affine(0.01, -0.3)
        .unwrap();
    let loss = (y.tanh().unwrap() * weights).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    let gs = ts
        .iter()
        .map(|t| grads.get(t).expect("no gradient").clone())
        .collect();
    (y, gs)
}

fn check(
    name: &str,
    inputs: &[Tensor],
    fused: &dyn Fn(&[Tensor]) -> Tensor,
    composed: &dyn Fn(&[Tensor]) -> Tensor,
) {
    let (yf, gf) = value_and_grads(inputs, fused);
    let (yc, gc) = value_and_grads(inputs, composed);
    assert_eq!(yf.dims(), yc.dims(), "{name}: shape");
    let e = rel(&yf, &yc);
    assert!(e < 1e-6, "{name}: forward differs by {e}");
    for (i, (a, b)) in gf.iter().zip(&gc).enumerate() {
        let e = rel(a, b);
        assert!(e < 1e-6, "{name}: gradient of input {i} differs by {e}");
        assert!(
            b.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        );
    }
}

#[test]
fn rms_norm_matches_the_composed_op_with_gradients_for_x_and_w() {
    // 300 rows: more than one rayon task, and rows of an odd length.
    let (x, w) = (randn(&[3, 100, 37], 0.2), randn(&[37], 1.0));
    check(
        "rms_norm",
        &[x, w],
        &|t| rms_norm(&t[0], &t[1], 1e-5).unwrap(),
        &|t| candle_nn::ops::rms_norm_slow(&t[0], &t[1], 1e-5).unwrap(),
    );
}

#[test]
fn rope_matches_rope_slow_and_its_backward_is_the_inverse_rotation() {
    let x = randn(&[2, 3, 7, 8], 0.0);
    let (cos, sin) = (randn(&[7, 4], 0.0), randn(&[7, 4], 0.0));
    check("rope", &[x], &|t| rope(&t[0], &cos, &sin).unwrap(), &|t| {
        candle_nn::rotary_emb::rope_slow(&t[0], &cos, &sin).unwrap()
    });
}

#[test]
fn silu_mul_matches_silu_times_u_with_both_gradients() {
    let (g, u) = (randn(&[4, 50, 96], 0.0), randn(&[4, 50, 96], 0.5));
    check(
        "silu_mul",
        &[g, u],
        &|t| silu_mul(&t[0], &t[1]).unwrap(),
        &|t| (t[0].silu().unwrap() * &t[1]).unwrap(),
    );
}

#[test]
fn attention_matches_the_composed_heads_with_gradients_for_q_k_and_v() {
    use crate::model::ops::{composed_attention, Mode};
    // Grouped heads (6 query heads over 2 kv heads), two sequences, 2 cached positions.
    let (b, h, kv, t, past, d) = (2, 6, 2, 5, 2, 8);
    let s = past + t;
    let q = randn(&[b, h, t, d], 0.0);
    let (k, v) = (randn(&[b, kv, s, d], 0.1), randn(&[b, kv, s, d], -0.2));
    for causal in [Some(past), None] {
        check(
            &format!("attention, causal {causal:?}"),
            &[q.clone(), k.clone(), v.clone()],
            &|v_| attention(&v_[0], &v_[1], &v_[2], 0.3, causal).unwrap(),
            &|v_| composed_attention(&v_[0], &v_[1], &v_[2], 0.3, causal, Mode::Train).unwrap(),
        );
    }
}

#[test]
fn lora_linear_gradients_record_no_graph() {
    let v = |t: Tensor| Var::from_tensor(&t).unwrap();
    let (x, h, up) = (
        v(randn(&[5, 6], 0.0)),
        v(randn(&[5, 2], 0.0)),
        v(randn(&[3, 2], 0.0)),
    );
    let y = lora_linear(&x, &randn(&[3, 6], 0.0), &h, &up, 1.0).unwrap();
    let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    for t in [&x, &h, &up] {
        assert!(
            !grads.get(t).unwrap().track_op(),
            "a gradient keeps its graph"
        );
    }
}

#[test]
fn lora_linear_matches_the_composed_projection_with_gradients_for_x_h_and_up() {
    let (x, h, up) = (
        randn(&[37, 24], 0.0),
        randn(&[37, 4], 0.3),
        randn(&[16, 4], -0.1),
    );
    let w = randn(&[16, 24], 0.0);
    for scale in [1.0, 2.5] {
        check(
            "lora_linear",
            &[x.clone(), h.clone(), up.clone()],
            &|t| lora_linear(&t[0], &w, &t[1], &t[2], scale as f32).unwrap(),
            &|t| {
                let delta = (t[1].matmul(&t[2].t().unwrap()).unwrap() * scale).unwrap();
                (t[0].matmul(&w.t().unwrap()).unwrap() + delta).unwrap()
            },
        );
    }
}

#[test]
fn bad_inputs_are_refused_with_the_op_name() {
    let x = randn(&[2, 3, 4], 0.0);
    let e = rms_norm(&x, &randn(&[5], 0.0), 1e-5)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("fused-rms-norm") && e.contains("weight has 5"),
        "{e}"
    );
    let e = rope(&x, &randn(&[3, 2], 0.0), &randn(&[3, 2], 0.0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("fused-rope"), "{e}");
    let e = silu_mul(&x, &randn(&[2, 3, 5], 0.0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("differ"), "{e}");
    let f64x = x.to_dtype(candle_core::DType::F64).unwrap();
    assert!(!supported(&f64x));
    let f64w = randn(&[4], 1.0).to_dtype(candle_core::DType::F64).unwrap();
    let e = rms_norm(&f64x, &f64w, 1e-5).unwrap_err().to_string();
    assert!(e.contains("f32 only"), "{e}");
    let q = randn(&[1, 3, 4, 8], 0.0);
    let kv = randn(&[1, 2, 4, 8], 0.0);
    let e = attention(&q, &kv, &kv, 1.0, None).unwrap_err().to_string();
    assert!(
        e.contains("fused-attention") && e.contains("does not fit"),
        "{e}"
    );
}
