//! The Llama text model (`model.text_model.*`) with an untied or tied `lm_head`.

use super::config::TextConfig;
use super::linear::LinearW;
use super::ops::{self, Mode};
use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;

/// Per-layer key/value cache for incremental decoding.
#[derive(Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor, Tensor)>>,
}

impl KvCache {
    pub fn new(n_layers: usize) -> Self {
        Self {
            layers: vec![None; n_layers],
        }
    }
    /// Number of positions already cached.
    pub fn len(&self) -> usize {
        self.layers
            .first()
            .and_then(|l| l.as_ref())
            .map_or(0, |(k, _)| k.dim(2).unwrap_or(0))
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

struct Attention {
    q: LinearW,
    k: LinearW,
    v: LinearW,
    o: LinearW,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

struct Mlp {
    gate: LinearW,
    up: LinearW,
    down: LinearW,
}

struct Layer {
    input_norm: Tensor,
    attn: Attention,
    post_norm: Tensor,
    mlp: Mlp,
}

pub struct TextModel {
    embed: Tensor,
    layers: Vec<Layer>,
    norm: Tensor,
    /// A projection like the others, so LoRA can target `lm_head` (as PEFT can).
    lm_head: LinearW,
    inv_freq: Vec<f32>,
    cfg: TextConfig,
}

impl Layer {
    fn load(vb: VarBuilder, c: &TextConfig) -> Result<Self> {
        let (h, i, hd) = (c.hidden_size, c.intermediate_size, c.head_dim());
        let (nh, nkv) = (c.num_attention_heads, c.num_kv_heads());
        let a = vb.pp("self_attn");
        let m = vb.pp("mlp");
        let ab = c.attention_bias;
        let mb = c.mlp_bias;
        Ok(Self {
            input_norm: vb.pp("input_layernorm").get(h, "weight")?,
            attn: Attention {
                q: LinearW::load(a.pp("q_proj"), h, nh * hd, ab)?,
                k: LinearW::load(a.pp("k_proj"), h, nkv * hd, ab)?,
                v: LinearW::load(a.pp("v_proj"), h, nkv * hd, ab)?,
                o: LinearW::load(a.pp("o_proj"), nh * hd, h, ab)?,
                heads: nh,
                kv_heads: nkv,
                head_dim: hd,
            },
            post_norm: vb.pp("post_attention_layernorm").get(h, "weight")?,
            mlp: Mlp {
                gate: LinearW::load(m.pp("gate_proj"), h, i, mb)?,
                up: LinearW::load(m.pp("up_proj"), h, i, mb)?,
                down: LinearW::load(m.pp("down_proj"), i, h, mb)?,
            },
        })
    }
}

impl Attention {
    fn forward(
        &self,
        x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        cache: &mut Option<(Tensor, Tensor)>,
        mode: Mode,
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let hd = self.head_dim;
        let split = |y: Tensor, n: usize| -> Result<Tensor> {
            y.reshape((b, t, n, hd))?.transpose(1, 2)?.contiguous()
        };
        let q = split(self.q.forward(x)?, self.heads)?;
        let k = split(self.k.forward(x)?, self.kv_heads)?;
        let v = split(self.v.forward(x)?, self.kv_heads)?;
        let q = ops::rope(&q, cos, sin, mode)?;
        let k = ops::rope(&k, cos, sin, mode)?;
        let (k, v) = match cache.take() {
            Some((pk, pv)) => (Tensor::cat(&[&pk, &k], 2)?, Tensor::cat(&[&pv, &v], 2)?),
            None => (k, v),
        };
        *cache = Some((k.clone(), v.clone()));
        let past = k.dim(2)? - t;
        let o = ops::attention(&q, &k, &v, (hd as f64).powf(-0.5), Some(past), mode)?
            .transpose(1, 2)?
            .reshape((b, t, self.heads * hd))?;
        self.o.forward(&o)
    }
}

impl TextModel {
    /// `vb` is rooted at the checkpoint root (so `model.text_model.*` and `lm_head.*`).
    pub fn load(vb: VarBuilder, c: &TextConfig) -> Result<Self> {
        let tm = vb.pp("model").pp("text_model");
        let embed = tm
            .pp("embed_tokens")
            .get((c.vocab_size, c.hidden_size), "weight")?;
        let layers = (0..c.num_hidden_layers)
            .map(|i| Layer::load(tm.pp("layers").pp(i), c))
            .collect::<Result<Vec<_>>>()?;
        let lm_head = if c.tie_word_embeddings {
            LinearW {
                w: embed.clone(),
                b: None,
                lora: None,
            }
        } else {
            LinearW::load(vb.pp("lm_head"), c.hidden_size, c.vocab_size, false)?
        };
        let hd = c.head_dim();
        // transformers computes inv_freq in float32: 1 / theta ** (arange(0, hd, 2) / hd).
        let theta = c.rope_theta as f32;
        let inv_freq = (0..hd)
            .step_by(2)
            .map(|i| 1.0 / theta.powf(i as f32 / hd as f32))
            .collect();
        Ok(Self {
            embed,
            layers,
            norm: tm.pp("norm").get(c.hidden_size, "weight")?,
            lm_head,
            inv_freq,
            cfg: c.clone(),
        })
    }

    pub fn config(&self) -> &TextConfig {
        &self.cfg
    }

    pub fn new_cache(&self) -> KvCache {
        KvCache::new(self.layers.len())
    }

    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let (b, t) = ids.dims2()?;
        self.embed
            .index_select(&ids.flatten_all()?, 0)?
            .reshape((b, t, self.cfg.hidden_size))
    }

    fn rope_tables(&self, start: usize, t: usize, dev: &Device) -> Result<(Tensor, Tensor)> {
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(t * half);
        let mut sin = Vec::with_capacity(t * half);
        for p in start..start + t {
            for &f in &self.inv_freq {
                let a = p as f32 * f;
                cos.push(a.cos());
                sin.push(a.sin());
            }
        }
        Ok((
            Tensor::from_vec(cos, (t, half), dev)?,
            Tensor::from_vec(sin, (t, half), dev)?,
        ))
    }

    /// Final-norm hidden states (b, t, hidden) for `embeds` at positions cache.len().. .
    pub fn forward_embeds(
        &self,
        embeds: &Tensor,
        cache: &mut KvCache,
        mode: Mode,
    ) -> Result<Tensor> {
        let (_, t, _) = embeds.dims3()?;
        let (cos, sin) = self.rope_tables(cache.len(), t, embeds.device())?;
        let eps = self.cfg.rms_norm_eps;
        let mut x = embeds.clone();
        for (l, slot) in self.layers.iter().zip(cache.layers.iter_mut()) {
            let a = ops::rms_norm(&x, &l.input_norm, eps, mode)?;
            x = (x + l.attn.forward(&a, &cos, &sin, slot, mode)?)?;
            let m = ops::rms_norm(&x, &l.post_norm, eps, mode)?;
            let g = l.mlp.gate.forward(&m)?;
            let u = l.mlp.up.forward(&m)?;
            x = (x + l.mlp.down.forward(&ops::silu_mul(&g, &u, mode)?)?)?;
        }
        ops::rms_norm(&x, &self.norm, eps, mode)
    }

    /// Logits for hidden states of any leading shape.
    pub fn logits(&self, hidden: &Tensor) -> Result<Tensor> {
        self.lm_head.forward(hidden)
    }

    pub fn dtype(&self) -> DType {
        self.embed.dtype()
    }

    /// Every projection with its HF module name under `prefix` (`model.text_model`), and
    /// `lm_head`.
    pub(crate) fn linears_mut<'a>(
        &'a mut self,
        prefix: &str,
        out: &mut Vec<(String, &'a mut LinearW)>,
    ) {
        for (i, l) in self.layers.iter_mut().enumerate() {
            let p = format!("{prefix}.layers.{i}");
            out.push((format!("{p}.self_attn.q_proj"), &mut l.attn.q));
            out.push((format!("{p}.self_attn.k_proj"), &mut l.attn.k));
            out.push((format!("{p}.self_attn.v_proj"), &mut l.attn.v));
            out.push((format!("{p}.self_attn.o_proj"), &mut l.attn.o));
            out.push((format!("{p}.mlp.gate_proj"), &mut l.mlp.gate));
            out.push((format!("{p}.mlp.up_proj"), &mut l.mlp.up));
            out.push((format!("{p}.mlp.down_proj"), &mut l.mlp.down));
        }
        // HF's module name: lm_head sits beside `model`, not under the text model.
        out.push(("lm_head".into(), &mut self.lm_head));
    }

    pub fn device(&self) -> &Device {
        self.embed.device()
    }
}

/// Greedy argmax over the last dim of a 1-D logits tensor.
pub fn argmax(logits: &Tensor) -> Result<u32> {
    logits.argmax(D::Minus1)?.to_scalar::<u32>()
}
