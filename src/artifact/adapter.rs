//! What binds a LoRA adapter to the quantized base it was trained over: the record the
//! dequantized checkpoint carries (and every adapter trained on it copies), and the GGUF key
//! the exported adapter holds, which the runtime compares with the base file it is given.

use super::FileDigest;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// In a dequantized checkpoint folder and in the adapter folders trained over it.
pub const QUANTIZED_BASE_FILE: &str = "quantized_base.json";
/// sha256 of the text GGUF an exported adapter applies to.
pub const ADAPTER_BASE_KEY: &str = "litevla.adapter.base_sha256";
/// sha256 of the mmproj that pairs with that base (the vision weights the adapter saw).
pub const ADAPTER_MMPROJ_KEY: &str = "litevla.adapter.mmproj_sha256";

/// The quantized pair a checkpoint's weights were read back from (text tensors dequantized,
/// vision tensors as the mmproj stores them), and the checkpoint the pair was exported from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuantizedBase {
    pub text: FileDigest,
    pub mmproj: FileDigest,
    /// The HF checkpoint given as the base (its config, tokenizer and any tensor the pair
    /// does not hold come from there).
    pub source: String,
    /// The text file's type per tensor count, e.g. `{"Q4K": 105, "Q6K": 14, "F32": 61}`.
    pub text_types: std::collections::BTreeMap<String, usize>,
}

impl QuantizedBase {
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_text(path)?;
        serde_json::from_str(&text).map_err(|e| Error::Config {
            path: path.display().to_string(),
            msg: format!("not a quantized-base record: {e}"),
        })
    }

    /// The record in `dir`, if it has one.
    pub fn in_dir(dir: &Path) -> Result<Option<Self>> {
        let p = dir.join(QUANTIZED_BASE_FILE);
        p.is_file().then(|| Self::load(&p)).transpose()
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let json = serde_json::to_string_pretty(self).expect("record serializes");
        crate::fsutil::write_atomic(path, json.as_bytes())
    }
}
