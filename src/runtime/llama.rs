//! The llama.cpp engine: text GGUF + mmproj through `llama_cpp_sys_2` (llama + mtmd).
//!
//! Written on the C API rather than `llama-cpp-2`'s safe wrappers because the two things that
//! make it fast are not reachable there: `use_extra_bufts` (weight repacking, which crashes on
//! AMX builds) and the image embeddings (to feed one encode to both image chunks).

use super::{EngineOptions, ImageEmbeddingCache};
use crate::action::{ActionCodec, ActionContract, Vocab};
use crate::model::generate::argmax_among;
use crate::model::processor::chat_prompt;
use crate::policy::{Decision, Policy, Timings};
use crate::{Error, Result};
use llama_cpp_sys_2 as sys;
use std::ffi::{c_char, CStr, CString};
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::time::{Duration, Instant};

pub use crate::artifact::CONTRACT_KEY;
use crate::llama_backend::init_backend;

mod adapter;
mod all_positions;
use adapter::Adapter;
pub use adapter::RuntimeLora;
pub use all_positions::{EvalHook, Segment, TextEval};
const CHAT_TEMPLATE_KEY: &str = "tokenizer.chat_template";

/// Whether the linked ggml was compiled with AMX kernels (`-C target-cpu=native` on an AMX
/// CPU), whose repacked Q4_K path crashes (llama.cpp issue 20824).
pub fn ggml_has_amx() -> bool {
    // SAFETY: a compile-time feature query.
    unsafe { sys::ggml_cpu_has_amx_int8() != 0 }
}

macro_rules! owned {
    ($name:ident, $t:ty, $free:path) => {
        struct $name(NonNull<$t>);
        impl Drop for $name {
            fn drop(&mut self) {
                // SAFETY: the pointer came from the matching init and is freed once.
                unsafe { $free(self.0.as_ptr()) }
            }
        }
    };
}
owned!(Model, sys::llama_model, sys::llama_model_free);
owned!(Context, sys::llama_context, sys::llama_free);
owned!(Mtmd, sys::mtmd_context, sys::mtmd_free);
owned!(Chunks, sys::mtmd_input_chunks, sys::mtmd_input_chunks_free);
owned!(Bitmap, sys::mtmd_bitmap, sys::mtmd_bitmap_free);

fn cstring(s: &str, what: &str) -> Result<CString> {
    CString::new(s).map_err(|_| Error::Invalid(format!("{what} contains a NUL byte")))
}

fn cpath(p: &Path) -> Result<CString> {
    cstring(&p.to_string_lossy(), &p.display().to_string())
}

/// A metadata string through one of llama.cpp's `*_meta_val_str` readers (`read(key, buf,
/// len)` returns the full length, or < 0 for an absent key), `None` when absent.
fn read_meta_str(
    key: &str,
    read: impl Fn(*const c_char, *mut c_char, usize) -> i32,
) -> Result<Option<String>> {
    let k = cstring(key, key)?;
    let mut buf = vec![0u8; 4096];
    loop {
        let n = read(k.as_ptr(), buf.as_mut_ptr() as *mut c_char, buf.len());
        if n < 0 {
            return Ok(None);
        }
        let n = n as usize;
        if n < buf.len() {
            buf.truncate(n);
            return String::from_utf8(buf)
                .map(Some)
                .map_err(|_| Error::Invalid(format!("GGUF key {key} is not UTF-8")));
        }
        buf = vec![0u8; n + 1];
    }
}

impl Context {
    /// A context on `model` (`text` names it in errors): `opts.n_ctx` positions, one batch of
    /// up to 2048 of them, one sequence; `hook` sees every node llama.cpp computes.
    fn new(
        model: &Model,
        text: &Path,
        opts: &EngineOptions,
        hook: Option<EvalHook>,
    ) -> Result<Self> {
        let threads = opts.threads() as i32;
        let n_batch = opts.n_ctx.min(2048);
        // SAFETY: plain-data params; the model is alive and outlives the context (the owners'
        // drop order); the hook's user data outlives the context (EvalHook's contract).
        let ctx = unsafe {
            let mut p = sys::llama_context_default_params();
            p.n_ctx = opts.n_ctx;
            p.n_batch = n_batch;
            p.n_ubatch = n_batch;
            p.n_seq_max = 1;
            p.n_threads = threads;
            p.n_threads_batch = threads;
            p.no_perf = true;
            if opts.f32_kv_cache {
                p.type_k = sys::GGML_TYPE_F32;
                p.type_v = sys::GGML_TYPE_F32;
                p.flash_attn_type = sys::LLAMA_FLASH_ATTN_TYPE_DISABLED;
            }
            if let Some(h) = hook {
                p.cb_eval = h.callback;
                p.cb_eval_user_data = h.user_data;
            }
            sys::llama_init_from_model(model.0.as_ptr(), p)
        };
        NonNull::new(ctx).map(Context).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: llama.cpp could not create a context with n_ctx {}",
                text.display(),
                opts.n_ctx
            ))
        })
    }
}

impl Model {
    fn load(path: &Path, opts: &EngineOptions) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::ModelNotFound(path.display().to_string()));
        }
        let c = cpath(path)?;
        // SAFETY: default params are plain data; the path outlives the call.
        let raw = unsafe {
            let mut p = sys::llama_model_default_params();
            p.n_gpu_layers = opts.n_gpu_layers;
            // Extra buffer types = CPU weight repacking (and AMX); `--no-repack` in the CLI.
            p.use_extra_bufts = !opts.no_repack();
            sys::llama_model_load_from_file(c.as_ptr(), p)
        };
        NonNull::new(raw).map(Model).ok_or_else(|| Error::Weights {
            path: path.display().to_string(),
            msg: "llama.cpp could not load this GGUF (run with -v for its log)".into(),
        })
    }

    /// A metadata string, `None` when the key is absent.
    fn meta(&self, key: &str) -> Result<Option<String>> {
        // SAFETY: the model is alive.
        read_meta_str(key, |k, buf, len| unsafe {
            sys::llama_model_meta_val_str(self.0.as_ptr(), k, buf, len)
        })
    }

    fn vocab(&self) -> *const sys::llama_vocab {
        // SAFETY: the model is alive.
        unsafe { sys::llama_model_get_vocab(self.0.as_ptr()) }
    }

    fn n_vocab(&self) -> usize {
        // SAFETY: the vocab belongs to the live model.
        unsafe { sys::llama_vocab_n_tokens(self.vocab()) as usize }
    }
}

/// The GGUF's vocabulary strings, for the contract's token fingerprint.
struct GgufVocab<'a>(&'a Model);

impl Vocab for GgufVocab<'_> {
    fn token_to_id(&self, token: &str) -> Option<u32> {
        (0..self.0.n_vocab() as u32).find(|&id| self.id_to_token(id).as_deref() == Some(token))
    }

    fn id_to_token(&self, id: u32) -> Option<String> {
        if id as usize >= self.0.n_vocab() {
            return None;
        }
        // SAFETY: id is in range; the text lives as long as the model.
        let p = unsafe { sys::llama_vocab_get_text(self.0.vocab(), id as i32) };
        (!p.is_null()).then(|| unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned())
    }
}

/// The action contract a text GGUF carries, checked against its own vocabulary.
fn gguf_contract(model: &Model, path: &Path) -> Result<Option<ActionContract>> {
    match model.meta(CONTRACT_KEY)? {
        Some(json) => gguf_contract_json(model, &json, path).map(Some),
        None => Ok(None),
    }
}

/// A contract read from `path`'s `CONTRACT_KEY`, checked against `model`'s vocabulary.
fn gguf_contract_json(model: &Model, json: &str, path: &Path) -> Result<ActionContract> {
    let origin = format!("{} ({CONTRACT_KEY})", path.display());
    let c = ActionContract::from_json(json, &origin)?;
    c.verify_vocab(&GgufVocab(model))
        .map_err(|e| Error::Contract(format!("{origin}: {e}")))?;
    Ok(c)
}

/// One chunk of mtmd's layout of a prompt.
#[derive(Debug, Clone, PartialEq)]
pub enum LayoutChunk {
    Text(Vec<u32>),
    Image { tokens: usize, positions: usize },
}

/// The llama.cpp engine behind the [`Policy`] seam.
pub struct LlamaPolicy {
    // Drop order: mtmd and the context reference the model.
    mtmd: Mtmd,
    ctx: Context,
    model: Model,
    codec: Box<dyn ActionCodec + Send + Sync>,
    template: String,
    marker: String,
    n_ctx: usize,
    n_batch: i32,
    max_new_tokens: usize,
    reuse_tile_embedding: bool,
    /// Vision encodes run so far: shows whether the tile embedding was reused.
    image_encodes: u64,
    /// The shared cache and this policy's mmproj hash (its part of every key).
    image_cache: Option<(ImageEmbeddingCache, std::sync::Arc<str>)>,
    /// The current frame's pixel hash, when there is a cache to look it up in.
    frame_hash: Option<[u8; 32]>,
    text_path: PathBuf,
}

// SAFETY: the policy owns its llama/mtmd objects exclusively and uses them only through
// `&mut self`; llama.cpp contexts may move between threads, just not be shared.
unsafe impl Send for LlamaPolicy {}

impl LlamaPolicy {
    /// Loads the pair and checks, before any frame: the GGUF carries an action contract equal to
    /// `expected` (when given), and prompt + answer fit `n_ctx`.
    pub fn open(
        text: &Path,
        mmproj: &Path,
        expected: Option<&ActionContract>,
        opts: &EngineOptions,
    ) -> Result<Self> {
        Self::open_with_hook(text, mmproj, expected, opts, None, None)
    }

    /// [`Self::open`] with `hook` watching every node the text context computes, and
    /// `vision_hook` every node of mtmd's vision encoder.
    fn open_with_hook(
        text: &Path,
        mmproj: &Path,
        expected: Option<&ActionContract>,
        opts: &EngineOptions,
        hook: Option<EvalHook>,
        vision_hook: Option<EvalHook>,
    ) -> Result<Self> {
        init_backend();
        let model = Model::load(text, opts)?;
        let adapter = match &opts.lora {
            Some(l) => Some(Adapter::load(&model, l, text)?),
            None => None,
        };
        // An adapter's contract is the task it was trained for; the base's, if any, is not.
        let (contract, origin) = match adapter.as_ref().and_then(|a| a.contract.clone()) {
            Some(c) => (Some(c), opts.lora.as_ref().map(|l| l.path.as_path())),
            None => (gguf_contract(&model, text)?, Some(text)),
        };
        let origin = origin.unwrap_or(text);
        let contract = contract.ok_or_else(|| {
            Error::Contract(format!(
                "{} has no {CONTRACT_KEY}: export it with an action contract \
                 (`litevla export --contract FILE`, or `litevla export-adapter` beside the \
                 fine-tune's contract.json)",
                origin.display()
            ))
        })?;
        if let Some(want) = expected {
            want.ensure_same(&contract, &origin.display().to_string())?;
        }
        let codec = contract.codec()?;
        let max_new_tokens =
            crate::policy::max_new_tokens(codec.max_tokens(), opts.max_new_tokens)?;
        let template = model
            .meta(CHAT_TEMPLATE_KEY)?
            .ok_or_else(|| Error::Config {
                path: text.display().to_string(),
                msg: format!("no {CHAT_TEMPLATE_KEY}; the prompt cannot be built"),
            })?;
        let threads = opts.threads() as i32;
        let n_batch = opts.n_ctx.min(2048);
        let ctx = Context::new(&model, text, opts, hook)?;
        if let (Some(a), Some(l)) = (&adapter, &opts.lora) {
            a.set_on(&ctx, &l.path)?;
        }
        let mm = cpath(mmproj)?;
        if !mmproj.is_file() {
            return Err(Error::ModelNotFound(format!(
                "mmproj {} (pass --mmproj)",
                mmproj.display()
            )));
        }
        // SAFETY: plain-data params (mtmd's default marker); the model outlives mtmd (drop order).
        let mtmd = unsafe {
            let mut p = sys::mtmd_context_params_default();
            p.use_gpu = opts.mmproj_gpu;
            p.n_threads = threads;
            p.print_timings = false;
            if let Some(h) = vision_hook {
                p.cb_eval = h.callback;
                p.cb_eval_user_data = h.user_data;
            }
            sys::mtmd_init_from_file(mm.as_ptr(), model.0.as_ptr(), p)
        };
        let mtmd = NonNull::new(mtmd).map(Mtmd).ok_or_else(|| Error::Weights {
            path: mmproj.display().to_string(),
            msg: "mtmd could not load this mmproj for the text model (run with -v)".into(),
        })?;
        // SAFETY: the marker string is owned by mtmd and static for its lifetime.
        let marker = unsafe { CStr::from_ptr(sys::mtmd_get_marker(mtmd.0.as_ptr())) }
            .to_string_lossy()
            .into_owned();
        if !unsafe { sys::mtmd_support_vision(mtmd.0.as_ptr()) } {
            return Err(Error::Config {
                path: mmproj.display().to_string(),
                msg: "this mmproj has no vision encoder".into(),
            });
        }
        let me = Self {
            mtmd,
            ctx,
            model,
            codec,
            template,
            marker,
            n_ctx: opts.n_ctx as usize,
            n_batch: n_batch as i32,
            max_new_tokens,
            reuse_tile_embedding: opts.reuse_tile_embedding,
            image_encodes: 0,
            image_cache: match &opts.image_embeddings {
                Some(cache) => Some((cache.clone(), ImageEmbeddingCache::mmproj_hash(mmproj)?)),
                None => None,
            },
            frame_hash: None,
            text_path: text.to_path_buf(),
        };
        // mtmd does not expose the tile size; any size gives the same 1x1 layout.
        let probe = crate::policy::probe_frame(64);
        let (chunks, _) = me.tokenize(&probe, "")?;
        crate::policy::ensure_fits_context(me.positions(&chunks), max_new_tokens, me.n_ctx)?;
        Ok(me)
    }

    pub fn codec(&self) -> &dyn ActionCodec {
        self.codec.as_ref()
    }

    /// How many image chunks mtmd has encoded since `open` (two per frame without reuse, none
    /// for a frame whose embeddings the shared cache already holds).
    pub fn image_encodes(&self) -> u64 {
        self.image_encodes
    }

    fn tokenize(&self, frame: &image::RgbImage, instruction: &str) -> Result<(Chunks, Bitmap)> {
        let prompt = chat_prompt(&self.template, instruction, &self.marker)?;
        let text = cstring(&prompt, "the prompt")?;
        // SAFETY: the RGB buffer is w*h*3 bytes and mtmd copies it.
        let bmp = unsafe {
            sys::mtmd_bitmap_init(frame.width(), frame.height(), frame.as_raw().as_ptr())
        };
        let bmp = NonNull::new(bmp)
            .map(Bitmap)
            .ok_or_else(|| Error::Invalid("mtmd could not take the frame".into()))?;
        // SAFETY: fresh, owned chunk list.
        let chunks = NonNull::new(unsafe { sys::mtmd_input_chunks_init() })
            .map(Chunks)
            .ok_or_else(|| Error::Invalid("mtmd_input_chunks_init failed".into()))?;
        let input = sys::mtmd_input_text {
            text: text.as_ptr(),
            text_len: prompt.len(),
            add_special: true,
            parse_special: true,
        };
        let bitmaps = [bmp.0.as_ptr() as *const sys::mtmd_bitmap];
        // SAFETY: all pointers are live for the call.
        let rc = unsafe {
            sys::mtmd_tokenize(
                self.mtmd.0.as_ptr(),
                chunks.0.as_ptr(),
                &input,
                bitmaps.as_ptr(),
                1,
            )
        };
        if rc != 0 {
            return Err(Error::Invalid(format!(
                "mtmd could not tokenize the prompt with the frame (code {rc})"
            )));
        }
        Ok((chunks, bmp))
    }

    fn chunk_list(chunks: &Chunks) -> Vec<*const sys::mtmd_input_chunk> {
        // SAFETY: indices below the list's size.
        unsafe {
            (0..sys::mtmd_input_chunks_size(chunks.0.as_ptr()))
                .map(|i| sys::mtmd_input_chunks_get(chunks.0.as_ptr(), i))
                .collect()
        }
    }

    fn positions(&self, chunks: &Chunks) -> usize {
        // SAFETY: live list.
        unsafe { sys::mtmd_helper_get_n_pos(chunks.0.as_ptr()) as usize }
    }

    /// How mtmd lays out this frame + instruction: the text tokens and image slots in order.
    pub fn layout(&self, frame: &image::RgbImage, instruction: &str) -> Result<Vec<LayoutChunk>> {
        let (chunks, _bmp) = self.tokenize(frame, instruction)?;
        Ok(Self::chunk_list(&chunks)
            .into_iter()
            .map(|c| unsafe {
                // SAFETY: chunks from the live list.
                if sys::mtmd_input_chunk_get_type(c) == sys::MTMD_INPUT_CHUNK_TYPE_TEXT {
                    let mut n = 0usize;
                    let p = sys::mtmd_input_chunk_get_tokens_text(c, &mut n);
                    LayoutChunk::Text(
                        std::slice::from_raw_parts(p, n)
                            .iter()
                            .map(|&t| t as u32)
                            .collect(),
                    )
                } else {
                    LayoutChunk::Image {
                        tokens: sys::mtmd_input_chunk_get_n_tokens(c),
                        positions: sys::mtmd_input_chunk_get_n_pos(c) as usize,
                    }
                }
            })
            .collect())
    }

    /// Whether the frame's image chunks are one tile and its overview at the same size, so one
    /// encode serves both: mtmd's idefics3 preprocessing (mtmd-image.cpp) makes grid_x*grid_y
    /// tiles cropped from the refined image plus an overview resized from it; two image chunks
    /// means a 1x1 grid, where the crop is the whole refined image and the resize to the same
    /// size is a copy.
    fn one_encode_serves_both(&self, images: &[*const sys::mtmd_input_chunk]) -> bool {
        // SAFETY (closure): chunk pointers from the caller's live list.
        let n_tok = |c| unsafe { sys::mtmd_input_chunk_get_n_tokens(c) };
        self.reuse_tile_embedding && images.len() == 2 && n_tok(images[0]) == n_tok(images[1])
    }

    /// Evaluates the prompt, returning (positions used, encode time, prefill time).
    fn prefill(&mut self, chunks: &Chunks) -> Result<(i32, Duration, Duration)> {
        let list = Self::chunk_list(chunks);
        let is_text =
            |c: *const sys::mtmd_input_chunk| unsafe { sys::mtmd_input_chunk_get_type(c) } == sys::MTMD_INPUT_CHUNK_TYPE_TEXT;
        let images: Vec<_> = list.iter().copied().filter(|&c| !is_text(c)).collect();
        if list.last().is_none_or(|&c| !is_text(c)) {
            return Err(Error::Invalid(
                "the prompt must end with text (no logits after an image)".into(),
            ));
        }
        let reuse = self.one_encode_serves_both(&images);
        let (mut encode, mut prefill) = (Duration::ZERO, Duration::ZERO);
        let mut n_past: i32 = 0;
        let mut embd: Option<*mut f32> = None;
        // A cached embedding, owned here while llama.cpp reads it.
        let mut held: Option<std::sync::Arc<Vec<f32>>> = None;
        let mut image = 0;
        let last = list.len() - 1;
        for (i, &c) in list.iter().enumerate() {
            let t = Instant::now();
            // SAFETY: live contexts and chunks; `embd` points into mtmd's output buffer, valid
            // until the next encode, which happens only when it is replaced.
            let rc = unsafe {
                if is_text(c) {
                    let r = sys::mtmd_helper_eval_chunk_single(
                        self.mtmd.0.as_ptr(),
                        self.ctx.0.as_ptr(),
                        c,
                        n_past,
                        0,
                        self.n_batch,
                        i == last,
                        &mut n_past,
                    );
                    prefill += t.elapsed();
                    r
                } else {
                    if embd.is_none() || !reuse {
                        embd = Some(self.image_embedding(c, i, image, &mut held)?);
                    }
                    image += 1;
                    encode += t.elapsed();
                    let t = Instant::now();
                    let r = sys::mtmd_helper_decode_image_chunk(
                        self.mtmd.0.as_ptr(),
                        self.ctx.0.as_ptr(),
                        c,
                        embd.unwrap_or(std::ptr::null_mut()),
                        n_past,
                        0,
                        self.n_batch,
                        &mut n_past,
                        None,
                        std::ptr::null_mut(),
                    );
                    prefill += t.elapsed();
                    r
                }
            };
            if rc != 0 {
                return Err(Error::Invalid(format!(
                    "{}: llama.cpp failed on prompt chunk {i} (code {rc})",
                    self.text_path.display()
                )));
            }
        }
        Ok((n_past, encode, prefill))
    }

    /// The embedding of image chunk `c` (prompt chunk `i`, the frame's `image`-th), from the
    /// shared cache when it holds it (kept alive in `held`), else encoded by mtmd (and cached).
    /// The pointer is valid until the next encode or until `held` changes.
    ///
    /// # Safety
    /// `c` is an image chunk of a live chunk list of this policy.
    unsafe fn image_embedding(
        &mut self,
        c: *const sys::mtmd_input_chunk,
        i: usize,
        image: usize,
        held: &mut Option<std::sync::Arc<Vec<f32>>>,
    ) -> Result<*mut f32> {
        let key = self
            .image_cache
            .as_ref()
            .zip(self.frame_hash)
            .map(|((cache, mmproj), frame)| (cache, (mmproj.clone(), frame, image)));
        if let Some(hit) = key.as_ref().and_then(|(cache, k)| cache.get(k)) {
            // mtmd only reads the buffer it is handed (mtmd_helper_decode_image_chunk).
            let p = hit.as_ptr() as *mut f32;
            *held = Some(hit);
            return Ok(p);
        }
        // SAFETY: live mtmd context and chunk (the caller's contract).
        let r = unsafe { sys::mtmd_encode_chunk(self.mtmd.0.as_ptr(), c) };
        if r != 0 {
            return Err(Error::Invalid(format!(
                "mtmd could not encode image chunk {i} (code {r})"
            )));
        }
        self.image_encodes += 1;
        // SAFETY: after a successful encode mtmd's output holds n_tokens x n_embd_inp floats.
        let p = unsafe { sys::mtmd_get_output_embd(self.mtmd.0.as_ptr()) };
        if let Some((cache, k)) = key {
            let n = unsafe {
                sys::mtmd_input_chunk_get_n_tokens(c)
                    * sys::llama_model_n_embd_inp(self.model.0.as_ptr()) as usize
            };
            cache.put(k, unsafe { std::slice::from_raw_parts(p, n) }.to_vec());
        }
        Ok(p)
    }

    /// The next-token logits after the prompt for this frame (what the first answer token is
    /// chosen from); for checking the engine against references.
    pub fn prompt_logits(
        &mut self,
        frame: &image::RgbImage,
        instruction: &str,
    ) -> Result<Vec<f32>> {
        let (chunks, _bmp) = self.start_frame(frame, instruction)?;
        self.prefill(&chunks)?;
        Ok(self.last_logits()?.to_vec())
    }

    /// Tokenizes the frame, checks the context budget and empties the KV cache.
    fn start_frame(
        &mut self,
        frame: &image::RgbImage,
        instruction: &str,
    ) -> Result<(Chunks, Bitmap)> {
        let out = self.tokenize(frame, instruction)?;
        self.frame_hash = self
            .image_cache
            .as_ref()
            .map(|_| ImageEmbeddingCache::frame_hash(frame));
        crate::policy::ensure_fits_context(
            self.positions(&out.0),
            self.max_new_tokens,
            self.n_ctx,
        )?;
        // SAFETY: live context; a new frame starts from an empty KV cache.
        unsafe { sys::llama_memory_clear(sys::llama_get_memory(self.ctx.0.as_ptr()), true) };
        Ok(out)
    }

    /// What `act` decides, and at each answer step the logits of the tokens the codec allowed
    /// there (in the codec's order): how sure the policy was, for comparing two files of one
    /// model below the decision boundary.
    pub fn act_scored(
        &mut self,
        frame: &image::RgbImage,
        instruction: &str,
    ) -> Result<(Decision, Vec<Vec<f32>>)> {
        self.answer(frame, instruction, None, true)
    }

    /// The allowed tokens' logits at each step of `answer` fed back as if this policy had
    /// chosen it (teacher forcing): another policy's answer scored by this one.
    pub fn forced_scores(
        &mut self,
        frame: &image::RgbImage,
        instruction: &str,
        answer: &[u32],
    ) -> Result<Vec<Vec<f32>>> {
        Ok(self.answer(frame, instruction, Some(answer), true)?.1)
    }

    /// One frame's answer: greedy among the codec's allowed tokens, or `forced`'s tokens in turn
    /// (cut at the token budget); with `keep`, each step's allowed logits too.
    fn answer(
        &mut self,
        frame: &image::RgbImage,
        instruction: &str,
        forced: Option<&[u32]>,
        keep: bool,
    ) -> Result<(Decision, Vec<Vec<f32>>)> {
        let t0 = Instant::now();
        let (chunks, _bmp) = self.start_frame(frame, instruction)?;
        let preprocess = t0.elapsed();
        let (_, encode, prefill) = self.prefill(&chunks)?;
        let t1 = Instant::now();
        let end = self.codec.contract().end_token_id;
        let budget = forced.map_or(self.max_new_tokens, |f| f.len().min(self.max_new_tokens));
        let (mut tokens, mut scores) = (Vec::new(), Vec::new());
        while tokens.len() < budget {
            let allowed = self.codec.allowed_next(&tokens);
            let logits = self.last_logits()?;
            let next = match forced {
                Some(f) => f[tokens.len()],
                None => match argmax_among(logits, &allowed) {
                    Some(id) => id,
                    None => break,
                },
            };
            // One row per answer token; the contract's ids are in the vocabulary (checked when
            // it was loaded for this tokenizer).
            if keep {
                scores.push(allowed.iter().map(|&id| logits[id as usize]).collect());
            }
            tokens.push(next);
            if next == end || tokens.len() == budget {
                break;
            }
            let mut tok = next as sys::llama_token;
            // SAFETY: a one-token batch over `tok`, positions continued by llama.cpp.
            let rc = unsafe {
                sys::llama_decode(self.ctx.0.as_ptr(), sys::llama_batch_get_one(&mut tok, 1))
            };
            if rc != 0 {
                return Err(Error::Invalid(format!("llama_decode failed (code {rc})")));
            }
        }
        let decode = t1.elapsed();
        let t2 = Instant::now();
        let (action, refusal) = self.codec.decide(&tokens);
        let decision = Decision {
            action,
            tokens,
            refused: refusal.map(|r| r.to_string()),
            timings: Timings {
                preprocess,
                encode,
                prefill,
                decode,
                parse: t2.elapsed(),
            },
        };
        Ok((decision, scores))
    }

    /// Logits of the last evaluated position.
    fn last_logits(&self) -> Result<&[f32]> {
        // SAFETY: after a decode with the last output requested; n_vocab floats.
        let p = unsafe { sys::llama_get_logits_ith(self.ctx.0.as_ptr(), -1) };
        if p.is_null() {
            return Err(Error::Invalid("llama.cpp returned no logits".into()));
        }
        Ok(unsafe { std::slice::from_raw_parts(p, self.model.n_vocab()) })
    }
}

impl Policy for LlamaPolicy {
    fn act(&mut self, frame: &image::RgbImage, instruction: &str) -> Result<Decision> {
        Ok(self.answer(frame, instruction, None, false)?.0)
    }

    fn contract(&self) -> Option<&crate::action::ActionContract> {
        Some(self.codec().contract())
    }
}
