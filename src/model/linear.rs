//! A projection as the model holds it: frozen weight and bias, and optionally the LoRA adapter
//! trained on top of it (`x W^T + b + (alpha/r) B A dropout(x)`), with the adapter's seeded
//! dropout. Every block (vision, connector, text) is built from these; `lora` attaches and
//! saves the adapters.

use super::ops;
use candle_core::{Result, Tensor, Var};
use candle_nn::VarBuilder;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::sync::{Arc, Mutex};

/// A linear projection of the model.
pub(crate) struct LinearW {
    pub w: Tensor,
    pub b: Option<Tensor>,
    /// A LoRA adapter added to the frozen projection (see [`super::lora`]).
    pub lora: Option<LoraLayer>,
}

impl LinearW {
    pub fn load(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        let w = vb.get((out_dim, in_dim), "weight")?;
        let b = if bias {
            Some(vb.get(out_dim, "bias")?)
        } else {
            None
        };
        Ok(Self { w, b, lora: None })
    }
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.lora {
            Some(l) => l.apply(x, &self.w, self.b.as_ref()),
            None => ops::linear(x, &self.w, self.b.as_ref()),
        }
    }
}

/// Dropout on the adapter input. Active only while the adapter is in training mode; the mask
/// comes from the adapter's own seeded stream (candle's CPU RNG cannot be seeded).
pub(crate) struct Dropout {
    pub(super) p: f32,
    pub(super) rng: Mutex<Option<ChaCha8Rng>>,
}

impl Dropout {
    pub(super) fn apply(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if self.p <= 0.0 {
            return Ok(x.clone());
        }
        let mut guard = self.rng.lock().expect("dropout rng poisoned");
        let Some(rng) = guard.as_mut() else {
            return Ok(x.clone());
        };
        let mask = Tensor::from_vec(self.mask(rng, x.elem_count()), x.shape(), x.device())?;
        x * mask.to_dtype(x.dtype())?
    }

    /// The next `n` mask entries of `rng`'s stream, drawn in parallel: each chunk's copy of the
    /// stream starts at its own word (one `u32` per `f32` draw), so the mask is the one a
    /// single sequential pass draws, on any thread count, and `rng` ends where that pass would.
    pub(super) fn mask(&self, rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        const CHUNK: usize = 1 << 15;
        let (p, keep) = (self.p, 1.0 / (1.0 - self.p));
        let (start, base) = (rng.get_word_pos(), rng.clone());
        let mut mask = vec![0f32; n];
        mask.par_chunks_mut(CHUNK).enumerate().for_each(|(c, m)| {
            let mut r = base.clone();
            r.set_word_pos(start + (c * CHUNK) as u128);
            for v in m {
                *v = if r.random::<f32>() < p { 0.0 } else { keep };
            }
        });
        rng.set_word_pos(start + n as u128);
        mask
    }
}

/// The adapter of one projection, attached to its `LinearW`.
pub(crate) struct LoraLayer {
    pub(super) a: Var,
    pub(super) b: Var,
    pub(super) scale: f64,
    pub(super) dropout: Arc<Dropout>,
}

impl LoraLayer {
    /// The adapted projection `x @ w.T (+ b) + (alpha/r) B(A(dropout(x)))`, for `x` of any
    /// rank >= 2.
    pub fn apply(&self, x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let h = ops::linear(&self.dropout.apply(x)?, self.a.as_tensor(), None)?;
        ops::lora_linear(x, w, b, &h, self.b.as_tensor(), self.scale)
    }
}
