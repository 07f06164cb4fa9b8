//! A checkpoint holding what an exported pair computes with (`fine-tune --quantized-base`):
//! every text tensor dequantized from the text GGUF (the values llama.cpp multiplies by), every
//! vision and connector tensor as the mmproj stores it, both in HF layout (q/k rows back in
//! rotate-half order). A LoRA trained over it learns the correction on top of the rounded
//! weights, not the full-precision ones it would be merged into on the paper's route.
//!
//! Config, tokenizer and processor files are copied from the checkpoint the pair was
//! exported from; the export manifest, when beside the text file, must name that checkpoint's
//! weights. The folder carries [`QuantizedBase`], which the trainer copies into its adapter.

use super::gguf::GgufFile;
use crate::artifact::{FileDigest, Manifest, QuantizedBase, QUANTIZED_BASE_FILE};
use crate::export::names::{self, Part};
use crate::model::hub;
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// The checkpoint files that are not weights, copied as they are. Not its action contract:
/// the adapter trained here brings its own, and two would have to agree at load.
const COPIED: &[&str] = &[
    "config.json",
    "generation_config.json",
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "preprocessor_config.json",
    "processor_config.json",
    "chat_template.json",
];

/// Writes the dequantized checkpoint of `base` (the checkpoint `text` + `mmproj` were exported
/// from) to `out`, atomically. An `out` whose record already names these exact files is kept.
pub fn dequantized_base(
    base: &str,
    text: &Path,
    mmproj: &Path,
    out: &Path,
    progress: &indicatif::ProgressBar,
) -> Result<QuantizedBase> {
    let files = hub::resolve(base)?;
    let (text_digest, mm_digest) = (FileDigest::of(text)?, FileDigest::of(mmproj)?);
    if let Some(old) = QuantizedBase::in_dir(out)? {
        if old.text.same_bytes(&text_digest) && old.mmproj.same_bytes(&mm_digest) {
            return Ok(old);
        }
    }
    check_exported_from(text, &files)?;

    let st = files.mmap_weights()?;
    let names = hub::CheckpointFiles::tensor_shapes(&st);
    let mut text_file = GgufFile::open(text)?;
    let mut mm_file = GgufFile::open(mmproj)?;
    let mut text_types = BTreeMap::new();
    let mut tensors = HashMap::new();
    progress.set_length(names.len() as u64);
    progress.set_position(0);
    progress.set_message("dequantizing");
    for (hf, shape) in names {
        progress.inc(1);
        if hf.ends_with(".rotary_emb.inv_freq") {
            continue;
        }
        let (rule, gguf_name) = names::map(&hf).ok_or_else(|| Error::Tensor {
            path: files.weights_label(),
            name: hf.clone(),
            msg: "no GGUF name for this tensor (not a SmolVLM/Idefics3 weight)".into(),
        })?;
        let g = match rule.part {
            Part::Text => &mut text_file,
            Part::Mmproj => &mut mm_file,
        };
        let stored = g.tensor_type(&gguf_name).ok_or_else(|| Error::Tensor {
            path: g.path().display().to_string(),
            name: gguf_name.clone(),
            msg: format!("missing (the checkpoint has {hf})"),
        })?;
        let t = g.hf_tensor(&gguf_name, rule.transform)?;
        if t.shape != shape {
            return Err(Error::Tensor {
                path: g.path().display().to_string(),
                name: gguf_name,
                msg: format!("shape {:?}, but {hf} is {shape:?}", t.shape),
            });
        }
        if rule.part == Part::Text {
            *text_types.entry(format!("{stored:?}")).or_insert(0) += 1;
        }
        let tensor = Tensor::from_vec(t.data, shape, &Device::Cpu)?;
        tensors.insert(hf, tensor);
    }

    let staged = crate::fsutil::StagedDir::begin(out, true, "dequantize")?;
    for name in COPIED {
        let src = files.dir.join(name);
        if src.is_file() {
            let dst = staged.path().join(name);
            std::fs::copy(&src, &dst).map_err(|e| Error::io(&src, e))?;
        }
    }
    crate::fsutil::save_safetensors_atomic(&tensors, &staged.path().join("model.safetensors"))?;
    let record = QuantizedBase {
        text: text_digest,
        mmproj: mm_digest,
        source: files.source.clone(),
        text_types,
    };
    record.save(&staged.path().join(QUANTIZED_BASE_FILE))?;
    staged.commit()?;
    Ok(record)
}

/// The export manifest beside `text`, when there is one, must list `files`' weights among its
/// inputs: a pair exported from another checkpoint would pair its text with our config.
fn check_exported_from(text: &Path, files: &hub::CheckpointFiles) -> Result<()> {
    let Some((manifest, m)) = Manifest::beside(text)? else {
        tracing::warn!(
            "no export manifest beside {}: that it was exported from {} is not checked",
            text.display(),
            files.source
        );
        return Ok(());
    };
    for w in &files.weights {
        let d = FileDigest::of(w)?;
        if !m.inputs.iter().any(|i| i.same_bytes(&d)) {
            return Err(Error::Integrity {
                path: text.display().to_string(),
                msg: format!(
                    "{} says it was exported from {}, whose weights are not {} (sha256 {}): \
                     pass the base checkpoint the pair was exported from",
                    manifest.display(),
                    m.source,
                    w.display(),
                    d.sha256
                ),
            });
        }
    }
    Ok(())
}
