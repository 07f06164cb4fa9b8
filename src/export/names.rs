//! HF -> GGUF tensor names, as data (gguf-py `tensor_mapping.py` for llama and the idefics3
//! mmproj). `{N}` stands for a layer number.

/// Which GGUF file a tensor goes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    Text,
    Mmproj,
}

/// What is done to the rows before writing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transform {
    None,
    /// llama.cpp's NORM RoPE pairs adjacent dims; HF rotates halves. `heads` says which count.
    PermuteQ,
    PermuteK,
}

pub struct NameRule {
    pub hf: &'static str,
    pub gguf: &'static str,
    pub part: Part,
    pub transform: Transform,
}

const fn rule(hf: &'static str, gguf: &'static str, part: Part, transform: Transform) -> NameRule {
    NameRule {
        hf,
        gguf,
        part,
        transform,
    }
}

use Part::{Mmproj, Text};
use Transform::{None as Keep, PermuteK, PermuteQ};

pub const RULES: &[NameRule] = &[
    rule(
        "model.text_model.embed_tokens.weight",
        "token_embd.weight",
        Text,
        Keep,
    ),
    rule(
        "model.text_model.norm.weight",
        "output_norm.weight",
        Text,
        Keep,
    ),
    rule("lm_head.weight", "output.weight", Text, Keep),
    rule(
        "model.text_model.layers.{N}.input_layernorm.weight",
        "blk.{N}.attn_norm.weight",
        Text,
        Keep,
    ),
    rule(
        "model.text_model.layers.{N}.self_attn.q_proj.weight",
        "blk.{N}.attn_q.weight",
        Text,
        PermuteQ,
    ),
    rule(
        "model.text_model.layers.{N}.self_attn.k_proj.weight",
        "blk.{N}.attn_k.weight",
        Text,
        PermuteK,
    ),
    rule(
        "model.text_model.layers.{N}.self_attn.v_proj.weight",
        "blk.{N}.attn_v.weight",
        Text,
        Keep,
    ),
    rule(
        "model.text_model.layers.{N}.self_attn.o_proj.weight",
        "blk.{N}.attn_output.weight",
        Text,
        Keep,
    ),
    rule(
        "model.text_model.layers.{N}.post_attention_layernorm.weight",
        "blk.{N}.ffn_norm.weight",
        Text,
        Keep,
    ),
    rule(
        "model.text_model.layers.{N}.mlp.gate_proj.weight",
        "blk.{N}.ffn_gate.weight",
        Text,
        Keep,
    ),
    rule(
        "model.text_model.layers.{N}.mlp.up_proj.weight",
        "blk.{N}.ffn_up.weight",
        Text,
        Keep,
    ),
    rule(
        "model.text_model.layers.{N}.mlp.down_proj.weight",
        "blk.{N}.ffn_down.weight",
        Text,
        Keep,
    ),
    rule(
        "model.vision_model.embeddings.patch_embedding.weight",
        "v.patch_embd.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.embeddings.patch_embedding.bias",
        "v.patch_embd.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.embeddings.position_embedding.weight",
        "v.position_embd.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.self_attn.q_proj.weight",
        "v.blk.{N}.attn_q.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.self_attn.q_proj.bias",
        "v.blk.{N}.attn_q.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.self_attn.k_proj.weight",
        "v.blk.{N}.attn_k.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.self_attn.k_proj.bias",
        "v.blk.{N}.attn_k.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.self_attn.v_proj.weight",
        "v.blk.{N}.attn_v.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.self_attn.v_proj.bias",
        "v.blk.{N}.attn_v.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.self_attn.out_proj.weight",
        "v.blk.{N}.attn_out.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.self_attn.out_proj.bias",
        "v.blk.{N}.attn_out.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.layer_norm1.weight",
        "v.blk.{N}.ln1.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.layer_norm1.bias",
        "v.blk.{N}.ln1.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.layer_norm2.weight",
        "v.blk.{N}.ln2.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.layer_norm2.bias",
        "v.blk.{N}.ln2.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.mlp.fc1.weight",
        "v.blk.{N}.ffn_up.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.mlp.fc1.bias",
        "v.blk.{N}.ffn_up.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.mlp.fc2.weight",
        "v.blk.{N}.ffn_down.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.encoder.layers.{N}.mlp.fc2.bias",
        "v.blk.{N}.ffn_down.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.post_layernorm.weight",
        "v.post_ln.weight",
        Mmproj,
        Keep,
    ),
    rule(
        "model.vision_model.post_layernorm.bias",
        "v.post_ln.bias",
        Mmproj,
        Keep,
    ),
    rule(
        "model.connector.modality_projection.proj.weight",
        "mm.model.fc.weight",
        Mmproj,
        Keep,
    ),
];

/// The rule and GGUF name for an HF tensor name, or `None` if the name is not in the table.
pub fn map(hf: &str) -> Option<(&'static NameRule, String)> {
    RULES.iter().find_map(|r| match r.hf.split_once("{N}") {
        None => (r.hf == hf).then(|| (r, r.gguf.to_string())),
        Some((pre, post)) => {
            let n = hf.strip_prefix(pre)?.strip_suffix(post)?;
            (!n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
                .then(|| (r, r.gguf.replace("{N}", n)))
        }
    })
}

/// Reorders the rows of a q/k projection `[heads * head_dim, cols]` from HF's rotate-half
/// layout to llama.cpp's interleaved pairs (convert_hf_to_gguf.py `LlamaModel.permute`):
/// `out[h*hd + 2i + j] = in[h*hd + j*hd/2 + i]`.
pub fn permute_rows(w: &[f32], heads: usize, cols: usize) -> Vec<f32> {
    move_rows(w, heads, cols, |pair, half| (pair, half))
}

/// The inverse of [`permute_rows`]: a GGUF q/k projection back in HF's layout.
pub fn unpermute_rows(w: &[f32], heads: usize, cols: usize) -> Vec<f32> {
    move_rows(w, heads, cols, |pair, half| (half, pair))
}

/// Copies row `src` to row `dst` for every head, where `pick(pair, half)` gives `(dst, src)`
/// from a row's index in interleaved-pair order and in rotate-half order.
fn move_rows(
    w: &[f32],
    heads: usize,
    cols: usize,
    pick: impl Fn(usize, usize) -> (usize, usize),
) -> Vec<f32> {
    let rows = w.len() / cols;
    let hd = rows / heads;
    let mut out = vec![0f32; w.len()];
    for h in 0..heads {
        for i in 0..hd / 2 {
            for j in 0..2 {
                let (dst, src) = pick(h * hd + 2 * i + j, h * hd + j * (hd / 2) + i);
                out[dst * cols..(dst + 1) * cols].copy_from_slice(&w[src * cols..(src + 1) * cols]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_layer_names_and_rejects_unknown() {
        let (r, g) = map("model.text_model.layers.12.self_attn.k_proj.weight").unwrap();
        assert_eq!(g, "blk.12.attn_k.weight");
        assert_eq!(r.transform, Transform::PermuteK);
        let (r, g) = map("model.vision_model.encoder.layers.3.mlp.fc1.bias").unwrap();
        assert_eq!((g.as_str(), r.part), ("v.blk.3.ffn_up.bias", Part::Mmproj));
        assert!(map("model.text_model.layers.x.mlp.up_proj.weight").is_none());
        assert!(map("model.text_model.rotary_emb.inv_freq").is_none());
    }

    #[test]
    fn permutation_matches_numpy_reshape_swapaxes() {
        // numpy: w.reshape(nh, 2, rows//nh//2, cols).swapaxes(1, 2).reshape(rows, cols), for
        // rows = 8 (nh = 2, head_dim 4), cols = 1, rows labelled 0..8.
        let w: Vec<f32> = (0..8).map(|x| x as f32).collect();
        assert_eq!(permute_rows(&w, 2, 1), vec![0., 2., 1., 3., 4., 6., 5., 7.]);
        let w: Vec<f32> = (0..48).map(|x| x as f32).collect();
        assert_eq!(unpermute_rows(&permute_rows(&w, 3, 2), 3, 2), w);
    }
}
