//! The HF tokenizer of a GGUF's vocabulary: `tokenizer.ggml.tokens` / `merges` / `token_type`
//! as a byte-level BPE wired like SmolLM2's `tokenizer.json` (the pipeline llama.cpp calls
//! `smollm`: digits split one by one, then the GPT-2 regex), its control tokens as HF's special
//! added tokens, and SmolVLM's 128 added tokens after the BPE block, as the scaffold lays them.

use super::gguf::GgufFile;
use crate::model::scaffold::tokenizer::{add_smolvlm_tokens, smollm2_pipeline, SMOLLM2_SPECIALS};
use crate::{Error, Result};
use tokenizers::models::bpe::{Vocab, BPE};
use tokenizers::{AddedToken, Tokenizer};

/// llama.cpp's `LLAMA_TOKEN_TYPE_CONTROL` (gguf-py `TokenType.CONTROL`).
const CONTROL: i32 = 3;

fn strings(g: &GgufFile, key: &str) -> Result<Vec<String>> {
    g.array(key)?
        .iter()
        .enumerate()
        .map(|(i, v)| {
            v.to_string().cloned().map_err(|e| Error::Config {
                path: g.path().display().to_string(),
                msg: format!("key {key}[{i}]: {e}"),
            })
        })
        .collect()
}

/// Build the tokenizer of `g` (a `gpt2` model with the `smollm` pre-tokenizer), SmolVLM's
/// added tokens included.
pub fn from_gguf(g: &GgufFile) -> Result<Tokenizer> {
    let path = g.path().display().to_string();
    let refuse = |key: &str, msg: String| Error::Config {
        path: path.clone(),
        msg: format!("key {key}: {msg}"),
    };
    for (key, want) in [
        ("tokenizer.ggml.model", "gpt2"),
        ("tokenizer.ggml.pre", "smollm"),
    ] {
        let got = g.string(key)?;
        if got != want {
            return Err(refuse(
                key,
                format!("{got:?}; only {want:?} (SmolLM2's byte-level BPE) is supported"),
            ));
        }
    }
    let tokens = strings(g, "tokenizer.ggml.tokens")?;
    let types: Vec<i32> = g
        .array("tokenizer.ggml.token_type")?
        .iter()
        .map(|v| v.to_i32())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| refuse("tokenizer.ggml.token_type", e.to_string()))?;
    if types.len() != tokens.len() {
        return Err(refuse(
            "tokenizer.ggml.token_type",
            format!("{} entries for {} tokens", types.len(), tokens.len()),
        ));
    }
    let merges = strings(g, "tokenizer.ggml.merges")?
        .into_iter()
        .enumerate()
        .map(|(i, m)| match m.split_once(' ') {
            Some((a, b)) => Ok((a.to_string(), b.to_string())),
            None => Err(refuse(
                "tokenizer.ggml.merges",
                format!("entry {i} {m:?} is not a space-separated pair"),
            )),
        })
        .collect::<Result<Vec<_>>>()?;
    let vocab: Vocab = tokens
        .iter()
        .enumerate()
        .map(|(i, t)| (t.clone(), i as u32))
        .collect();
    if vocab.len() != tokens.len() {
        return Err(refuse(
            "tokenizer.ggml.tokens",
            "holds duplicate strings".into(),
        ));
    }
    let bpe = BPE::builder()
        .vocab_and_merges(vocab, merges)
        .build()
        .map_err(|e| refuse("tokenizer.ggml.merges", e.to_string()))?;
    let mut tokenizer = Tokenizer::new(bpe);
    smollm2_pipeline(&mut tokenizer);

    // The scaffold's tokenizer_config (added_tokens_decoder, bos/pad/unk names) assumes
    // SmolLM2's 17 control tokens at ids 0..17.
    let control: Vec<&str> = tokens
        .iter()
        .zip(&types)
        .filter(|(_, &ty)| ty == CONTROL)
        .map(|(t, _)| t.as_str())
        .collect();
    if control != SMOLLM2_SPECIALS || tokens[..SMOLLM2_SPECIALS.len()] != SMOLLM2_SPECIALS {
        return Err(refuse(
            "tokenizer.ggml.token_type",
            format!("control tokens {control:?} are not SmolLM2's 17 at ids 0..17"),
        ));
    }
    tokenizer
        .add_special_tokens(
            SMOLLM2_SPECIALS
                .iter()
                .map(|s| AddedToken::from(*s, true))
                .collect::<Vec<_>>(),
        )
        .map_err(|e| refuse("tokenizer.ggml.tokens", e.to_string()))?;
    add_smolvlm_tokens(&mut tokenizer, tokens.len())?;
    Ok(tokenizer)
}
