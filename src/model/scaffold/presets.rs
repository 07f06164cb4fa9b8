//! What decides a scaffold's bytes: the presets (SmolVLM-256M's architecture and the tiny one),
//! the weight dtype, how each tensor is initialized, and the tensor inventory HF stores.

use super::tokenizer;
use crate::model::config::{Idefics3Config, TextConfig, VisionConfig};
use crate::{Error, Result};
use indicatif::ProgressBar;
use safetensors::Dtype;
use std::collections::HashMap;

/// The checkpoints `litevla scaffold` can make.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// HuggingFaceTB/SmolVLM-256M-Instruct's architecture (256,484,928 parameters).
    #[value(name = "smolvlm-256m")]
    SmolVlm256m,
    /// The same architecture at a few million parameters, every weight row a multiple of 256
    /// (GGUF k-quant blocks) so quantized paths are real.
    Tiny,
}

impl Preset {
    pub const ALL: [Preset; 2] = [Preset::SmolVlm256m, Preset::Tiny];

    pub fn name(self) -> &'static str {
        match self {
            Preset::SmolVlm256m => "smolvlm-256m",
            Preset::Tiny => "tiny",
        }
    }

    pub fn from_name(name: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|p| p.name() == name)
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "unknown scaffold preset {name:?} (expected smolvlm-256m or tiny)"
                ))
            })
    }

    pub fn config(self) -> Idefics3Config {
        match self {
            Preset::SmolVlm256m => smolvlm_config(
                TextConfig {
                    hidden_size: 576,
                    intermediate_size: 1536,
                    num_hidden_layers: 30,
                    num_attention_heads: 9,
                    num_key_value_heads: Some(3),
                    // SmolLM2-135M's 1/sqrt(576).
                    initializer_range: 0.041666666666666664,
                    ..smollm2_text(49_152)
                },
                VisionConfig {
                    // The real file says so (transformers ignores the vision model_type).
                    model_type: "siglip_vision_model".into(),
                    hidden_size: 768,
                    intermediate_size: 3072,
                    num_hidden_layers: 12,
                    num_attention_heads: 12,
                    image_size: 512,
                    ..siglip_vision()
                },
            ),
            // 4 q / 2 kv heads of 64 keep GQA; 256x256 tiles at patch 16 with scale 4 give a
            // 16x16 grid -> 16 image tokens per tile; connector input 256*16 = 4096.
            Preset::Tiny => smolvlm_config(
                TextConfig {
                    hidden_size: 256,
                    intermediate_size: 512,
                    num_hidden_layers: 2,
                    num_attention_heads: 4,
                    num_key_value_heads: Some(2),
                    initializer_range: 0.02,
                    ..smollm2_text(TINY_BPE_VOCAB)
                },
                VisionConfig {
                    model_type: "siglip_vision_model".into(),
                    hidden_size: 256,
                    intermediate_size: 512,
                    num_hidden_layers: 2,
                    num_attention_heads: 4,
                    image_size: 256,
                    ..siglip_vision()
                },
            ),
        }
    }
}

/// BPE block of the tiny tokenizer: room for 1775 merges after the 17 specials and 256 bytes
/// (so chat words and the 256 ids the action codec reserves are all real merges) while its
/// embedding stays at 0.5M of the tiny model's parameters.
pub const TINY_BPE_VOCAB: usize = 2048;

/// The config of a named preset (`smolvlm-256m` or `tiny`).
pub fn preset(name: &str) -> Result<Idefics3Config> {
    Ok(Preset::from_name(name)?.config())
}

/// SmolLM2's Llama text config with a BPE block of `bpe_vocab` (SmolVLM adds 128 tokens).
fn smollm2_text(bpe_vocab: usize) -> TextConfig {
    TextConfig {
        vocab_size: bpe_vocab + tokenizer::N_ADDED,
        head_dim: Some(64),
        max_position_embeddings: 8192,
        rms_norm_eps: 1e-5,
        rope_theta: 100_000.0,
        bos_token_id: Some(1),
        eos_token_id: Some(2),
        pad_token_id: Some(2),
        ..TextConfig::default()
    }
}

fn siglip_vision() -> VisionConfig {
    VisionConfig {
        patch_size: 16,
        num_channels: 3,
        layer_norm_eps: 1e-6,
        initializer_range: 0.02,
        ..VisionConfig::default()
    }
}

fn smolvlm_config(text_config: TextConfig, vision_config: VisionConfig) -> Idefics3Config {
    let vocab = text_config.vocab_size;
    Idefics3Config {
        architectures: vec!["Idefics3ForConditionalGeneration".into()],
        model_type: "idefics3".into(),
        image_token_id: (vocab - tokenizer::N_ADDED + tokenizer::IMAGE_TOKEN_OFFSET) as u32,
        scale_factor: 4,
        tie_word_embeddings: false,
        // Absent from the real file, i.e. transformers' default.
        pad_token_id: Some(128_002),
        vocab_size: Some(vocab),
        torch_dtype: Some(WeightDtype::Bf16.torch_name().into()),
        text_config,
        vision_config,
    }
}

/// How a tensor is initialized.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// N(0, std): weights and embeddings.
    Normal(f32),
    /// N(0, 0.02): biases (HF: zeros).
    Bias,
    /// 1 + N(0, 0.1): RMSNorm / LayerNorm weights (HF: ones).
    Norm,
}

impl Init {
    pub(super) fn apply(self, z: f32) -> f32 {
        match self {
            Init::Normal(std) => std * z,
            Init::Bias => 0.02 * z,
            Init::Norm => 1.0 + 0.1 * z,
        }
    }
}

/// How the weights of a scaffold are drawn (`litevla scaffold --init`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum InitScheme {
    /// HF's: every weight and embedding N(0, initializer_range). What the parity fixtures use.
    #[default]
    Hf,
    /// Variance-preserving: linear and conv weights N(0, 1/fan_in), token embeddings N(0, 1),
    /// vision position embeddings N(0, 0.5) (the scale of the patch embeddings' output). A
    /// stand-in for a pretrained base: with `hf` the tiny model's text embeddings (0.02) drown
    /// under the image tokens (~1), every answer position sees the same average and LoRA can
    /// only learn the marginal (docs/recipes.md); here a token's identity and the image both
    /// reach the answer positions.
    FanIn,
}

impl InitScheme {
    pub fn name(self) -> &'static str {
        match self {
            InitScheme::Hf => "hf",
            InitScheme::FanIn => "fan-in",
        }
    }

    /// The initialization of `spec` under this scheme (biases and norms are the same in both).
    pub(super) fn init(self, spec: &TensorSpec) -> Init {
        match (self, spec.init) {
            (InitScheme::FanIn, Init::Normal(_)) => {
                let std = if spec.name.ends_with("embed_tokens.weight") {
                    1.0
                } else if spec.name.ends_with("position_embedding.weight") {
                    0.5
                } else {
                    let fan_in: usize = spec.shape[1..].iter().product();
                    1.0 / (fan_in as f32).sqrt()
                };
                Init::Normal(std)
            }
            (_, init) => init,
        }
    }
}

/// One tensor of the checkpoint: its HF name, shape and initialization.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

impl TensorSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Every tensor `Idefics3ForConditionalGeneration` stores for `cfg`, with HF's names.
pub fn tensor_inventory(cfg: &Idefics3Config) -> Vec<TensorSpec> {
    let mut out = Vec::new();
    let mut push =
        |name: String, shape: Vec<usize>, init: Init| out.push(TensorSpec { name, shape, init });
    let t = &cfg.text_config;
    let v = &cfg.vision_config;
    let t_std = Init::Normal(t.initializer_range as f32);
    let v_std = Init::Normal(v.initializer_range as f32);
    let (h, hd) = (t.hidden_size, t.head_dim());
    let (q, kv) = (t.num_attention_heads * hd, t.num_kv_heads() * hd);

    let vp = "model.vision_model";
    let vh = v.hidden_size;
    push(
        format!("{vp}.embeddings.patch_embedding.weight"),
        vec![vh, v.num_channels, v.patch_size, v.patch_size],
        v_std,
    );
    push(
        format!("{vp}.embeddings.patch_embedding.bias"),
        vec![vh],
        Init::Bias,
    );
    let patches = v.patches_per_side() * v.patches_per_side();
    push(
        format!("{vp}.embeddings.position_embedding.weight"),
        vec![patches, vh],
        v_std,
    );
    for i in 0..v.num_hidden_layers {
        let l = format!("{vp}.encoder.layers.{i}");
        for ln in ["layer_norm1", "layer_norm2"] {
            push(format!("{l}.{ln}.weight"), vec![vh], Init::Norm);
            push(format!("{l}.{ln}.bias"), vec![vh], Init::Bias);
        }
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            push(format!("{l}.self_attn.{proj}.weight"), vec![vh, vh], v_std);
            push(format!("{l}.self_attn.{proj}.bias"), vec![vh], Init::Bias);
        }
        for (fc, out_dim, in_dim) in [
            ("fc1", v.intermediate_size, vh),
            ("fc2", vh, v.intermediate_size),
        ] {
            push(format!("{l}.mlp.{fc}.weight"), vec![out_dim, in_dim], v_std);
            push(format!("{l}.mlp.{fc}.bias"), vec![out_dim], Init::Bias);
        }
    }
    push(format!("{vp}.post_layernorm.weight"), vec![vh], Init::Norm);
    push(format!("{vp}.post_layernorm.bias"), vec![vh], Init::Bias);

    let s2 = cfg.scale_factor * cfg.scale_factor;
    push(
        "model.connector.modality_projection.proj.weight".into(),
        vec![h, vh * s2],
        t_std,
    );

    let tp = "model.text_model";
    push(
        format!("{tp}.embed_tokens.weight"),
        vec![t.vocab_size, h],
        t_std,
    );
    for i in 0..t.num_hidden_layers {
        let l = format!("{tp}.layers.{i}");
        push(format!("{l}.input_layernorm.weight"), vec![h], Init::Norm);
        for (proj, out_dim, in_dim) in [
            ("q_proj", q, h),
            ("k_proj", kv, h),
            ("v_proj", kv, h),
            ("o_proj", h, q),
        ] {
            push(
                format!("{l}.self_attn.{proj}.weight"),
                vec![out_dim, in_dim],
                t_std,
            );
            if t.attention_bias {
                push(
                    format!("{l}.self_attn.{proj}.bias"),
                    vec![out_dim],
                    Init::Bias,
                );
            }
        }
        push(
            format!("{l}.post_attention_layernorm.weight"),
            vec![h],
            Init::Norm,
        );
        for (proj, out_dim, in_dim) in [
            ("gate_proj", t.intermediate_size, h),
            ("up_proj", t.intermediate_size, h),
            ("down_proj", h, t.intermediate_size),
        ] {
            push(
                format!("{l}.mlp.{proj}.weight"),
                vec![out_dim, in_dim],
                t_std,
            );
            if t.mlp_bias {
                push(format!("{l}.mlp.{proj}.bias"), vec![out_dim], Init::Bias);
            }
        }
    }
    push(format!("{tp}.norm.weight"), vec![h], Init::Norm);
    if !cfg.tie_word_embeddings {
        push("lm_head.weight".into(), vec![t.vocab_size, h], t_std);
    }
    out
}

/// Total parameter count of `cfg` (what `model.num_parameters()` reports in transformers).
pub fn parameter_count(cfg: &Idefics3Config) -> usize {
    tensor_inventory(cfg).iter().map(TensorSpec::numel).sum()
}

/// The dtype the weights are stored in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WeightDtype {
    F32,
    Bf16,
}

impl WeightDtype {
    pub(super) fn torch_name(self) -> &'static str {
        match self {
            WeightDtype::F32 => "float32",
            WeightDtype::Bf16 => "bfloat16",
        }
    }
    pub(super) fn safetensors(self) -> Dtype {
        match self {
            WeightDtype::F32 => Dtype::F32,
            WeightDtype::Bf16 => Dtype::BF16,
        }
    }
    pub(super) fn size(self) -> usize {
        match self {
            WeightDtype::F32 => 4,
            WeightDtype::Bf16 => 2,
        }
    }
}

/// Pretrained text weights and their tokenizer, placed into a scaffold (see `crate::import`).
pub struct PretrainedText {
    /// HF name -> row-major values of the tensor's leading rows (whole rows); rows beyond them
    /// keep the scaffold's seeded draw.
    pub tensors: HashMap<String, Vec<f32>>,
    /// HF name -> the tensor whose values (drawn and given) it repeats: an untied lm_head
    /// filled from tied embeddings.
    pub copies: HashMap<String, String>,
    /// The full tokenizer, SmolVLM's added tokens included.
    pub tokenizer: tokenizers::Tokenizer,
}

/// Everything that decides a scaffold's bytes.
pub struct ScaffoldSpec<'a> {
    pub preset: Preset,
    pub seed: u64,
    pub dtype: WeightDtype,
    pub init: InitScheme,
    pub text: Option<&'a PretrainedText>,
    pub progress: &'a ProgressBar,
}
