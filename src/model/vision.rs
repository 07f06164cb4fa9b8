//! SigLIP vision tower as Idefics3 uses it (`model.vision_model.*`).

use super::config::VisionConfig;
use super::linear::LinearW;
use super::ops::{self, Mode};
use candle_core::{DType, Result, Tensor, D};
use candle_nn::VarBuilder;

struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f64,
}

impl LayerNorm {
    fn load(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            w: vb.get(dim, "weight")?,
            b: vb.get(dim, "bias")?,
            eps,
        })
    }
    fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        ops::layer_norm(x, &self.w, &self.b, self.eps, mode)
    }
}

struct EncoderLayer {
    ln1: LayerNorm,
    q: LinearW,
    k: LinearW,
    v: LinearW,
    o: LinearW,
    ln2: LayerNorm,
    fc1: LinearW,
    fc2: LinearW,
    heads: usize,
    head_dim: usize,
}

impl EncoderLayer {
    fn load(vb: VarBuilder, c: &VisionConfig) -> Result<Self> {
        let (h, i) = (c.hidden_size, c.intermediate_size);
        let a = vb.pp("self_attn");
        Ok(Self {
            ln1: LayerNorm::load(vb.pp("layer_norm1"), h, c.layer_norm_eps)?,
            q: LinearW::load(a.pp("q_proj"), h, h, true)?,
            k: LinearW::load(a.pp("k_proj"), h, h, true)?,
            v: LinearW::load(a.pp("v_proj"), h, h, true)?,
            o: LinearW::load(a.pp("out_proj"), h, h, true)?,
            ln2: LayerNorm::load(vb.pp("layer_norm2"), h, c.layer_norm_eps)?,
            fc1: LinearW::load(vb.pp("mlp").pp("fc1"), h, i, true)?,
            fc2: LinearW::load(vb.pp("mlp").pp("fc2"), i, h, true)?,
            heads: c.num_attention_heads,
            head_dim: c.head_dim(),
        })
    }

    fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let (b, n, hid) = x.dims3()?;
        let split = |t: Tensor| -> Result<Tensor> {
            t.reshape((b, n, self.heads, self.head_dim))?
                .transpose(1, 2)?
                .contiguous()
        };
        let a = self.ln1.forward(x, mode)?;
        let q = split(self.q.forward(&a)?)?;
        let k = split(self.k.forward(&a)?)?;
        let v = split(self.v.forward(&a)?)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let o = ops::attention(&q, &k, &v, scale, None, mode)?
            .transpose(1, 2)?
            .reshape((b, n, hid))?;
        let x = (x + self.o.forward(&o)?)?;
        let m = self.ln2.forward(&x, mode)?;
        let m = self.fc2.forward(&self.fc1.forward(&m)?.gelu()?)?;
        x + m
    }
}

/// Position ids of a `nb_h` x `nb_w` patch grid in a `per_side` x `per_side` table, bucketed
/// as transformers 4.54 does (`arange(0, 1-1e-6, 1/nb)` bucketized into `arange(1/per_side, 1,
/// 1/per_side)` with `right=True`). A full grid maps to the identity.
pub fn bucketed_position_ids(nb_h: usize, nb_w: usize, per_side: usize) -> Vec<u32> {
    // torch.arange in float32: start + i*step, with step = 1/nb computed in float64 then
    // values cast to f32; boundaries likewise.
    let boundaries: Vec<f32> = (1..per_side)
        .map(|i| (i as f64 / per_side as f64) as f32)
        .collect();
    let bucket = |nb: usize| -> Vec<u32> {
        (0..nb)
            .map(|i| {
                let f = (i as f64 * (1.0 / nb as f64)) as f32;
                // bucketize(right=True): number of boundaries <= f.
                boundaries.iter().filter(|&&b| b <= f).count() as u32
            })
            .collect()
    };
    let (bh, bw) = (bucket(nb_h), bucket(nb_w));
    let per = per_side as u32;
    bh.iter()
        .flat_map(|&h| bw.iter().map(move |&w| h * per + w))
        .collect()
}

pub struct VisionTower {
    patch_w: Tensor,
    patch_b: Tensor,
    pos_emb: Tensor,
    layers: Vec<EncoderLayer>,
    post_ln: LayerNorm,
    cfg: VisionConfig,
}

impl VisionTower {
    pub fn load(vb: VarBuilder, cfg: &VisionConfig) -> Result<Self> {
        let (h, p, c) = (cfg.hidden_size, cfg.patch_size, cfg.num_channels);
        let n_pos = cfg.patches_per_side() * cfg.patches_per_side();
        let e = vb.pp("embeddings");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| EncoderLayer::load(vb.pp("encoder").pp("layers").pp(i), cfg))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_w: e.pp("patch_embedding").get((h, c, p, p), "weight")?,
            patch_b: e.pp("patch_embedding").get(h, "bias")?,
            pos_emb: e.pp("position_embedding").get((n_pos, h), "weight")?,
            layers,
            post_ln: LayerNorm::load(vb.pp("post_layernorm"), h, cfg.layer_norm_eps)?,
            cfg: cfg.clone(),
        })
    }

    /// `pixel_values` (n_tiles, 3, S, S) -> last hidden state (n_tiles, patches, hidden).
    pub fn forward(&self, pixel_values: &Tensor, mode: Mode) -> Result<Tensor> {
        // The processor's pixels are on the CPU; the weights may be on a GPU.
        let pixel_values = &pixel_values.to_device(self.patch_w.device())?;
        let (n, c, hgt, wid) = pixel_values.dims4()?;
        let p = self.cfg.patch_size;
        if hgt % p != 0 || wid % p != 0 {
            candle_core::bail!("tile {hgt}x{wid} is not a multiple of the patch size {p}");
        }
        let (gh, gw) = (hgt / p, wid / p);
        // A stride-p, kernel-p "valid" conv is a matmul over non-overlapping patches.
        let patches = pixel_values
            .reshape((n, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((n, gh * gw, c * p * p))?;
        let w = self.patch_w.reshape((self.cfg.hidden_size, c * p * p))?;
        let x = ops::linear(&patches, &w, Some(&self.patch_b))?;
        let ids = bucketed_position_ids(gh, gw, self.cfg.patches_per_side());
        let ids = Tensor::new(ids, pixel_values.device())?;
        let pos = self.pos_emb.index_select(&ids, 0)?;
        let mut x = x.broadcast_add(&pos.unsqueeze(0)?)?;
        for l in &self.layers {
            x = l.forward(&x, mode)?;
        }
        self.post_ln.forward(&x, mode)
    }

    pub fn dtype(&self) -> DType {
        self.patch_w.dtype()
    }

    /// Every projection with its HF module name under `prefix` (e.g. `model.vision_model`).
    pub(crate) fn linears_mut<'a>(
        &'a mut self,
        prefix: &str,
        out: &mut Vec<(String, &'a mut LinearW)>,
    ) {
        for (i, l) in self.layers.iter_mut().enumerate() {
            let p = format!("{prefix}.encoder.layers.{i}");
            out.push((format!("{p}.self_attn.q_proj"), &mut l.q));
            out.push((format!("{p}.self_attn.k_proj"), &mut l.k));
            out.push((format!("{p}.self_attn.v_proj"), &mut l.v));
            out.push((format!("{p}.self_attn.out_proj"), &mut l.o));
            out.push((format!("{p}.mlp.fc1"), &mut l.fc1));
            out.push((format!("{p}.mlp.fc2"), &mut l.fc2));
        }
    }
}

/// Pixel shuffle (space-to-depth by `scale`) then the modality projection.
pub struct Connector {
    proj: LinearW,
    scale: usize,
}

impl Connector {
    pub fn load(
        vb: VarBuilder,
        vision_hidden: usize,
        text_hidden: usize,
        scale: usize,
    ) -> Result<Self> {
        let proj = LinearW::load(
            vb.pp("modality_projection").pp("proj"),
            vision_hidden * scale * scale,
            text_hidden,
            false,
        )?;
        Ok(Self { proj, scale })
    }

    /// (n, side*side, d) -> (n, side*side/s^2, d*s^2), HF `Idefics3Connector.pixel_shuffle`:
    /// `out[n, R*(side/s)+C, dh*s*d + dw*d + e] = x[n, (s*R+dh)*side + s*C+dw, e]`.
    pub fn pixel_shuffle(&self, x: &Tensor) -> Result<Tensor> {
        let (n, seq, d) = x.dims3()?;
        let side = (seq as f64).sqrt() as usize;
        let s = self.scale;
        if side * side != seq || !side.is_multiple_of(s) {
            candle_core::bail!(
                "pixel shuffle: {seq} patches is not a square grid divisible by {s}"
            );
        }
        let g = side / s;
        x.reshape((n, g, s, g, s, d))?
            .permute((0, 1, 3, 2, 4, 5))?
            .reshape((n, g * g, d * s * s))
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.proj.forward(&self.pixel_shuffle(x)?)
    }

    pub(crate) fn linears_mut<'a>(
        &'a mut self,
        prefix: &str,
        out: &mut Vec<(String, &'a mut LinearW)>,
    ) {
        out.push((format!("{prefix}.modality_projection.proj"), &mut self.proj));
    }
}

/// Last-dim max-abs difference, for tests and diagnostics.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    (a - b)?
        .abs()?
        .flatten_all()?
        .max(D::Minus1)?
        .to_scalar::<f32>()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn full_grid_position_ids_are_identity() {
        let ids = bucketed_position_ids(32, 32, 32);
        assert_eq!(ids, (0..1024).collect::<Vec<u32>>());
    }

    #[test]
    fn partial_grid_position_ids_spread_over_the_table() {
        // Per-axis buckets printed by torch 2.7.1 running transformers 4.54.1's expression:
        // nb=2 in a 4-table -> [0, 2]; nb=7 in a 32-table -> [0, 4, 9, 13, 18, 22, 27].
        assert_eq!(bucketed_position_ids(2, 2, 4), vec![0, 2, 8, 10]);
        let row: Vec<u32> = bucketed_position_ids(1, 7, 32);
        assert_eq!(row, vec![0, 4, 9, 13, 18, 22, 27]);
    }

    #[test]
    fn pixel_shuffle_moves_each_patch_where_hf_puts_it() {
        let dev = Device::Cpu;
        let (side, s, d) = (8usize, 2usize, 3usize);
        let x = Tensor::arange(0f32, (side * side * d) as f32, &dev)
            .unwrap()
            .reshape((1, side * side, d))
            .unwrap();
        let vb = VarBuilder::zeros(DType::F32, &dev);
        let c = Connector::load(vb, d, 4, s).unwrap();
        let y = c.pixel_shuffle(&x).unwrap().to_vec3::<f32>().unwrap();
        let g = side / s;
        for r in 0..g {
            for cc in 0..g {
                for dh in 0..s {
                    for dw in 0..s {
                        for e in 0..d {
                            let src = ((s * r + dh) * side + s * cc + dw) * d + e;
                            let got = y[0][r * g + cc][dh * s * d + dw * d + e];
                            assert_eq!(got, src as f32);
                        }
                    }
                }
            }
        }
    }
}
