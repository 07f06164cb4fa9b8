//! Pretrained text weights from a GGUF into a SmolVLM checkpoint (`litevla scaffold
//! --text-from FILE.gguf`): the reverse of `export` for the text half. Its own stage beside
//! `export` because it reads export's HF <-> GGUF name table backwards (and `model/` may not
//! depend on `export/`).
//!
//! What lands where, for a SmolLM2-135M GGUF into the `smolvlm-256m` preset:
//! - every text tensor, dequantized to F32 and with q/k rows back in HF order;
//! - `embed_tokens` rows 0..49152 from `token_embd`; the rows of SmolVLM's 128 added tokens
//!   (49152..49280) are the mean of those rows (transformers' `mean_resizing` without its
//!   sampling): as lm_head rows they score the average logit, far below a real answer, where
//!   random rows won greedy steps (measured: a reserved token beat "Paris" by 5e-4);
//! - `lm_head`: the file's `output.weight` if it has one, else (tied, as SmolLM2) a copy of the
//!   whole `embed_tokens`, added rows included, so the checkpoint computes what the tied model
//!   computes;
//! - the tokenizer from the file's vocabulary ([`tokenizer::from_gguf`]);
//! - vision tower and connector: scaffolded (seeded, like any scaffold).

pub mod dequantized;
pub mod gguf;
pub mod tokenizer;

use crate::model::scaffold::{self, tokenizer::N_ADDED, PretrainedText, ScaffoldSpec};
use crate::{Error, Result};
use gguf::GgufFile;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// What an import read.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportSummary {
    /// Text tensors taken from the file.
    pub tensors: usize,
    /// How many of them were stored in each GGUF type.
    pub types: BTreeMap<String, usize>,
    /// True when the file has no `output.weight` and lm_head was filled from the embeddings.
    pub tied: bool,
    /// BPE tokens and merges of the file's tokenizer.
    pub tokens: usize,
    pub merges: usize,
}

const EMBED: &str = "model.text_model.embed_tokens.weight";
const LM_HEAD: &str = "lm_head.weight";

/// Read the text half of `preset` from `gguf_path` (checked against the preset first).
pub fn read_text(
    preset: scaffold::Preset,
    gguf_path: &Path,
    progress: &indicatif::ProgressBar,
) -> Result<(PretrainedText, ImportSummary)> {
    let cfg = preset.config();
    let t = &cfg.text_config;
    let mut g = GgufFile::open(gguf_path)?;
    g.check_llama(t, N_ADDED)?;
    let tokenizer = tokenizer::from_gguf(&g)?;

    progress.set_length(g.content.tensor_infos.len() as u64);
    progress.set_position(0);
    progress.set_message("dequantizing");
    let read = g.text_tensors(t, |_| progress.inc(1))?;
    let inventory: HashMap<String, Vec<usize>> = scaffold::tensor_inventory(&cfg)
        .into_iter()
        .map(|s| (s.name, s.shape))
        .collect();
    let mut types = BTreeMap::new();
    let mut tensors = HashMap::new();
    for r in read {
        let want = &inventory[&r.hf];
        // The embeddings (and a stored lm_head) cover the BPE block only.
        let bpe_rows = [t.vocab_size - N_ADDED, t.hidden_size];
        let fits = r.tensor.shape == *want
            || ((r.hf == EMBED || r.hf == LM_HEAD) && r.tensor.shape == bpe_rows);
        if !fits {
            return Err(Error::Tensor {
                path: gguf_path.display().to_string(),
                name: r.gguf,
                msg: format!(
                    "shape {:?}, the preset's {} needs {want:?}",
                    r.tensor.shape, r.hf
                ),
            });
        }
        *types.entry(format!("{:?}", r.stored)).or_insert(0) += 1;
        let mut data = r.tensor.data;
        if r.tensor.shape == bpe_rows {
            append_mean_rows(&mut data, t.hidden_size, N_ADDED);
        }
        tensors.insert(r.hf, data);
    }
    let tied = !tensors.contains_key(LM_HEAD);
    let mut copies = HashMap::new();
    if tied {
        copies.insert(LM_HEAD.to_string(), EMBED.to_string());
    }
    let summary = ImportSummary {
        tensors: tensors.len(),
        types,
        tied,
        tokens: g.array("tokenizer.ggml.tokens")?.len(),
        merges: g.array("tokenizer.ggml.merges")?.len(),
    };
    Ok((
        PretrainedText {
            tensors,
            copies,
            tokenizer,
        },
        summary,
    ))
}

/// Write `spec`'s scaffold with the text half read from `gguf_path` into `out_dir`
/// (atomically, as every scaffold).
pub fn scaffold_with_text(
    spec: &ScaffoldSpec<'_>,
    gguf_path: &Path,
    out_dir: &Path,
    force: bool,
) -> Result<ImportSummary> {
    let (text, summary) = read_text(spec.preset, gguf_path, spec.progress)?;
    let spec = ScaffoldSpec {
        text: Some(&text),
        ..*spec
    };
    scaffold::write_scaffold_spec(&spec, out_dir, force)?;
    Ok(summary)
}

/// Append `n` copies of the mean row of `data` (rows of `cols` values).
fn append_mean_rows(data: &mut Vec<f32>, cols: usize, n: usize) {
    let rows = data.len() / cols;
    let mut mean = vec![0f64; cols];
    for row in data.chunks_exact(cols) {
        for (m, &x) in mean.iter_mut().zip(row) {
            *m += x as f64;
        }
    }
    let mean: Vec<f32> = mean.iter().map(|m| (m / rows as f64) as f32).collect();
    for _ in 0..n {
        data.extend_from_slice(&mean);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn added_rows_are_the_mean_row() {
        let mut d = vec![1.0, 2.0, 3.0, 6.0];
        super::append_mean_rows(&mut d, 2, 2);
        assert_eq!(d, vec![1.0, 2.0, 3.0, 6.0, 2.0, 4.0, 2.0, 4.0]);
    }
}
