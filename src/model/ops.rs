//! Ops that exist twice in candle 0.11: a fused kernel that records no backward pass, and a
//! composed one that autograd can differentiate. The fused kernels silently cut the graph
//! (candle issues #2168, #3569, #3568), so training takes our own differentiable kernels
//! ([`fused`](super::fused)) on the CPU and the composed ops elsewhere.

use super::fused;
use candle_core::{Device, Result, Tensor, D};
use std::sync::atomic::{AtomicBool, Ordering};

/// Whether a forward pass must be differentiable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    /// Fused kernels; no gradients flow through norms, softmax or RoPE.
    #[default]
    Infer,
    /// Differentiable ops only (fused on the CPU, composed elsewhere), so every parameter
    /// upstream of the loss gets a gradient.
    Train,
}

pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64, mode: Mode) -> Result<Tensor> {
    match mode {
        Mode::Infer => candle_nn::ops::rms_norm(&x.contiguous()?, weight, eps as f32),
        Mode::Train if fuse(mode, x) => fused::rms_norm(x, weight, eps as f32),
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

/// `softmax(q k^T * scale) v` for `q` of `(b, h, t, d)` and `k`, `v` of `(b, kv, s, d)`, `h` a
/// multiple of `kv` (grouped-query attention: query head `i` reads kv head `i / (h / kv)`).
/// With `causal = Some(past)` the `t` queries sit at positions `past..past + t` and query `i`
/// sees keys `0..=past + i` only. The fused kernel serves inference too: one task per head
/// beats candle's batched matmul, which runs the heads' small GEMMs one after another, and
/// it never writes the `(b, h, t, s)` scores out (measured on the vision forward,
/// docs/train-bench.md).
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: Option<usize>,
    mode: Mode,
) -> Result<Tensor> {
    if FUSED.load(Ordering::Relaxed) && fused::supported(q) {
        return fused::attention(q, k, v, scale as f32, causal);
    }
    composed_attention(q, k, v, scale, causal, mode)
}

/// [`attention`] from candle's ops: other devices, and the reference the fused kernel is
/// tested against.
pub(crate) fn composed_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    causal: Option<usize>,
    mode: Mode,
) -> Result<Tensor> {
    let rep = q.dim(1)? / k.dim(1)?;
    let k = repeat_kv(k, rep)?.contiguous()?;
    let v = repeat_kv(v, rep)?.contiguous()?;
    let mut s = (q.matmul(&k.t()?)? * scale)?;
    if let Some(past) = causal {
        let t = s.dim(D::Minus2)?;
        if t > 1 {
            s = s.broadcast_add(&causal_mask(t, past, s.device())?)?;
        }
    }
    let p = match mode {
        Mode::Infer => candle_nn::ops::softmax_last_dim(&s)?,
        Mode::Train => candle_nn::ops::softmax(&s, D::Minus1)?,
    };
    p.matmul(&v)
}

/// Repeat each kv head `n` times along the head axis (HF `repeat_kv`: head h uses kv h / n).
fn repeat_kv(x: &Tensor, n: usize) -> Result<Tensor> {
    if n == 1 {
        return Ok(x.clone());
    }
    let (b, kv, t, d) = x.dims4()?;
    x.unsqueeze(2)?
        .expand((b, kv, n, t, d))?
        .reshape((b, kv * n, t, d))
}

/// (t, past + t) additive mask: query i (at position past + i) sees keys 0..=past + i.
fn causal_mask(t: usize, past: usize, dev: &Device) -> Result<Tensor> {
    let mask: Vec<f32> = (0..t)
        .flat_map(|i| {
            (0..past + t).map(move |j| if j > past + i { f32::NEG_INFINITY } else { 0.0 })
        })
        .collect();
    Tensor::from_vec(mask, (t, past + t), dev)
}

/// SwiGLU's `silu(g) * u`.
pub fn silu_mul(g: &Tensor, u: &Tensor, mode: Mode) -> Result<Tensor> {
    match mode {
        _ if fuse(mode, g) => fused::silu_mul(g, u),
        _ => g.silu()? * u,
    }
}

/// Rotate-half RoPE on `(batch, heads, seq, head_dim)`; `cos`/`sin` are `(seq, head_dim/2)`.
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor, mode: Mode) -> Result<Tensor> {
    match mode {
        Mode::Infer => candle_nn::rotary_emb::rope(&x.contiguous()?, cos, sin),
        Mode::Train if fuse(mode, x) => fused::rope(x, cos, sin),
        Mode::Train => candle_nn::rotary_emb::rope_slow(x, cos, sin),
    }
}

/// `x @ w.T (+ b)` for `x` of any rank >= 2 (flattened to 2-D so the GEMM is not broadcast).
/// A frozen `w` (no Var upstream) goes through [`FrozenMatmul`], so training pays for the
/// input gradient only.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    on_rows(x, w, b, |x2| {
        let frozen = FROZEN_MATMUL.load(Ordering::Relaxed);
        if frozen && !w.track_op() && x2.track_op() && x2.device().is_cpu() {
            x2.apply_op2(&w.t()?, FrozenMatmul)
        } else {
            x2.matmul(&w.t()?)
        }
    })
}

/// `f(x as (rows, in))` plus the bias, back in `x`'s leading shape with `w`'s `out` columns.
fn on_rows(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    f: impl FnOnce(&Tensor) -> Result<Tensor>,
) -> Result<Tensor> {
    let mut dims = x.dims().to_vec();
    let in_dim = *dims.last().expect("rank >= 1");
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let y = f(&x.reshape((rows, in_dim))?)?;
    let y = match b {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    *dims.last_mut().expect("rank >= 1") = w.dim(0)?;
    y.reshape(dims)
}

/// Which of our own training kernels are on: [`FrozenMatmul`] and the [`fused`] ops. Both are
/// on by default; `bench-train --compare-composed` switches them off to time candle's composed
/// step in the same run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Kernels {
    pub frozen_matmul: bool,
    pub fused: bool,
}

/// A frozen projection with its LoRA delta: `x @ w.T + scale * h @ up.T (+ b)` for `x` of any
/// rank >= 2, `h` the adapter's rank-r activations of the same leading shape and `up` (out, r).
/// Fused on the CPU for a frozen `w` (see [`fused::lora_linear`]), composed otherwise.
pub fn lora_linear(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    h: &Tensor,
    up: &Tensor,
    scale: f64,
) -> Result<Tensor> {
    if !(FUSED.load(Ordering::Relaxed) && fused::supported(x) && !w.track_op()) {
        let delta = linear(h, up, None)?;
        let delta = if scale == 1.0 {
            delta
        } else {
            (delta * scale)?
        };
        return linear(x, w, b)? + delta;
    }
    on_rows(x, w, b, |x2| {
        let h2 = h.reshape((x2.dim(0)?, h.dim(D::Minus1)?))?;
        fused::lora_linear(x2, w, &h2, up, scale as f32)
    })
}

static FROZEN_MATMUL: AtomicBool = AtomicBool::new(true);
static FUSED: AtomicBool = AtomicBool::new(true);

pub fn set_kernels(k: Kernels) {
    FROZEN_MATMUL.store(k.frozen_matmul, Ordering::Relaxed);
    FUSED.store(k.fused, Ordering::Relaxed);
}

/// Training takes the fused kernel for `x`: switched on, and a CPU f32 tensor.
fn fuse(mode: Mode, x: &Tensor) -> bool {
    mode == Mode::Train && FUSED.load(Ordering::Relaxed) && fused::supported(x)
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
                "attention",
                // Inference is the composed reference here: the fused kernel serves both modes.
                Box::new(|m| {
                    let x = x.as_tensor();
                    let (k, v) = (&(x * 0.5).unwrap(), &x.cos().unwrap());
                    match m {
                        Mode::Infer => composed_attention(x, k, v, 0.5, Some(0), m),
                        Mode::Train => attention(x, k, v, 0.5, Some(0), m),
                    }
                    .unwrap()
                }),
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
