//! Random-init checkpoints in HF layout (`litevla scaffold`), since real weights cannot be
//! downloaded here. A scaffold is what `Idefics3ForConditionalGeneration.from_pretrained` and
//! `AutoProcessor.from_pretrained` load: `config.json`, `model.safetensors`, the tokenizer files,
//! the processor files and `generation_config.json`.
//!
//! Initialization differs from HF's on purpose: weights are N(0, initializer_range) as in HF, but
//! biases are N(0, 0.02) and norm weights 1 + N(0, 0.1) instead of zeros and ones, so that parity
//! tests against transformers exercise every parameter (a zero bias hides a missing bias add).
//! Values come from ChaCha8 streams keyed by (seed, tensor name): same seed, same bytes, on any
//! thread count.

pub mod tokenizer;

use crate::model::config::{Idefics3Config, TextConfig, VisionConfig};
use crate::{Error, Result};
use indicatif::ProgressBar;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use safetensors::{Dtype, View};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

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

/// The dtype the weights are stored in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WeightDtype {
    F32,
    Bf16,
}

impl WeightDtype {
    fn torch_name(self) -> &'static str {
        match self {
            WeightDtype::F32 => "float32",
            WeightDtype::Bf16 => "bfloat16",
        }
    }
    fn safetensors(self) -> Dtype {
        match self {
            WeightDtype::F32 => Dtype::F32,
            WeightDtype::Bf16 => Dtype::BF16,
        }
    }
    fn size(self) -> usize {
        match self {
            WeightDtype::F32 => 4,
            WeightDtype::Bf16 => 2,
        }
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
    fn apply(self, z: f32) -> f32 {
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
    fn init(self, spec: &TensorSpec) -> Init {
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

/// Elements per RNG stream: the unit of parallel work, fixed so results do not depend on the
/// thread count.
const BLOCK: usize = 1 << 16;

fn tensor_key(seed: u64, name: &str) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(b"litevla-scaffold\0");
    h.update(seed.to_le_bytes());
    h.update(name.as_bytes());
    h.finalize().into()
}

/// A tensor whose bytes are generated when the safetensors writer asks for them, so at most one
/// tensor is in memory at a time.
struct LazyTensor<'a> {
    spec: &'a TensorSpec,
    init: Init,
    key: [u8; 32],
    /// Pretrained values of the leading elements (whole rows); the rest keep their draw.
    given: &'a [f32],
    dtype: WeightDtype,
    progress: &'a ProgressBar,
}

impl LazyTensor<'_> {
    fn fill_block(&self, block: usize, out: &mut [u8]) {
        let mut rng = ChaCha8Rng::from_seed(self.key);
        rng.set_stream(block as u64);
        for chunk in out.chunks_exact_mut(self.dtype.size()) {
            let z: f32 = StandardNormal.sample(&mut rng);
            self.put(chunk, self.init.apply(z));
        }
    }

    fn put(&self, chunk: &mut [u8], x: f32) {
        match self.dtype {
            WeightDtype::F32 => chunk.copy_from_slice(&x.to_le_bytes()),
            WeightDtype::Bf16 => chunk.copy_from_slice(&half::bf16::from_f32(x).to_le_bytes()),
        }
    }
}

impl View for LazyTensor<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype.safetensors()
    }
    fn shape(&self) -> &[usize] {
        &self.spec.shape
    }
    fn data_len(&self) -> usize {
        self.spec.numel() * self.dtype.size()
    }
    fn data(&self) -> Cow<'_, [u8]> {
        let mut buf = vec![0u8; self.data_len()];
        let block_bytes = BLOCK * self.dtype.size();
        // Blocks wholly covered by given values are not drawn.
        let blocks: Vec<(usize, &mut [u8])> = buf
            .chunks_mut(block_bytes)
            .enumerate()
            .filter(|(i, _)| (i + 1) * BLOCK > self.given.len())
            .collect();
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(blocks.len());
        if threads <= 1 {
            for (i, b) in blocks {
                self.fill_block(i, b);
            }
        } else {
            let mut per_thread: Vec<Vec<(usize, &mut [u8])>> =
                (0..threads).map(|_| Vec::new()).collect();
            for (n, item) in blocks.into_iter().enumerate() {
                per_thread[n % threads].push(item);
            }
            std::thread::scope(|s| {
                for work in per_thread {
                    s.spawn(move || {
                        for (i, b) in work {
                            self.fill_block(i, b);
                        }
                    });
                }
            });
        }
        for (chunk, &x) in buf.chunks_exact_mut(self.dtype.size()).zip(self.given) {
            self.put(chunk, x);
        }
        self.progress.inc(self.spec.numel() as u64);
        Cow::Owned(buf)
    }
}

fn write_weights(cfg: &Idefics3Config, path: &Path, spec: &ScaffoldSpec<'_>) -> Result<()> {
    let (seed, dtype, scheme, progress) = (spec.seed, spec.dtype, spec.init, spec.progress);
    let inventory = tensor_inventory(cfg);
    let by_name: HashMap<&str, &TensorSpec> =
        inventory.iter().map(|s| (s.name.as_str(), s)).collect();
    if let Some(text) = spec.text {
        for (name, values) in text.tensors.iter() {
            let Some(t) = by_name.get(name.as_str()) else {
                return Err(Error::Invalid(format!(
                    "pretrained tensor {name} is not part of the {} checkpoint",
                    cfg.model_type
                )));
            };
            let row: usize = t.shape[1..].iter().product();
            if values.len() > t.numel() || values.len() % row != 0 {
                return Err(Error::Invalid(format!(
                    "pretrained tensor {name}: {} values do not fill whole rows of {:?}",
                    values.len(),
                    t.shape
                )));
            }
        }
        for (name, from) in text.copies.iter() {
            match (by_name.get(name.as_str()), by_name.get(from.as_str())) {
                (Some(a), Some(b)) if a.shape == b.shape => {}
                _ => {
                    return Err(Error::Invalid(format!(
                        "cannot fill {name} from {from}: not two tensors of one shape"
                    )))
                }
            }
        }
    }
    progress.set_length(inventory.iter().map(|s| s.numel() as u64).sum());
    progress.set_position(0);
    progress.set_message(if spec.text.is_some() {
        "weights"
    } else {
        "random weights"
    });
    let tensors = inventory.iter().map(|t| {
        // A copied tensor draws from its source's stream and takes its source's given values.
        let source = spec.text.and_then(|p| p.copies.get(&t.name));
        let from = by_name[source.unwrap_or(&t.name).as_str()];
        let view = LazyTensor {
            spec: t,
            init: scheme.init(from),
            key: tensor_key(seed, &from.name),
            given: spec
                .text
                .and_then(|p| p.tensors.get(&from.name))
                .map_or(&[][..], Vec::as_slice),
            dtype,
            progress,
        };
        (t.name.clone(), view)
    });
    // transformers refuses safetensors without a "format" it knows.
    let mut metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
    // Only a non-default scheme is recorded: HF-init files stay byte-identical to the ones the
    // committed fixtures were made from (their sha256 is checked).
    if scheme != InitScheme::Hf {
        metadata.insert("litevla.init".into(), scheme.name().into());
    }

    safetensors::tensor::serialize_to_file(tensors, Some(metadata.clone()), path).map_err(|e| {
        Error::Tensor {
            path: path.display().to_string(),
            name: "*".into(),
            msg: e.to_string(),
        }
    })?;
    sort_metadata_in_place(path, &metadata)
}

/// safetensors writes `__metadata__` first in the header, in HashMap order, which changes from
/// process to process once there are two keys. Rewrites that object with sorted keys in place:
/// the same pairs reordered have the same length, so the header and every tensor offset stay
/// as they are, and the same scaffold gives the same bytes.
fn sort_metadata_in_place(path: &Path, metadata: &HashMap<String, String>) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom, Write};
    if metadata.len() < 2 {
        return Ok(());
    }
    let sorted: std::collections::BTreeMap<_, _> = metadata.iter().collect();
    let prefix = "{\"__metadata__\":";
    let object = serde_json::to_string(&sorted).expect("a string map serializes");
    let io = |e| Error::io(path, e);
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .map_err(io)?;
    let at = 8 + prefix.len();
    let mut head = vec![0u8; at + object.len() + 1];
    f.read_exact(&mut head).map_err(io)?;
    // What is there must be the same pairs in some order, followed by the tensors.
    let found: Option<HashMap<String, String>> = head[8..]
        .starts_with(prefix.as_bytes())
        .then(|| serde_json::from_slice(&head[at..at + object.len()]).ok())
        .flatten();
    if found.as_ref() != Some(metadata) || !matches!(head[at + object.len()], b',' | b'}') {
        return Err(Error::Tensor {
            path: path.display().to_string(),
            name: "__metadata__".into(),
            msg: "the safetensors header does not start with the metadata written".into(),
        });
    }
    f.seek(SeekFrom::Start(at as u64)).map_err(io)?;
    f.write_all(object.as_bytes()).map_err(io)
}

/// Keys of SmolVLM-256M-Instruct's `config.json` that transformers does not need but the real
/// file carries (transformers' `PretrainedConfig` defaults it serializes in every sub-config,
/// and Idefics3/VLlama3 leftovers). Keys we know only by name (`perceiver_config`,
/// `transformers.js_config`, `_name_or_path`) are left out rather than guessed.
fn pretrained_config_defaults() -> Value {
    serde_json::from_str(PRETRAINED_CONFIG_DEFAULTS).expect("constant JSON parses")
}

const PRETRAINED_CONFIG_DEFAULTS: &str = r#"{
        "_attn_implementation_autoset": false,
        "add_cross_attention": false,
        "bad_words_ids": null,
        "begin_suppress_tokens": null,
        "chunk_size_feed_forward": 0,
        "cross_attention_hidden_size": null,
        "decoder_start_token_id": null,
        "diversity_penalty": 0.0,
        "do_sample": false,
        "early_stopping": false,
        "encoder_no_repeat_ngram_size": 0,
        "exponential_decay_length_penalty": null,
        "finetuning_task": null,
        "forced_bos_token_id": null,
        "forced_eos_token_id": null,
        "id2label": {"0": "LABEL_0", "1": "LABEL_1"},
        "is_decoder": false,
        "is_encoder_decoder": false,
        "label2id": {"LABEL_0": 0, "LABEL_1": 1},
        "length_penalty": 1.0,
        "max_length": 20,
        "min_length": 0,
        "no_repeat_ngram_size": 0,
        "num_beam_groups": 1,
        "num_beams": 1,
        "num_return_sequences": 1,
        "output_attentions": false,
        "output_hidden_states": false,
        "output_scores": false,
        "prefix": null,
        "problem_type": null,
        "pruned_heads": {},
        "remove_invalid_values": false,
        "repetition_penalty": 1.0,
        "return_dict": true,
        "return_dict_in_generate": false,
        "sep_token_id": null,
        "suppress_tokens": null,
        "task_specific_params": null,
        "temperature": 1.0,
        "tf_legacy_loss": false,
        "tie_encoder_decoder": false,
        "tokenizer_class": null,
        "top_k": 50,
        "top_p": 1.0,
        "torchscript": false,
        "typical_p": 1.0,
        "use_bfloat16": false
    }"#;

/// Fill keys of `extra` that `dst` lacks, recursively; `dst`'s own values win.
fn merge_missing(dst: &mut Value, extra: Value) {
    if let (Value::Object(d), Value::Object(e)) = (dst, extra) {
        for (k, v) in e {
            match d.get_mut(&k) {
                Some(existing) => merge_missing(existing, v),
                None => {
                    d.insert(k, v);
                }
            }
        }
    }
}

/// Tile edge (vision image size) and the longest edge HF's processor resizes to (4 tiles, as
/// SmolVLM's 2048 for 512 tiles).
fn tile_sizes(cfg: &Idefics3Config) -> (usize, usize) {
    let tile = cfg.vision_config.image_size;
    (tile, 4 * tile)
}

/// `config.json`: the typed config plus the real file's inert keys.
pub fn hf_config_json(cfg: &Idefics3Config) -> Result<Value> {
    let mut value = serde_json::to_value(cfg).map_err(|e| Error::Invalid(e.to_string()))?;
    let (tile, longest) = tile_sizes(cfg);
    let dtype = cfg.torch_dtype.clone();
    let mut text_extra = pretrained_config_defaults();
    merge_missing(
        &mut text_extra,
        json!({
            "_flash_attn_2_enabled": true,
            "architectures": ["VLlama3ForCausalLM"],
            "attention_dropout": 0.0,
            "is_llama_config": true,
            "neftune_noise_alpha": 0.0,
            "pixel_shuffle_factor": cfg.scale_factor,
            "pretraining_tp": 1,
            "qk_layer_norms": false,
            "rope_interleaved": false,
            "torch_dtype": dtype,
            "use_cache": true,
            "use_resampler": false,
        }),
    );
    let mut vision_extra = pretrained_config_defaults();
    merge_missing(
        &mut vision_extra,
        json!({
            "architectures": null,
            "attention_dropout": 0.0,
            "bos_token_id": null,
            "eos_token_id": null,
            "max_image_size": {"longest_edge": tile},
            "pad_token_id": null,
            "size": {"longest_edge": longest},
            "tie_word_embeddings": false,
            "torch_dtype": null,
            "use_base_siglip": true,
        }),
    );
    merge_missing(
        &mut value,
        json!({
            "text_config": text_extra,
            "use_cache": true,
            "vision_config": vision_extra,
        }),
    );
    Ok(value)
}

/// `preprocessor_config.json`: SmolVLM-256M-Instruct's values (slow Idefics3ImageProcessor,
/// Lanczos, 1/255, mean = std = 0.5), tile sizes from the vision config.
pub fn preprocessor_config_json(cfg: &Idefics3Config) -> Value {
    let (tile, longest) = tile_sizes(cfg);
    json!({
        "do_convert_rgb": true,
        "do_image_splitting": true,
        "do_normalize": true,
        "do_pad": true,
        "do_rescale": true,
        "do_resize": true,
        "image_mean": [0.5, 0.5, 0.5],
        "image_processor_type": "Idefics3ImageProcessor",
        "image_std": [0.5, 0.5, 0.5],
        "max_image_size": {"longest_edge": tile},
        "processor_class": "Idefics3Processor",
        "resample": 1,
        "rescale_factor": 0.00392156862745098,
        "size": {"longest_edge": longest},
    })
}

fn processor_config_json(cfg: &Idefics3Config) -> Value {
    json!({
        "image_seq_len": cfg.image_seq_len(),
        "processor_class": "Idefics3Processor",
    })
}

/// `generation_config.json` as the real checkpoint has it: greedy, stop on `<end_of_utterance>`
/// (bos 0 is inert: the chat template starts with `<|im_start|>` itself).
/// With pretrained SmolLM2 text, `<|im_end|>` (id 2, how SmolLM2-Instruct ends a turn) stops too.
fn generation_config_json(cfg: &Idefics3Config, pretrained: bool) -> Value {
    let eou = cfg.text_config.vocab_size - 1;
    let eos = if pretrained {
        json!([eou, 2])
    } else {
        json!(eou)
    };
    json!({
        "_from_model_config": true,
        "bos_token_id": 0,
        "eos_token_id": eos,
        "pad_token_id": 2,
    })
}

fn write_text(dir: &Path, name: &str, text: &str) -> Result<()> {
    let path = dir.join(name);
    std::fs::write(&path, text).map_err(|e| Error::io(&path, e))
}

fn write_json(dir: &Path, name: &str, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::Invalid(e.to_string()))?;
    write_text(dir, name, &(text + "\n"))
}

/// Write a random-init checkpoint of `preset` (HF's init) into `out_dir`; see
/// [`write_scaffold_with`].
pub fn write_scaffold(
    preset: Preset,
    out_dir: &Path,
    seed: u64,
    dtype: WeightDtype,
    progress: &ProgressBar,
    force: bool,
) -> Result<()> {
    write_scaffold_with(
        preset,
        out_dir,
        seed,
        dtype,
        InitScheme::Hf,
        progress,
        force,
    )
}

/// Write a random-init checkpoint of `preset` into `out_dir`, atomically: everything goes to a
/// staging directory beside it that is renamed into place at the end. An existing non-empty
/// `out_dir` is refused unless `force`, in which case it is replaced as a whole.
pub fn write_scaffold_with(
    preset: Preset,
    out_dir: &Path,
    seed: u64,
    dtype: WeightDtype,
    init: InitScheme,
    progress: &ProgressBar,
    force: bool,
) -> Result<()> {
    let spec = ScaffoldSpec {
        preset,
        seed,
        dtype,
        init,
        text: None,
        progress,
    };
    write_scaffold_spec(&spec, out_dir, force)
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

/// Write the checkpoint `spec` describes into `out_dir`, atomically (see
/// [`write_scaffold_with`]).
pub fn write_scaffold_spec(spec: &ScaffoldSpec<'_>, out_dir: &Path, force: bool) -> Result<()> {
    let progress = spec.progress;
    let staging = crate::fsutil::StagedDir::begin(out_dir, force, "scaffold")?;
    let dir = staging.path();

    let mut cfg = spec.preset.config();
    cfg.torch_dtype = Some(spec.dtype.torch_name().into());

    let trained;
    let tok = match spec.text {
        Some(t) => &t.tokenizer,
        None => {
            progress.set_message("training tokenizer");
            let bpe_vocab = cfg.text_config.vocab_size - tokenizer::N_ADDED;
            trained = tokenizer::build_tokenizer(bpe_vocab)?;
            &trained
        }
    };
    write_text(dir, "tokenizer.json", &tokenizer::tokenizer_json(tok)?)?;
    write_json(
        dir,
        "tokenizer_config.json",
        &tokenizer::tokenizer_config(tok, cfg.text_config.max_position_embeddings),
    )?;
    write_json(
        dir,
        "special_tokens_map.json",
        &tokenizer::special_tokens_map(),
    )?;
    // The real chat_template.json ends without a newline.
    write_text(
        dir,
        "chat_template.json",
        &serde_json::to_string_pretty(&tokenizer::chat_template_json())
            .map_err(|e| Error::Invalid(e.to_string()))?,
    )?;
    write_json(dir, "config.json", &hf_config_json(&cfg)?)?;
    write_json(
        dir,
        "preprocessor_config.json",
        &preprocessor_config_json(&cfg),
    )?;
    write_json(dir, "processor_config.json", &processor_config_json(&cfg))?;
    write_json(
        dir,
        "generation_config.json",
        &generation_config_json(&cfg, spec.text.is_some()),
    )?;
    let weights = dir.join("model.safetensors");
    write_weights(&cfg, &weights, spec)?;
    // The safetensors writer goes through a 0600 temp file; give it the mode the other files got.
    let mode = std::fs::metadata(dir.join("config.json"))
        .map_err(|e| Error::io(dir, e))?
        .permissions();
    std::fs::set_permissions(&weights, mode).map_err(|e| Error::io(&weights, e))?;

    progress.set_message("moving into place");
    staging.commit()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_round_trip_through_config_json() {
        for p in Preset::ALL {
            let cfg = p.config();
            let text = serde_json::to_string(&hf_config_json(&cfg).unwrap()).unwrap();
            let back = Idefics3Config::from_json_str(&text, p.name()).unwrap();
            assert_eq!(back, cfg, "{}", p.name());
            assert_eq!(preset(p.name()).unwrap(), cfg);
        }
        assert!(preset("smolvlm-2b")
            .unwrap_err()
            .to_string()
            .contains("smolvlm-2b"));
    }

    #[test]
    fn tiny_dims_fit_k_quant_blocks() {
        let cfg = Preset::Tiny.config();
        for spec in tensor_inventory(&cfg) {
            if spec.shape.len() >= 2 {
                let row: usize = spec.shape[1..].iter().product();
                assert_eq!(row % 256, 0, "{} row length {row}", spec.name);
            }
        }
        assert_eq!(cfg.image_seq_len(), 16);
        assert_eq!(cfg.text_config.head_dim(), 64);
        assert_eq!(cfg.image_token_id, 2048 + 38);
    }

    #[test]
    fn blocks_do_not_depend_on_threading() {
        let spec = TensorSpec {
            name: "x".into(),
            shape: vec![3 * BLOCK + 5],
            init: Init::Norm,
        };
        let bar = ProgressBar::hidden();
        let t = LazyTensor {
            spec: &spec,
            init: spec.init,
            key: tensor_key(7, "x"),
            given: &[],
            dtype: WeightDtype::F32,
            progress: &bar,
        };
        let all = t.data().into_owned();
        let mut one = vec![0u8; 5 * 4];
        t.fill_block(3, &mut one);
        assert_eq!(&all[3 * BLOCK * 4..], &one[..]);
        let values: Vec<f32> = all
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let mean = values.iter().sum::<f32>() / values.len() as f32;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / values.len() as f32;
        assert!(
            (mean - 1.0).abs() < 0.01 && (var.sqrt() - 0.1).abs() < 0.01,
            "{mean} {var}"
        );
        assert_eq!(bar.position(), spec.numel() as u64);
    }

    #[test]
    fn fan_in_init_scales_weights_by_fan_in_and_keeps_biases_and_norms() {
        let cfg = Preset::Tiny.config();
        let inv = tensor_inventory(&cfg);
        let get = |suffix: &str| inv.iter().find(|s| s.name.ends_with(suffix)).unwrap();
        let fan = InitScheme::FanIn;
        let cases = [
            (
                "text_model.layers.0.mlp.down_proj.weight",
                1.0 / 512f32.sqrt(),
            ),
            (
                "vision_model.embeddings.patch_embedding.weight",
                1.0 / 768f32.sqrt(),
            ),
            (
                "connector.modality_projection.proj.weight",
                1.0 / 4096f32.sqrt(),
            ),
            ("lm_head.weight", 1.0 / 256f32.sqrt()),
            ("embed_tokens.weight", 1.0),
            ("position_embedding.weight", 0.5),
        ];
        for (name, std) in cases {
            assert_eq!(fan.init(get(name)), Init::Normal(std), "{name}");
            assert_eq!(InitScheme::Hf.init(get(name)), get(name).init, "{name}");
        }
        for name in [
            "post_layernorm.weight",
            "post_layernorm.bias",
            "norm.weight",
        ] {
            assert_eq!(fan.init(get(name)), get(name).init, "{name}");
        }
    }

    /// Two metadata keys (`--init fan-in`): the same scaffold twice gives the same bytes, with
    /// the metadata in sorted order (safetensors alone writes HashMap order).
    #[test]
    fn fan_in_scaffold_is_byte_deterministic() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str| {
            let out = dir.path().join(name);
            let bar = ProgressBar::hidden();
            write_scaffold_with(
                Preset::Tiny,
                &out,
                0,
                WeightDtype::F32,
                InitScheme::FanIn,
                &bar,
                false,
            )
            .unwrap();
            std::fs::read(out.join("model.safetensors")).unwrap()
        };
        let runs: Vec<Vec<u8>> = (0..4).map(|i| write(&format!("s{i}"))).collect();
        assert!(runs.iter().all(|r| r == &runs[0]));
        let n = u64::from_le_bytes(runs[0][..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&runs[0][8..8 + n]).unwrap();
        assert!(
            header.starts_with(r#"{"__metadata__":{"format":"pt","litevla.init":"fan-in"},"#),
            "{}",
            &header[..80]
        );
        // Readers still find every tensor where the header says.
        let st = safetensors::SafeTensors::deserialize(&runs[0]).unwrap();
        assert_eq!(st.len(), tensor_inventory(&Preset::Tiny.config()).len());
    }

    #[test]
    fn non_empty_output_is_refused_without_force() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ckpt");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("keep.txt"), "x").unwrap();
        let e = write_scaffold(
            Preset::Tiny,
            &out,
            0,
            WeightDtype::F32,
            &ProgressBar::hidden(),
            false,
        )
        .unwrap_err();
        assert!(matches!(e, Error::NotEmpty(_)), "{e}");
        assert!(out.join("keep.txt").exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
