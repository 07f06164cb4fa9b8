//! Text-only llama.cpp through `llama-cpp-2`: a GGUF's logits at every position of a token
//! sequence (what `litevla fidelity` compares between two files of one model).

use crate::{Error, Result};
use llama_cpp_2::context::params::LlamaContextParams;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::LlamaModel;
use llama_cpp_2::token::LlamaToken;
use std::num::NonZeroU32;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// `llama-cpp-2` hands out one backend per process.
fn backend() -> Result<&'static LlamaBackend> {
    static B: OnceLock<std::result::Result<LlamaBackend, String>> = OnceLock::new();
    B.get_or_init(|| LlamaBackend::init().map_err(|e| e.to_string()))
        .as_ref()
        .map_err(|e| Error::Invalid(format!("llama.cpp backend: {e}")))
}

/// A loaded text GGUF.
pub struct TextGguf {
    model: LlamaModel,
    path: PathBuf,
    threads: i32,
}

impl TextGguf {
    pub fn open(path: &Path, threads: usize) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::ModelNotFound(path.display().to_string()));
        }
        let model = LlamaModel::load_from_file(backend()?, path, &LlamaModelParams::default())
            .map_err(|e| Error::Weights {
                path: path.display().to_string(),
                msg: format!("llama.cpp could not load it: {e}"),
            })?;
        Ok(Self {
            model,
            path: path.to_path_buf(),
            threads: threads.max(1) as i32,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn n_vocab(&self) -> usize {
        self.model.n_vocab() as usize
    }

    /// Token ids of `text` (no BOS; special tokens written in the text are parsed).
    pub fn tokenize(&self, text: &str) -> Vec<u32> {
        let t = self.model.vocab().tokenize(text.as_bytes(), false, true);
        t.into_iter().map(|t| t.0 as u32).collect()
    }

    /// Logits at every position of `tokens`, row-major (len * n_vocab), in one fresh context.
    pub fn logits(&self, tokens: &[u32]) -> Result<Vec<f32>> {
        let n = tokens.len();
        let bad = |msg: String| Error::Invalid(format!("{}: {msg}", self.path.display()));
        let mut ctx = self
            .model
            .new_context(
                backend()?,
                LlamaContextParams::default()
                    .with_n_ctx(NonZeroU32::new(n.max(1) as u32))
                    .with_n_batch(n as u32)
                    .with_n_ubatch(n as u32)
                    .with_n_threads(self.threads)
                    .with_n_threads_batch(self.threads),
            )
            .map_err(|e| bad(format!("context for {n} tokens: {e}")))?;
        let mut batch = LlamaBatch::new(n, 1);
        for (i, &t) in tokens.iter().enumerate() {
            batch
                .add(LlamaToken(t as i32), i as i32, &[0], true)
                .map_err(|e| bad(e.to_string()))?;
        }
        ctx.decode(&mut batch)
            .map_err(|e| bad(format!("decode: {e}")))?;
        let mut out = Vec::with_capacity(n * self.n_vocab());
        for i in 0..n {
            out.extend_from_slice(ctx.get_logits_ith(i as i32));
        }
        Ok(out)
    }
}
