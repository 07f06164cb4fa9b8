//! The HF files beside the weights: `config.json` (with the keys the real SmolVLM file carries),
//! the processor files and `generation_config.json`, as transformers writes them.

use crate::model::config::Idefics3Config;
use crate::{Error, Result};
use serde_json::{json, Value};
use std::path::Path;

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

pub(super) fn processor_config_json(cfg: &Idefics3Config) -> Value {
    json!({
        "image_seq_len": cfg.image_seq_len(),
        "processor_class": "Idefics3Processor",
    })
}

/// `generation_config.json` as the real checkpoint has it: greedy, stop on `<end_of_utterance>`
/// (bos 0 is inert: the chat template starts with `<|im_start|>` itself).
/// With pretrained SmolLM2 text, `<|im_end|>` (id 2, how SmolLM2-Instruct ends a turn) stops too.
pub(super) fn generation_config_json(cfg: &Idefics3Config, pretrained: bool) -> Value {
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

pub(super) fn write_text(dir: &Path, name: &str, text: &str) -> Result<()> {
    let path = dir.join(name);
    std::fs::write(&path, text).map_err(|e| Error::io(&path, e))
}

pub(super) fn write_json(dir: &Path, name: &str, value: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| Error::Invalid(e.to_string()))?;
    write_text(dir, name, &(text + "\n"))
}
