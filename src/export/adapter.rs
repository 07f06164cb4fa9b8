//! A PEFT LoRA adapter as llama.cpp's adapter GGUF (`litevla export-adapter`), as stock
//! `convert_lora_to_gguf.py` writes it: `general.type = adapter`, `adapter.type = lora`,
//! `adapter.lora.alpha`, and per adapted weight `<gguf name>.lora_a` (PEFT's A, `[r, in]`) and
//! `.lora_b` (B, `[out, r]`, its rows in llama.cpp's q/k order, as convert permutes them), in
//! the order of PEFT's sorted tensor names. llama.cpp applies it over any base file of the
//! same architecture, quantized or not: `y = W x + (alpha / r) * scale * B (A x)`.
//!
//! After the stock keys come litevla's: the action contract the adapter was trained with, and,
//! for an adapter trained over a dequantized pair (`fine-tune --quantized-base`), the sha256 of
//! that text file and mmproj, which the runtime compares with the files it is given.

use super::gguf::{self as writer, StoreType, TensorHeader};
use super::metadata::{self, Meta};
use super::names::{self, Part, Transform};
use crate::action::ActionContract;
use crate::artifact::{FileDigest, QuantizedBase, ADAPTER_BASE_KEY, ADAPTER_MMPROJ_KEY};
use crate::model::lora::{self, tensor_name};
use crate::{Error, Result};
use candle_core::quantized::gguf_file::Value;
use std::path::PathBuf;

/// `general.quantization_version` (`GGML_QUANT_VERSION`), which convert writes here too.
const QUANT_VERSION: u32 = 2;

#[derive(Debug, Clone)]
pub struct AdapterExport {
    /// PEFT adapter folder (`adapter_config.json` + `adapter_model.safetensors`).
    pub adapter: PathBuf,
    /// The text GGUF the adapter will run on: its head counts order the q/k rows, and an
    /// adapter trained over a quantized base must name this file.
    pub base: PathBuf,
    pub out: PathBuf,
    pub store: StoreType,
    /// `general.name`; convert derives it from the folder name with gguf-py's heuristics.
    pub name: String,
    /// The contract the adapter was trained with; `None` writes none (a foreign adapter).
    pub contract: Option<ActionContract>,
}

#[derive(Debug, Clone)]
pub struct AdapterReport {
    pub out: FileDigest,
    /// Adapted weights (two tensors each).
    pub modules: usize,
    pub rank: usize,
    pub alpha: f64,
    /// The quantized pair the adapter is bound to, when it was trained over one.
    pub bound_to: Option<QuantizedBase>,
}

/// One adapted weight: its GGUF name and the PEFT tensors.
struct Module {
    gguf: String,
    transform: Transform,
    a: String,
    b: String,
}

pub fn export_adapter(opts: &AdapterExport) -> Result<AdapterReport> {
    let config = lora::read_config(&opts.adapter)?;
    if config.use_rslora {
        return Err(Error::Config {
            path: opts.adapter.join(lora::CONFIG_FILE).display().to_string(),
            msg: "use_rslora: llama.cpp scales an adapter by alpha / r only".into(),
        });
    }
    let (w_path, tensors) = lora::read_weights(&opts.adapter)?;
    let wname = w_path.display().to_string();
    let base = super::read_content(&opts.base)?;
    let head_count = |key: &str| -> Result<usize> {
        let v = base.metadata.get(key).ok_or_else(|| Error::Config {
            path: opts.base.display().to_string(),
            msg: format!("key {key}: missing (not a llama text GGUF)"),
        })?;
        v.to_u32().map(|n| n as usize).map_err(|e| Error::Config {
            path: opts.base.display().to_string(),
            msg: format!("key {key}: {e}"),
        })
    };
    let arch = base
        .metadata
        .get("general.architecture")
        .and_then(|v| v.to_string().ok())
        .cloned()
        .unwrap_or_default();
    if arch != "llama" {
        return Err(Error::Config {
            path: opts.base.display().to_string(),
            msg: format!("general.architecture {arch:?}: the adapter applies to a llama text file"),
        });
    }
    let n_head = head_count("llama.attention.head_count")?;
    let n_head_kv = match base.metadata.get("llama.attention.head_count_kv") {
        Some(_) => head_count("llama.attention.head_count_kv")?,
        None => n_head,
    };

    let bound_to = QuantizedBase::in_dir(&opts.adapter)?;
    let base_digest = FileDigest::of(&opts.base)?;
    if let Some(q) = &bound_to {
        if !q.text.same_bytes(&base_digest) {
            return Err(Error::Integrity {
                path: opts.base.display().to_string(),
                msg: format!(
                    "the adapter {} was trained over {} (sha256 {}), not this file (sha256 {}): \
                     export it against the base it was trained on",
                    opts.adapter.display(),
                    q.text.path,
                    q.text.sha256,
                    base_digest.sha256
                ),
            });
        }
    }

    let modules = plan(&tensors, &wname)?;
    let mut headers = Vec::new();
    for m in &modules {
        for (peft, suffix) in [(&m.a, "lora_a"), (&m.b, "lora_b")] {
            let shape = tensors[peft].dims().to_vec();
            if shape.len() != 2 || shape.contains(&0) {
                return Err(Error::Tensor {
                    path: wname.clone(),
                    name: peft.clone(),
                    msg: format!("shape {shape:?}: a LoRA factor is a non-empty matrix"),
                });
            }
            headers.push(TensorHeader {
                name: format!("{}.{suffix}", m.gguf),
                shape,
                store: opts.store,
            });
        }
    }
    let rank = modules
        .first()
        .map(|m| tensors[&m.a].dims()[0])
        .unwrap_or(config.r);

    let mut meta: Meta = vec![
        ("general.architecture".into(), Value::String("llama".into())),
        ("general.type".into(), Value::String("adapter".into())),
        ("adapter.type".into(), Value::String("lora".into())),
        ("general.name".into(), Value::String(opts.name.clone())),
        ("adapter.lora.alpha".into(), Value::F32(config.alpha as f32)),
        (
            "general.quantization_version".into(),
            Value::U32(QUANT_VERSION),
        ),
    ];
    if let Some(c) = &opts.contract {
        meta.extend(metadata::contract(c));
    }
    if let Some(q) = &bound_to {
        meta.push((
            ADAPTER_BASE_KEY.into(),
            Value::String(q.text.sha256.clone()),
        ));
        meta.push((
            ADAPTER_MMPROJ_KEY.into(),
            Value::String(q.mmproj.sha256.clone()),
        ));
    }

    let data = |i: usize| -> Result<Vec<u8>> {
        let m = &modules[i / 2];
        let peft = if i.is_multiple_of(2) { &m.a } else { &m.b };
        let t = &tensors[peft];
        let v = t
            .to_dtype(candle_core::DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| Error::Tensor {
                path: wname.clone(),
                name: peft.clone(),
                msg: e.to_string(),
            })?;
        // convert's LlamaModel.permute reshapes the whole product B A by its rows, which for
        // the factors moves B's rows and leaves A alone.
        let heads = match (i % 2, m.transform) {
            (1, Transform::PermuteQ) => Some(n_head),
            (1, Transform::PermuteK) => Some(n_head_kv),
            _ => None,
        };
        let v = match heads {
            Some(h) => {
                let (rows, cols) = (t.dims()[0], t.dims()[1]);
                if h == 0 || rows % (2 * h) != 0 {
                    return Err(Error::Tensor {
                        path: wname.clone(),
                        name: peft.clone(),
                        msg: format!("{rows} rows do not split into {h} heads of pairs"),
                    });
                }
                names::permute_rows(&v, h, cols)
            }
            None => v,
        };
        Ok(opts.store.encode(&v))
    };
    if let Some(dir) = opts.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    writer::write_file(&opts.out, &meta, &headers, data)?;
    Ok(AdapterReport {
        out: FileDigest::of(&opts.out)?,
        modules: modules.len(),
        rank,
        alpha: config.alpha,
        bound_to,
    })
}

/// The adapted weights in convert's order (PEFT's tensor names sorted), each with both factors
/// present; anything llama.cpp cannot apply to the text file is refused by name.
fn plan(
    tensors: &std::collections::HashMap<String, candle_core::Tensor>,
    wname: &str,
) -> Result<Vec<Module>> {
    let mut peft: Vec<&String> = tensors.keys().collect();
    peft.sort();
    let mut modules: Vec<Module> = Vec::new();
    for name in peft {
        let bad = |msg: String| Error::Tensor {
            path: wname.to_string(),
            name: name.clone(),
            msg,
        };
        let module = ["lora_A", "lora_B"].iter().find_map(|w| {
            name.strip_prefix("base_model.model.")
                .and_then(|n| n.strip_suffix(&format!(".{w}.weight")))
        });
        let Some(module) = module else {
            return Err(bad(
                "not a LoRA factor (base_model.model.<module>.lora_A/lora_B.weight)".into(),
            ));
        };
        if modules
            .last()
            .is_some_and(|m| m.a == tensor_name(module, "lora_A"))
        {
            continue;
        }
        let hf = format!("{module}.weight");
        let (rule, gguf) = names::map(&hf)
            .ok_or_else(|| bad(format!("{hf} is not a SmolVLM weight llama.cpp knows")))?;
        // llama.cpp adapts every text matmul (build_lora_mm), the output head included; the
        // embedding lookup takes another layout, which litevla's LoRA never trains.
        if rule.part != Part::Text || !(gguf.starts_with("blk.") || gguf == "output.weight") {
            return Err(bad(format!(
                "{hf} is not a projection of the text model: llama.cpp applies adapters to the \
                 text GGUF's matmuls only (train with lora.targets = [\"text\"] and \
                 \"lm_head\", or merge instead)"
            )));
        }
        let (a, b) = (tensor_name(module, "lora_A"), tensor_name(module, "lora_B"));
        for f in [&a, &b] {
            if !tensors.contains_key(f) {
                return Err(Error::Tensor {
                    path: wname.to_string(),
                    name: f.clone(),
                    msg: format!("missing: {hf} needs both LoRA factors"),
                });
            }
        }
        modules.push(Module {
            gguf,
            transform: rule.transform,
            a,
            b,
        });
    }
    if modules.is_empty() {
        return Err(Error::Weights {
            path: wname.to_string(),
            msg: "no LoRA factors".into(),
        });
    }
    Ok(modules)
}
