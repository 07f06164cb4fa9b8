//! `litevla merge`: fold a LoRA adapter into its base, `W' = W + scale * B A` in FP32 for
//! every adapted projection (PEFT's `merge_and_unload`; scale `alpha/r`, or `alpha/sqrt(r)`
//! with rsLoRA), written as an HF-layout checkpoint that litevla, export and transformers load.

use super::hub;
use super::lora::{self, LoraAdapter, WEIGHTS_FILE};
use super::{Idefics3Config, SmolVlm};
use crate::action::contract::{ActionContract, CONTRACT_FILE};
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use indicatif::ProgressBar;
use std::collections::HashMap;
use std::path::PathBuf;

/// The files besides the weights that make an HF checkpoint usable (config, tokenizer,
/// processor, chat template, generation defaults); each is copied when the base has it.
pub(crate) const SIDE_FILES: &[&str] = &[
    "config.json",
    "generation_config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "added_tokens.json",
    "vocab.json",
    "merges.txt",
    "preprocessor_config.json",
    "processor_config.json",
    "chat_template.json",
    "chat_template.jinja",
];

#[derive(Debug, Clone)]
pub struct MergeOptions {
    /// Base checkpoint: a local folder or a Hub repo id.
    pub base: String,
    /// PEFT adapter folder (`adapter_config.json` + `adapter_model.safetensors`).
    pub adapter: PathBuf,
    pub out: PathBuf,
    /// The action contract; default: found beside or above the adapter.
    pub contract: Option<PathBuf>,
    /// Write no contract when none is given or found (e.g. a plain PEFT adapter).
    pub no_contract: bool,
    /// Replace an existing non-empty `out`.
    pub force: bool,
}

#[derive(Debug)]
pub struct MergeReport {
    /// Adapted modules folded into the weights.
    pub merged: Vec<String>,
    /// All tensors written.
    pub tensors: usize,
    /// The LoRA scale applied.
    pub scale: f64,
    pub contract: Option<PathBuf>,
    pub copied: Vec<String>,
}

/// `W + scale * B A`, computed in F32 whatever the stored dtype.
fn merged_weight(w: &Tensor, a: &Tensor, b: &Tensor, scale: f64) -> candle_core::Result<Tensor> {
    w.to_dtype(DType::F32)? + (b.matmul(a)? * scale)?
}

/// Test hook for crash-consistency: `LITEVLA_FAILPOINT=merge:POINT` aborts here, as kill -9 would.
fn failpoint(point: &str) {
    if std::env::var("LITEVLA_FAILPOINT").is_ok_and(|v| v.strip_prefix("merge:") == Some(point)) {
        std::process::abort();
    }
}

pub fn merge(opts: &MergeOptions, progress: &ProgressBar) -> Result<MergeReport> {
    let files = hub::resolve(&opts.base)?;
    let cfg = Idefics3Config::from_file(&files.config)?;
    let contract_path =
        lora::contract_path(&opts.adapter, opts.contract.as_deref(), opts.no_contract)?;
    let contract = contract_path
        .as_ref()
        .map(|p| ActionContract::load_for_tokenizer(p, &files.tokenizer))
        .transpose()?;

    // An existing output is refused before any heavy work.
    let staging = crate::fsutil::StagedDir::begin(&opts.out, opts.force, "merge")?;
    failpoint("staged");

    // Loading the adapter onto the base model checks it as fine-tune and infer do: PEFT
    // options, a tensor for every targeted module, shapes, no tensor without a module.
    progress.set_message("loading base and adapter");
    let (adapter, scale) = {
        let mut model = SmolVlm::from_checkpoint(&files, &cfg, &Device::Cpu)?;
        let adapter = LoraAdapter::load(&mut model, &opts.adapter)?;
        let scale = adapter.config.scale();
        (adapter, scale)
    };

    let weights_name = files.weights_label();
    let st = files.mmap_weights()?;
    let load = |name: &str| {
        st.load(name, &Device::Cpu).map_err(|e| Error::Tensor {
            path: weights_name.clone(),
            name: name.to_string(),
            msg: e.to_string(),
        })
    };
    // Every tensor of the base under its own name and dtype; adapted weights replaced.
    let mut out: HashMap<String, Tensor> = HashMap::new();
    progress.set_length((adapter.params.len() + 1) as u64);
    progress.set_message("merging");
    let mut merged = Vec::new();
    for p in &adapter.params {
        let name = format!("{}.weight", p.module);
        let w =
            merged_weight(&load(&name)?, p.a.as_tensor(), p.b.as_tensor(), scale).map_err(|e| {
                Error::Tensor {
                    path: opts.adapter.join(WEIGHTS_FILE).display().to_string(),
                    name: name.clone(),
                    msg: e.to_string(),
                }
            })?;
        out.insert(name, w);
        merged.push(p.module.clone());
        progress.inc(1);
    }
    drop(adapter);
    for (name, _) in st.tensors() {
        if let std::collections::hash_map::Entry::Vacant(slot) = out.entry(name) {
            let t = load(slot.key())?;
            slot.insert(t);
        }
    }

    progress.set_message("writing");
    let dir = staging.path();
    let weights = dir.join("model.safetensors");
    candle_core::safetensors::save(&out, &weights).map_err(|e| Error::Weights {
        path: weights.display().to_string(),
        msg: e.to_string(),
    })?;
    failpoint("weights");
    let mut copied = Vec::new();
    for name in SIDE_FILES {
        let src = files.dir.join(name);
        if src.is_file() {
            let dst = dir.join(name);
            std::fs::copy(&src, &dst).map_err(|e| Error::io(&src, e))?;
            copied.push(name.to_string());
        }
    }
    if let Some(c) = &contract {
        c.save(&dir.join(CONTRACT_FILE))?;
    }
    failpoint("side-files");
    staging.commit()?;
    progress.inc(1);
    Ok(MergeReport {
        merged,
        tensors: out.len(),
        scale,
        contract: contract_path,
        copied,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merged_weight_is_w_plus_scaled_ba() {
        let dev = Device::Cpu;
        let w = Tensor::new(&[[1f32, 2.0, 3.0], [4.0, 5.0, 6.0]], &dev).unwrap();
        let a = Tensor::new(&[[1f32, 0.0, -1.0]], &dev).unwrap(); // (r=1, in=3)
        let b = Tensor::new(&[[2f32], [0.5]], &dev).unwrap(); // (out=2, r=1)
        let m = merged_weight(&w.to_dtype(DType::BF16).unwrap(), &a, &b, 3.0).unwrap();
        assert_eq!(m.dtype(), DType::F32);
        assert_eq!(
            m.to_vec2::<f32>().unwrap(),
            vec![vec![7.0, 2.0, -3.0], vec![5.5, 5.0, 4.5]]
        );
    }
}
