//! Every position of a sequence evaluated with its output kept, under an eval hook: what
//! `litevla calibrate` collects activations from. The policy's own prefill asks for the last
//! position's logits only, and llama.cpp then runs the last layer's FFN on that row alone;
//! llama-imatrix asks for every row for the same reason, and so does this.

use super::{Context, LlamaPolicy, Model};
use crate::action::ActionContract;
use crate::runtime::EngineOptions;
use crate::{Error, Result};
use llama_cpp_sys_2 as sys;
use std::ffi::c_void;
use std::path::{Path, PathBuf};

/// A ggml eval callback (`cb_eval`) and its user data, as llama-imatrix sets them.
#[derive(Debug, Clone, Copy)]
pub struct EvalHook {
    pub callback: sys::ggml_backend_sched_eval_callback,
    pub user_data: *mut c_void,
}

/// Which part of a frame's sequence a decode holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Segment {
    /// Text tokens of the chat prompt (instruction, image markers, the assistant turn's start).
    Prompt,
    /// Image embeddings from the mmproj.
    Image,
    /// The demonstrated answer, teacher-forced.
    Answer,
}

/// The rows of one decode: token ids, or embeddings of `n_embd` floats each.
enum Rows<'a> {
    Tokens(&'a [u32]),
    Embd(&'a [f32], usize),
}

impl Rows<'_> {
    fn len(&self) -> usize {
        match self {
            Rows::Tokens(t) => t.len(),
            Rows::Embd(e, n) => e.len() / n,
        }
    }
}

/// Decodes `rows` at positions `n_past..` of sequence 0 in batches of at most `n_batch`, every
/// row an output.
fn decode_rows(ctx: &Context, n_batch: usize, rows: Rows, n_past: i32, what: &Path) -> Result<()> {
    let n = rows.len();
    let mut off = 0;
    while off < n {
        let m = (n - off).min(n_batch);
        let n_embd = match rows {
            Rows::Tokens(_) => 0,
            Rows::Embd(_, d) => d,
        };
        // SAFETY: llama_batch_init allocates m rows (m embeddings of n_embd floats when
        // n_embd > 0, else m token ids) with one sequence id each; every row below m is filled
        // before the decode, and the batch is freed once, after it.
        let rc = unsafe {
            let mut b = sys::llama_batch_init(m as i32, n_embd as i32, 1);
            for k in 0..m {
                match rows {
                    Rows::Tokens(t) => *b.token.add(k) = t[off + k] as sys::llama_token,
                    Rows::Embd(e, d) => std::ptr::copy_nonoverlapping(
                        e[(off + k) * d..].as_ptr(),
                        b.embd.add(k * d),
                        d,
                    ),
                }
                *b.pos.add(k) = n_past + (off + k) as i32;
                *b.n_seq_id.add(k) = 1;
                **b.seq_id.add(k) = 0;
                *b.logits.add(k) = 1;
            }
            b.n_tokens = m as i32;
            let rc = sys::llama_decode(ctx.0.as_ptr(), b);
            sys::llama_batch_free(b);
            rc
        };
        if rc != 0 {
            return Err(Error::Invalid(format!(
                "{}: llama_decode failed on {m} rows at position {} (code {rc})",
                what.display(),
                n_past as usize + off
            )));
        }
        off += m;
    }
    Ok(())
}

impl LlamaPolicy {
    /// [`LlamaPolicy::open`] with `hook` on the text context, and with `vision` on mtmd's
    /// vision encoder too (which makes each encode several times slower: the callback splits
    /// the vision graph at every matmul).
    ///
    /// # Safety
    /// `hook.user_data` stays valid, and is not used elsewhere while a decode runs, for as long
    /// as the policy lives; the callback only reads the tensors it is handed.
    pub unsafe fn open_hooked(
        text: &Path,
        mmproj: &Path,
        expected: Option<&ActionContract>,
        opts: &EngineOptions,
        hook: EvalHook,
        vision: bool,
    ) -> Result<Self> {
        Self::open_with_hook(
            text,
            mmproj,
            expected,
            opts,
            Some(hook),
            vision.then_some(hook),
        )
    }

    /// Evaluates the prompt for `frame` + `instruction` followed by `answer` (teacher forcing),
    /// every position an output; `before(segment, rows)` runs before each part is decoded (for an
    /// image, before it is encoded).
    /// Returns the number of positions.
    pub fn eval_every_position(
        &mut self,
        frame: &image::RgbImage,
        instruction: &str,
        answer: &[u32],
        mut before: impl FnMut(Segment, usize),
    ) -> Result<usize> {
        let (chunks, _bmp) = self.start_frame(frame, instruction)?;
        let list = Self::chunk_list(&chunks);
        let total = self.positions(&chunks) + answer.len();
        if total > self.n_ctx {
            return Err(Error::Invalid(format!(
                "prompt + answer take {total} positions, more than n_ctx {}",
                self.n_ctx
            )));
        }
        let (mtmd, path) = (self.mtmd.0.as_ptr(), self.text_path.clone());
        // SAFETY: a query on the live mtmd context.
        if unsafe { sys::mtmd_decode_use_mrope(mtmd) } {
            return Err(Error::Invalid(format!(
                "{}: M-RoPE positions (not SmolVLM's) are not supported here",
                path.display()
            )));
        }
        let n_batch = self.n_batch as usize;
        // SAFETY (closure): chunks of the live list.
        let is_image =
            |c| unsafe { sys::mtmd_input_chunk_get_type(c) } != sys::MTMD_INPUT_CHUNK_TYPE_TEXT;
        let images: Vec<_> = list.iter().copied().filter(|&c| is_image(c)).collect();
        // As the policy's prefill: the overview of a 1x1 grid is the tile, encoded once (its
        // embedding stays in mtmd's output buffer until the next encode).
        let reuse = self.one_encode_serves_both(&images);
        let mut encoded = false;
        let mut n_past = 0i32;
        for (i, &c) in list.iter().enumerate() {
            // SAFETY: chunks of the live list; after a successful encode mtmd's output holds
            // n_tokens x n_embd_inp floats, read before the next encode (a reused one is the
            // same size: one_encode_serves_both checked).
            unsafe {
                if sys::mtmd_input_chunk_get_type(c) == sys::MTMD_INPUT_CHUNK_TYPE_TEXT {
                    let mut n = 0usize;
                    let p = sys::mtmd_input_chunk_get_tokens_text(c, &mut n);
                    let toks: Vec<u32> = std::slice::from_raw_parts(p, n)
                        .iter()
                        .map(|&t| t as u32)
                        .collect();
                    before(Segment::Prompt, n);
                    decode_rows(&self.ctx, n_batch, Rows::Tokens(&toks), n_past, &path)?;
                    n_past += n as i32;
                } else {
                    if sys::mtmd_decode_use_non_causal(mtmd, c) {
                        return Err(Error::Invalid(format!(
                            "{}: non-causal image decoding (not SmolVLM's) is not supported here",
                            path.display()
                        )));
                    }
                    let n = sys::mtmd_input_chunk_get_n_tokens(c);
                    // Before the encode: a vision hook sees the vision tower's matmuls.
                    before(Segment::Image, n);
                    if !(reuse && encoded) {
                        let r = sys::mtmd_encode_chunk(mtmd, c);
                        if r != 0 {
                            return Err(Error::Invalid(format!(
                                "mtmd could not encode image chunk {i} (code {r})"
                            )));
                        }
                        self.image_encodes += 1;
                        encoded = true;
                    }
                    let d = sys::llama_model_n_embd_inp(self.model.0.as_ptr()) as usize;
                    let embd = std::slice::from_raw_parts(sys::mtmd_get_output_embd(mtmd), n * d);
                    decode_rows(&self.ctx, n_batch, Rows::Embd(embd, d), n_past, &path)?;
                    n_past += sys::mtmd_input_chunk_get_n_pos(c);
                }
            }
        }
        before(Segment::Answer, answer.len());
        decode_rows(&self.ctx, n_batch, Rows::Tokens(answer), n_past, &path)?;
        Ok(total)
    }
}

/// A text GGUF alone, evaluated chunk by chunk as llama-imatrix does (for calibrating on text).
pub struct TextEval {
    // Drop order: the context references the model.
    ctx: Context,
    model: Model,
    path: PathBuf,
    n_ctx: usize,
}

impl TextEval {
    /// Loads `path` with a context of `n_ctx` positions (one chunk) under `hook`.
    ///
    /// # Safety
    /// As [`LlamaPolicy::open_hooked`].
    pub unsafe fn open(
        path: &Path,
        n_ctx: u32,
        threads: Option<usize>,
        hook: EvalHook,
    ) -> Result<Self> {
        super::init_backend();
        let opts = EngineOptions {
            n_ctx,
            threads,
            ..EngineOptions::default()
        };
        let model = Model::load(path, &opts)?;
        let ctx = Context::new(&model, path, &opts, Some(hook))?;
        Ok(Self {
            ctx,
            model,
            path: path.to_path_buf(),
            n_ctx: n_ctx as usize,
        })
    }

    /// `text`'s tokens as llama-imatrix makes them (`common_tokenize(.., add_special = true,
    /// parse_special = false)`: the vocabulary's BOS first when it adds one).
    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>> {
        let c = super::cstring(text, &format!("text for {}", self.path.display()))?;
        let len = i32::try_from(text.len())
            .map_err(|_| Error::Invalid("calibration text over 2 GiB".into()))?;
        // Every token covers at least one byte; the specials added (BOS, EOS, an SPM prefix
        // space) are at most a few more.
        let mut buf = vec![0 as sys::llama_token; text.len() + 4];
        // SAFETY: buf holds buf.len() tokens; a negative result means it was too small.
        let n = unsafe {
            sys::llama_tokenize(
                self.model.vocab(),
                c.as_ptr(),
                len,
                buf.as_mut_ptr(),
                buf.len() as i32,
                true,
                false,
            )
        };
        if n < 0 {
            return Err(Error::Invalid(format!(
                "{}: llama_tokenize failed",
                self.path.display()
            )));
        }
        buf.truncate(n as usize);
        Ok(buf.into_iter().map(|t| t as u32).collect())
    }

    /// The BOS token each chunk starts with, when the vocabulary adds one.
    pub fn bos(&self) -> Option<u32> {
        // SAFETY: queries on the live model's vocabulary.
        unsafe {
            sys::llama_vocab_get_add_bos(self.model.vocab())
                .then(|| sys::llama_vocab_bos(self.model.vocab()) as u32)
        }
    }

    pub fn n_ctx(&self) -> usize {
        self.n_ctx
    }

    /// Evaluates `tokens` from an empty KV cache, every position an output.
    pub fn eval_chunk(&mut self, tokens: &[u32]) -> Result<()> {
        // SAFETY: live context.
        unsafe { sys::llama_memory_clear(sys::llama_get_memory(self.ctx.0.as_ptr()), true) };
        decode_rows(
            &self.ctx,
            self.n_ctx.min(2048),
            Rows::Tokens(tokens),
            0,
            &self.path,
        )
    }
}
