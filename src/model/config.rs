//! HF `config.json` for Idefics3 (SmolVLM), with transformers' defaults for missing keys.

use serde::{Deserialize, Serialize};

/// Top-level `Idefics3Config`. Defaults are transformers' (`configuration_idefics3.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Idefics3Config {
    #[serde(default = "default_architectures")]
    pub architectures: Vec<String>,
    #[serde(default = "default_model_type")]
    pub model_type: String,
    #[serde(default = "default_image_token_id")]
    pub image_token_id: u32,
    #[serde(default = "default_scale_factor")]
    pub scale_factor: usize,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    #[serde(default = "default_pad_token_id")]
    pub pad_token_id: Option<u32>,
    #[serde(default)]
    pub vocab_size: Option<usize>,
    #[serde(
        default = "default_torch_dtype",
        skip_serializing_if = "Option::is_none"
    )]
    pub torch_dtype: Option<String>,
    #[serde(default)]
    pub text_config: TextConfig,
    #[serde(default)]
    pub vision_config: VisionConfig,
}

/// The Llama text model (`LlamaConfig` defaults, with Idefics3's `rms_norm_eps=1e-5` override
/// applied only when the whole text_config is missing, as transformers does).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    #[serde(default = "default_text_model_type")]
    pub model_type: String,
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    #[serde(default)]
    pub head_dim: Option<usize>,
    #[serde(default = "d_silu")]
    pub hidden_act: String,
    #[serde(default = "d_maxpos")]
    pub max_position_embeddings: usize,
    #[serde(default = "d_llama_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "d_theta")]
    pub rope_theta: f64,
    #[serde(default)]
    pub rope_scaling: Option<serde_json::Value>,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default)]
    pub mlp_bias: bool,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    #[serde(default = "d_init_range")]
    pub initializer_range: f64,
    #[serde(default = "d_bos")]
    pub bos_token_id: Option<u32>,
    #[serde(default = "d_eos")]
    pub eos_token_id: Option<u32>,
    #[serde(default)]
    pub pad_token_id: Option<u32>,
}

/// SigLIP vision tower (`Idefics3VisionConfig` defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    #[serde(default = "default_vision_model_type")]
    pub model_type: String,
    #[serde(default = "dv_hidden")]
    pub hidden_size: usize,
    #[serde(default = "dv_inter")]
    pub intermediate_size: usize,
    #[serde(default = "dv_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "dv_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "dv_channels")]
    pub num_channels: usize,
    #[serde(default = "dv_image")]
    pub image_size: usize,
    #[serde(default = "dv_patch")]
    pub patch_size: usize,
    #[serde(default = "dv_act")]
    pub hidden_act: String,
    #[serde(default = "dv_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "d_init_range")]
    pub initializer_range: f64,
}

fn default_architectures() -> Vec<String> {
    vec!["Idefics3ForConditionalGeneration".into()]
}
fn default_model_type() -> String {
    "idefics3".into()
}
fn default_text_model_type() -> String {
    "llama".into()
}
fn default_vision_model_type() -> String {
    "idefics3_vision".into()
}
fn default_image_token_id() -> u32 {
    128257
}
fn default_scale_factor() -> usize {
    2
}
fn default_pad_token_id() -> Option<u32> {
    Some(128_002)
}
fn default_torch_dtype() -> Option<String> {
    None
}
fn d_vocab() -> usize {
    32000
}
fn d_hidden() -> usize {
    4096
}
fn d_inter() -> usize {
    11008
}
fn d_layers() -> usize {
    32
}
fn d_heads() -> usize {
    32
}
fn d_silu() -> String {
    "silu".into()
}
fn d_maxpos() -> usize {
    2048
}
fn d_llama_eps() -> f64 {
    1e-6
}
fn d_theta() -> f64 {
    10000.0
}
fn d_init_range() -> f64 {
    0.02
}
fn d_bos() -> Option<u32> {
    Some(1)
}
fn d_eos() -> Option<u32> {
    Some(2)
}
fn dv_hidden() -> usize {
    1152
}
fn dv_inter() -> usize {
    3072
}
fn dv_layers() -> usize {
    12
}
fn dv_heads() -> usize {
    16
}
fn dv_channels() -> usize {
    3
}
fn dv_image() -> usize {
    224
}
fn dv_patch() -> usize {
    32
}
fn dv_act() -> String {
    "gelu_pytorch_tanh".into()
}
fn dv_eps() -> f64 {
    1e-6
}

impl Default for TextConfig {
    /// What transformers builds when `text_config` is absent: Llama defaults with
    /// `rms_norm_eps=1e-5` and `pad_token_id=128002`.
    fn default() -> Self {
        let mut c: TextConfig = serde_json::from_str("{}").expect("defaults deserialize");
        c.rms_norm_eps = 1e-5;
        c.pad_token_id = Some(128_002);
        c
    }
}

impl Default for VisionConfig {
    fn default() -> Self {
        serde_json::from_str("{}").expect("defaults deserialize")
    }
}

impl TextConfig {
    pub fn head_dim(&self) -> usize {
        self.head_dim
            .unwrap_or(self.hidden_size / self.num_attention_heads)
    }
    pub fn num_kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }
}

impl VisionConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
    pub fn patches_per_side(&self) -> usize {
        self.image_size / self.patch_size
    }
}

impl Idefics3Config {
    /// Parse `config.json` text; `origin` names the file in errors.
    pub fn from_json_str(text: &str, origin: &str) -> crate::Result<Self> {
        let cfg: Self = serde_json::from_str(text).map_err(|e| crate::Error::Config {
            path: origin.into(),
            msg: e.to_string(),
        })?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    pub fn from_file(path: &std::path::Path) -> crate::Result<Self> {
        let text = crate::fsutil::read_text(path)?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// Number of image embeddings one tile yields after the pixel-shuffle connector.
    pub fn image_seq_len(&self) -> usize {
        let p = self.vision_config.patches_per_side();
        (p * p) / (self.scale_factor * self.scale_factor)
    }

    fn validate(&self, origin: &str) -> crate::Result<()> {
        let bad = |msg: String| {
            Err(crate::Error::Config {
                path: origin.into(),
                msg,
            })
        };
        if self.model_type != "idefics3" {
            return bad(format!(
                "model_type is {:?}, litevla supports only \"idefics3\" (SmolVLM)",
                self.model_type
            ));
        }
        let t = &self.text_config;
        let v = &self.vision_config;
        if t.model_type != "llama" {
            return bad(format!(
                "text_config.model_type is {:?}; only \"llama\" text models are supported",
                t.model_type
            ));
        }
        if t.hidden_act != "silu" {
            return bad(format!(
                "text_config.hidden_act {:?} is not silu",
                t.hidden_act
            ));
        }
        if t.rope_scaling.as_ref().is_some_and(|s| !s.is_null()) {
            return bad("text_config.rope_scaling is set; scaled RoPE is not supported".into());
        }
        if !t.num_attention_heads.is_multiple_of(t.num_kv_heads()) {
            return bad(format!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {}",
                t.num_attention_heads,
                t.num_kv_heads()
            ));
        }
        if v.hidden_act != "gelu_pytorch_tanh" {
            return bad(format!(
                "vision_config.hidden_act {:?} is not gelu_pytorch_tanh",
                v.hidden_act
            ));
        }
        if !v.hidden_size.is_multiple_of(v.num_attention_heads) {
            return bad("vision hidden_size is not a multiple of num_attention_heads".into());
        }
        if !v.image_size.is_multiple_of(v.patch_size) {
            return bad(format!(
                "vision image_size {} is not a multiple of patch_size {}",
                v.image_size, v.patch_size
            ));
        }
        if !v.patches_per_side().is_multiple_of(self.scale_factor) {
            return bad(format!(
                "the {0}x{0} patch grid is not divisible by scale_factor {1}",
                v.patches_per_side(),
                self.scale_factor
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_keys_take_transformers_defaults() {
        // transformers' own defaults do not form a runnable model (a 7x7 grid with scale 2),
        // so this checks deserialization alone.
        let c: Idefics3Config = serde_json::from_str(r#"{"model_type":"idefics3"}"#).unwrap();
        assert_eq!(c.scale_factor, 2);
        assert_eq!(c.image_token_id, 128257);
        assert_eq!(c.text_config.hidden_size, 4096);
        assert_eq!(c.text_config.rms_norm_eps, 1e-5);
        assert_eq!(c.text_config.num_kv_heads(), 32);
        assert_eq!(c.vision_config.hidden_size, 1152);
        assert_eq!(c.vision_config.patch_size, 32);
        assert!(!c.text_config.tie_word_embeddings);
    }

    #[test]
    fn partial_text_config_keeps_llama_eps() {
        let c: Idefics3Config = serde_json::from_str(
            r#"{"model_type":"idefics3","text_config":{"hidden_size":64,"num_attention_heads":2}}"#,
        )
        .unwrap();
        assert_eq!(c.text_config.rms_norm_eps, 1e-6);
        assert_eq!(c.text_config.head_dim(), 32);
    }

    #[test]
    fn unrunnable_geometry_is_refused() {
        let e = Idefics3Config::from_json_str(r#"{"model_type":"idefics3"}"#, "cfg.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not divisible by scale_factor 2"), "{e}");
    }

    #[test]
    fn other_architectures_are_refused_by_name() {
        let e = Idefics3Config::from_json_str(r#"{"model_type":"llava"}"#, "cfg.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cfg.json") && e.contains("llava"), "{e}");
    }
}
