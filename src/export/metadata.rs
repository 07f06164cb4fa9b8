//! GGUF metadata as convert_hf_to_gguf.py writes it for SmolVLM (text: `LlamaModel` +
//! `_set_vocab_gpt2` + `gguf.SpecialVocab`; mmproj: `SmolVLMModel`), plus the `litevla.*`
//! action-contract keys.

use crate::action::contract::ActionContract;
use crate::model::Idefics3Config;
use crate::{Error, Result};
use candle_core::quantized::gguf_file::Value;
use serde_json::Value as Json;
use std::path::Path;

/// `general.quantization_version` (`GGML_QUANT_VERSION`).
const QUANT_VERSION: u32 = 2;
/// gguf `TokenType`.
const NORMAL: i32 = 1;
const CONTROL: i32 = 3;
const USER_DEFINED: i32 = 4;
const UNUSED: i32 = 5;
/// The tokens mtmd looks up by text for idefics3 (a missing one fails decoding, llama.cpp
/// issue 27190); `<image>` is what the HF processor and our candle model use.
pub const IMAGE_TOKENS: [&str; 4] = [
    "<fake_token_around_image>",
    "<global-img>",
    "<row_1_col_1>",
    "<image>",
];

pub type Meta = Vec<(String, Value)>;

fn s(v: &str) -> Value {
    Value::String(v.to_string())
}

fn read_json(path: &Path) -> Result<Json> {
    let text = crate::fsutil::read_text(path)?;
    serde_json::from_str(&text).map_err(|e| Error::Config {
        path: path.display().to_string(),
        msg: e.to_string(),
    })
}

fn u32_of(n: usize, what: &str) -> Result<Value> {
    u32::try_from(n)
        .map(Value::U32)
        .map_err(|_| Error::Invalid(format!("{what} = {n} does not fit GGUF u32")))
}

/// Keys common to both files.
fn general(arch: &str, kind: &str, name: &str, file_type: u32) -> Meta {
    vec![
        ("general.architecture".into(), s(arch)),
        ("general.type".into(), s(kind)),
        ("general.name".into(), s(name)),
        ("general.file_type".into(), Value::U32(file_type)),
        (
            "general.quantization_version".into(),
            Value::U32(QUANT_VERSION),
        ),
    ]
}

/// The text file's keys (llama hparams + GPT-2 BPE tokenizer).
pub fn text(cfg: &Idefics3Config, dir: &Path, name: &str, file_type: u32) -> Result<Meta> {
    let t = &cfg.text_config;
    let mut m = general("llama", "model", name, file_type);
    let u = |k: &str, n: usize| u32_of(n, k).map(|v| (format!("llama.{k}"), v));
    m.push(u("block_count", t.num_hidden_layers)?);
    m.push(u("context_length", t.max_position_embeddings)?);
    m.push(u("embedding_length", t.hidden_size)?);
    m.push(u("feed_forward_length", t.intermediate_size)?);
    m.push(u("attention.head_count", t.num_attention_heads)?);
    m.push(u("attention.head_count_kv", t.num_kv_heads())?);
    m.push((
        "llama.rope.freq_base".into(),
        Value::F32(t.rope_theta as f32),
    ));
    m.push((
        "llama.attention.layer_norm_rms_epsilon".into(),
        Value::F32(t.rms_norm_eps as f32),
    ));
    // transformers' LlamaConfig.to_dict always carries head_dim, so convert writes these.
    m.push(u("attention.key_length", t.head_dim())?);
    m.push(u("attention.value_length", t.head_dim())?);
    m.push(u("vocab_size", t.vocab_size)?);
    m.push(u("rope.dimension_count", t.head_dim())?);
    if let Some(scaling) = t.rope_scaling.as_ref().filter(|v| !v.is_null()) {
        return Err(Error::Config {
            path: dir.join("config.json").display().to_string(),
            msg: format!("rope_scaling {scaling} is not supported by the exporter"),
        });
    }
    tokenizer(&mut m, dir, t.vocab_size)?;
    Ok(m)
}

fn tokenizer(m: &mut Meta, dir: &Path, vocab_size: usize) -> Result<()> {
    let tok_path = dir.join("tokenizer.json");
    let tok = read_json(&tok_path)?;
    let bad = |msg: String| Error::Tokenizer {
        path: tok_path.display().to_string(),
        msg,
    };
    let vocab = tok["model"]["vocab"]
        .as_object()
        .ok_or_else(|| bad("no model.vocab object (not a BPE tokenizer)".into()))?;
    let mut tokens: Vec<Option<(String, i32)>> = vec![None; vocab_size];
    let mut put = |id: u64, text: &str, ty: i32| -> Result<()> {
        let slot = tokens.get_mut(id as usize).ok_or_else(|| {
            bad(format!(
                "token {text:?} has id {id} >= vocab_size {vocab_size}"
            ))
        })?;
        *slot = Some((text.to_string(), ty));
        Ok(())
    };
    for (text, id) in vocab {
        let id = id
            .as_u64()
            .ok_or_else(|| bad(format!("bad id for {text:?}")))?;
        put(id, text, NORMAL)?;
    }
    let mut added_ids = std::collections::HashMap::new();
    for a in tok["added_tokens"].as_array().into_iter().flatten() {
        let (Some(id), Some(text)) = (a["id"].as_u64(), a["content"].as_str()) else {
            return Err(bad(format!("malformed added token {a}")));
        };
        let special = a["special"].as_bool().unwrap_or(false);
        if special || looks_special(text) {
            put(id, text, CONTROL)?;
        } else {
            put(id, &text.replace('\u{2581}', " "), USER_DEFINED)?;
        }
        added_ids.entry(text.to_string()).or_insert(id);
    }
    for needed in IMAGE_TOKENS {
        if !added_ids.contains_key(needed) && !vocab.contains_key(needed) {
            return Err(bad(format!(
                "missing {needed}, which llama.cpp's idefics3 image layout needs"
            )));
        }
    }
    let (texts, types): (Vec<Value>, Vec<Value>) = tokens
        .into_iter()
        .enumerate()
        .map(|(i, t)| {
            let (text, ty) = t.unwrap_or_else(|| (format!("[PAD{i}]"), UNUSED));
            (Value::String(text), Value::I32(ty))
        })
        .unzip();
    let merges = tok["model"]["merges"]
        .as_array()
        .ok_or_else(|| bad("no model.merges".into()))?
        .iter()
        .map(|mg| match mg {
            Json::String(x) => Ok(Value::String(x.clone())),
            // Pair form (transformers >= 4.45): spaces inside a part become U+0120, as gguf-py does.
            Json::Array(p) if p.len() == 2 => {
                let parts: Option<Vec<String>> = p
                    .iter()
                    .map(|x| x.as_str().map(|x| x.replace(' ', "\u{120}")))
                    .collect();
                parts
                    .map(|p| Value::String(p.join(" ")))
                    .ok_or_else(|| bad(format!("bad merge {mg}")))
            }
            _ => Err(bad(format!("bad merge {mg}"))),
        })
        .collect::<Result<Vec<_>>>()?;
    m.push(("tokenizer.ggml.model".into(), s("gpt2")));
    // convert fingerprints the pre-tokenizer by hashing an encoding; ours is SmolLM's
    // (Digits + ByteLevel), which llama.cpp calls "smollm".
    m.push(("tokenizer.ggml.pre".into(), s("smollm")));
    m.push(("tokenizer.ggml.tokens".into(), Value::Array(texts)));
    m.push(("tokenizer.ggml.token_type".into(), Value::Array(types)));
    m.push(("tokenizer.ggml.merges".into(), Value::Array(merges)));

    let tc_path = dir.join("tokenizer_config.json");
    let tc = read_json(&tc_path)?;
    // A ByteLevel post-processor adds nothing: gguf-py (as vendored with convert) then writes
    // add_bos/add_eos = false, and tokenizer_config's add_*_token no longer count.
    let pp = &tok["post_processor"];
    let byte_level = std::iter::once(pp)
        .chain(pp["processors"].as_array().into_iter().flatten())
        .any(|p| p["type"] == "ByteLevel");
    // gguf.SpecialVocab: tokenizer_config's *_token resolved through added_tokens first, then
    // config.json's *_token_id (root, else text_config).
    let cfg = read_json(&dir.join("config.json"))?;
    for (typ, key) in [
        ("bos", "bos_token_id"),
        ("eos", "eos_token_id"),
        ("unk", "unknown_token_id"),
        ("sep", "seperator_token_id"),
        ("pad", "padding_token_id"),
        ("cls", "cls_token_id"),
        ("mask", "mask_token_id"),
    ] {
        let from_tc = match &tc[format!("{typ}_token")] {
            Json::String(x) => Some(x.as_str()),
            Json::Object(o) => o.get("content").and_then(|c| c.as_str()),
            _ => None,
        }
        .and_then(|content| added_ids.get(content).copied());
        let from_cfg = || {
            let k = format!("{typ}_token_id");
            cfg.get(&k)
                .filter(|v| !v.is_null())
                .or_else(|| cfg["text_config"].get(&k))
                .and_then(|v| v.as_u64())
        };
        // _set_vocab_gpt2 gives SpecialVocab no n_vocab, so no range check (llama.cpp warns
        // about and ignores an id outside the vocab).
        let id = from_tc.or_else(from_cfg);
        if let Some(id) = id {
            m.push((format!("tokenizer.ggml.{key}"), Value::U32(id as u32)));
        }
        let from_pp = (byte_level && matches!(typ, "bos" | "eos")).then_some(false);
        if let Some(add) = from_pp.or_else(|| tc[format!("add_{typ}_token")].as_bool()) {
            m.push((format!("tokenizer.ggml.add_{typ}_token"), Value::Bool(add)));
        }
    }
    if let Some(add) = tc["add_prefix_space"].as_bool() {
        m.push(("tokenizer.ggml.add_space_prefix".into(), Value::Bool(add)));
    }
    let template = match tc["chat_template"].as_str() {
        Some(t) => Some(t.to_string()),
        None => {
            let p = dir.join("chat_template.json");
            if p.is_file() {
                read_json(&p)?["chat_template"].as_str().map(String::from)
            } else {
                None
            }
        }
    };
    if let Some(t) = template {
        m.push(("tokenizer.chat_template".into(), Value::String(t)));
    }
    Ok(())
}

/// convert_hf_to_gguf.py `does_token_look_special`.
fn looks_special(t: &str) -> bool {
    matches!(t, "<pad>" | "<mask>" | "<2mass>" | "[@BOS@]")
        || (t.starts_with("<|") && t.ends_with("|>"))
        || (t.starts_with("<\u{ff5c}") && t.ends_with("\u{ff5c}>"))
        || (t.starts_with("<unused") && t.ends_with('>'))
}

/// The mmproj file's keys. `preproc_image_size` is the tile size, so mtmd makes the canonical
/// 1 tile + overview layout our processor trains with (convert would copy
/// `size.longest_edge` instead).
pub fn mmproj(cfg: &Idefics3Config, dir: &Path, name: &str, file_type: u32) -> Result<Meta> {
    let v = &cfg.vision_config;
    let mut m = general("clip", "mmproj", name, file_type);
    m.push(("clip.has_vision_encoder".into(), Value::Bool(true)));
    m.push(("clip.projector_type".into(), s("idefics3")));
    let u = |k: &str, n: usize| u32_of(n, k).map(|x| (format!("clip.{k}"), x));
    m.push(u("vision.projection_dim", cfg.text_config.hidden_size)?);
    m.push(u("vision.image_size", v.image_size)?);
    m.push(u("vision.patch_size", v.patch_size)?);
    m.push(u("vision.embedding_length", v.hidden_size)?);
    m.push(u("vision.feed_forward_length", v.intermediate_size)?);
    m.push(u("vision.block_count", v.num_hidden_layers)?);
    m.push(u("vision.attention.head_count", v.num_attention_heads)?);
    m.push((
        "clip.vision.attention.layer_norm_epsilon".into(),
        Value::F32(v.layer_norm_eps as f32),
    ));
    let pp_path = dir.join("preprocessor_config.json");
    let pp = read_json(&pp_path)?;
    for key in ["image_mean", "image_std"] {
        let vals: Option<Vec<Value>> = pp[key].as_array().map(|a| {
            a.iter()
                .filter_map(|x| x.as_f64())
                .map(|x| Value::F32(x as f32))
                .collect()
        });
        match vals {
            Some(vals) if vals.len() == 3 => {
                m.push((format!("clip.vision.{key}"), Value::Array(vals)))
            }
            _ => {
                return Err(Error::Config {
                    path: pp_path.display().to_string(),
                    msg: format!("{key} must be 3 numbers"),
                })
            }
        }
    }
    m.push(u("vision.projector.scale_factor", cfg.scale_factor)?);
    m.push(("clip.use_gelu".into(), Value::Bool(true)));
    m.push(u("vision.preproc_image_size", v.image_size)?);
    Ok(m)
}

/// The action contract as `litevla.*` keys: the whole JSON (what a runtime compares) plus the
/// fields a person reads with a GGUF dump.
pub fn contract(c: &ActionContract) -> Meta {
    let strs = |v: &[String]| Value::Array(v.iter().map(|x| s(x)).collect());
    let codec = match &c.codec {
        crate::action::CodecSpec::Bins(_) => "bins",
        crate::action::CodecSpec::Text(_) => "text",
    };
    vec![
        (crate::artifact::CONTRACT_KEY.into(), s(&c.to_json())),
        (
            "litevla.contract.version".into(),
            Value::U32(c.contract_version),
        ),
        ("litevla.contract.codec".into(), s(codec)),
        (
            "litevla.contract.action_names".into(),
            strs(&c.action_names),
        ),
        ("litevla.contract.units".into(), strs(&c.units)),
        (
            "litevla.contract.limits".into(),
            Value::Array(
                c.limits
                    .iter()
                    .flat_map(|i| [Value::F32(i.min), Value::F32(i.max)])
                    .collect(),
            ),
        ),
        (
            "litevla.contract.token_ids".into(),
            Value::Array(c.used_token_ids().into_iter().map(Value::U32).collect()),
        ),
        (
            "litevla.contract.end_token_id".into(),
            Value::U32(c.end_token_id),
        ),
        (
            "litevla.contract.token_fingerprint".into(),
            s(&c.token_fingerprint),
        ),
    ]
}
