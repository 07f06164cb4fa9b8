//! Ops that exist twice in candle 0.11: a fused kernel that records no backward pass, and a
//! composed one that autograd can differentiate. The fused kernels silently cut the graph
//! (candle issues #2168, #3569, #3568), so training must use the composed ones.

use candle_core::{Result, Tensor, D};

/// Whether a forward pass must be differentiable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Fused kernels; no gradients flow through norms, softmax or RoPE.
    #[default]
    Infer,
    /// Composed ops only, so every parameter upstream of the loss gets a gradient.
    Train,
}

pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64, mode: Mode) -> Result<Tensor> {
    match mode {
        Mode::Infer => candle_nn::ops::rms_norm(&x.contiguous()?, weight, eps as f32),
        Mode::Train => candle_nn::ops::rms_norm_slow(x, weight, eps as f32),
    }
}

pub fn layer_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    mode: Mode,
) -> Result<Tensor> {
    match mode {
        Mode::Infer => candle_nn::ops::layer_norm(&x.contiguous()?, weight, bias, eps as f32),
        Mode::Train => candle_nn::ops::layer_norm_slow(x, weight, bias, eps as f32),
    }
}

pub fn softmax_last_dim(x: &Tensor, mode: Mode) -> Result<Tensor> {
    match mode {
        Mode::Infer => candle_nn::ops::softmax_last_dim(x),
        Mode::Train => candle_nn::ops::softmax(x, D::Minus1),
    }
}

/// Rotate-half RoPE on `(batch, heads, seq, head_dim)`; `cos`/`sin` are `(seq, head_dim/2)`.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor, mode: Mode) -> Result<Tensor> {
    match mode {
        Mode::Infer => candle_nn::rotary_emb::rope(&x.contiguous()?, cos, sin),
        Mode::Train => candle_nn::rotary_emb::rope_slow(x, cos, sin),
    }
}

/// `x @ w.T (+ b)` for `x` of any rank >= 2 (flattened to 2-D so the GEMM is not broadcast).
/// A frozen `w` (no Var upstream) goes through [`FrozenMatmul`], so training pays for the
/// input gradient only.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let in_dim = *dims.last().expect("rank >= 1");
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let x2 = x.reshape((rows, in_dim))?;
    let frozen = FROZEN_MATMUL.load(std::sync::atomic::Ordering::Relaxed);
    let y = if frozen && !w.track_op() && x2.track_op() && x2.device().is_cpu() {
        x2.apply_op2(&w.t()?, FrozenMatmul)?
    } else {
        x2.matmul(&w.t()?)?
    };
    let y = match b {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    let mut out_dims = dims;
    *out_dims.last_mut().expect("rank >= 1") = w.dim(0)?;
    y.reshape(out_dims)
}

static FROZEN_MATMUL: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Switches [`FrozenMatmul`] off (candle's composed matmul for every weight), so `bench-train`
/// can time the step both ways in one run. On by default.
pub fn set_frozen_matmul(enabled: bool) {
    FROZEN_MATMUL.store(enabled, std::sync::atomic::Ordering::Relaxed);
}

/// `x @ wt` for 2-D `x` and a frozen (untracked) `wt`, whose backward returns the input
/// gradient only. candle's own matmul backward always computes `x.T @ grad` for both operands
/// (backprop.rs, `Op::Matmul`), a full GEMM per frozen projection whose result is dropped.
/// Forward and input gradient are the very kernels `Tensor::matmul` and its backward run.
struct FrozenMatmul;

impl candle_core::CustomOp2 for FrozenMatmul {
    fn name(&self) -> &'static str {
        "frozen-matmul"
    }

    fn cpu_fwd(
        &self,
        x: &candle_core::CpuStorage,
        xl: &candle_core::Layout,
        wt: &candle_core::CpuStorage,
        wl: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        use candle_core::backend::BackendStorage;
        let (m, k) = xl.shape().dims2()?;
        let (k2, n) = wl.shape().dims2()?;
        if k != k2 {
            candle_core::bail!("frozen-matmul: x is {m}x{k} but w.T is {k2}x{n}");
        }
        Ok((x.matmul(wt, (1, m, n, k), xl, wl)?, (m, n).into()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        wt: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad.matmul(&wt.t()?)?), None))
    }
}

/// Test helper: `t` received a gradient with a non-zero entry.
#[cfg(test)]
pub(crate) fn assert_has_gradient(
    grads: &candle_core::backprop::GradStore,
    t: &Tensor,
    name: &str,
) {
    let g = grads
        .get(t)
        .unwrap_or_else(|| panic!("{name}: no gradient"));
    let norm = g
        .abs()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(norm > 0.0, "{name}: zero gradient");
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn frozen_linear_gives_the_composed_output_and_input_gradient_and_no_weight_gradient() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 3, 16), &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1.0, (24, 16), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 24, &dev).unwrap();
        // Upstream of x a Var, downstream a non-trivial loss, so the gradient has structure.
        let weights = Tensor::randn(0f32, 1.0, (2, 3, 24), &dev).unwrap();
        let run = |y: Tensor| {
            let loss = (y.tanh().unwrap() * &weights).unwrap().sum_all().unwrap();
            (y, loss.backward().unwrap())
        };
        let (y_frozen, g_frozen) = run(linear(x.as_tensor(), &w, Some(&b)).unwrap());
        // The composed reference: the same graph with w tracked (a Var), as before the op.
        let wv = Var::from_tensor(&w).unwrap();
        let (y_ref, g_ref) = run(linear(x.as_tensor(), wv.as_tensor(), Some(&b)).unwrap());
        let bits = |t: &Tensor| -> Vec<u32> {
            t.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        assert_eq!(bits(&y_frozen), bits(&y_ref), "forward");
        assert_has_gradient(&g_frozen, x.as_tensor(), "x");
        assert_eq!(
            bits(g_frozen.get(x.as_tensor()).unwrap()),
            bits(g_ref.get(x.as_tensor()).unwrap()),
            "input gradient"
        );
        assert!(g_frozen.get(&w).is_none(), "a frozen weight got a gradient");
        assert_has_gradient(&g_ref, wv.as_tensor(), "w (tracked)");
        // A Var weight still takes the composed path and gets its gradient.
        let (_, g) = run(linear(x.as_tensor(), wv.as_tensor(), None).unwrap());
        assert_has_gradient(&g, wv.as_tensor(), "w");
    }

    fn close(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn train_and_infer_ops_agree_and_train_ops_have_gradients() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (1, 2, 5, 8), &dev).unwrap()).unwrap();
        let w = Tensor::randn(1f32, 0.1, 8, &dev).unwrap();
        let b = Tensor::randn(0f32, 0.1, 8, &dev).unwrap();
        let cos = Tensor::randn(0f32, 1.0, (5, 4), &dev).unwrap();
        let sin = Tensor::randn(0f32, 1.0, (5, 4), &dev).unwrap();
        type Op<'a> = Box<dyn Fn(Mode) -> Tensor + 'a>;
        let ops: Vec<(&str, Op)> = vec![
            (
                "rms",
                Box::new(|m| rms_norm(x.as_tensor(), &w, 1e-5, m).unwrap()),
            ),
            (
                "ln",
                Box::new(|m| layer_norm(x.as_tensor(), &w, &b, 1e-6, m).unwrap()),
            ),
            (
                "softmax",
                Box::new(|m| softmax_last_dim(x.as_tensor(), m).unwrap()),
            ),
            (
                "rope",
                Box::new(|m| rope(x.as_tensor(), &cos, &sin, m).unwrap()),
            ),
        ];
        for (name, op) in ops {
            let (fast, slow) = (op(Mode::Infer), op(Mode::Train));
            assert!(
                close(&fast, &slow) < 1e-5,
                "{name}: fused and composed differ"
            );
            // A weighted sum, so softmax's gradient is not identically zero.
            let weights = Tensor::arange(0f32, slow.elem_count() as f32, &dev)
                .unwrap()
                .reshape(slow.shape())
                .unwrap();
            let grads = (slow * weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            assert_has_gradient(&grads, x.as_tensor(), name);
        }
    }
}
