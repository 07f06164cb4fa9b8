//! `litevla calibrate`: an importance matrix for llama.cpp's quantizer from the policy's own
//! frames. See docs/calibrate.md.
//!
//! It runs in llama.cpp, on the F32 GGUF pair, through the eval callback (as llama-imatrix
//! does), not in candle: the activations are then the engine's that ships, the weights carry
//! the GGUF names the quantizer looks up (no name map, and q/k rows already permuted), and a
//! text-only run is stock llama-imatrix's computation, so the two can be compared directly.
//! Frames are evaluated with every position an output (image embeddings, the prompt text and
//! the teacher-forced demonstrated answer), so the last layer's FFN sees every row too.

pub mod collector;
pub mod imatrix;

pub use collector::Collector;
pub use imatrix::Imatrix;

use crate::artifact::{frames_sha256, FileDigest};
use crate::data::{Dataset, Split};
use crate::runtime::llama::{LlamaPolicy, Segment, TextEval};
use crate::runtime::{EngineOptions, PolicySpec};
use crate::{Error, Result};
use indicatif::ProgressBar;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Calibration on demonstration frames.
#[derive(Debug, Clone)]
pub struct FrameOptions {
    /// The F32 text GGUF (its mmproj beside it, or `mmproj`).
    pub text: PathBuf,
    pub mmproj: Option<PathBuf>,
    pub data: PathBuf,
    pub split: Split,
    /// At most this many frames, spread evenly over the split (0: all).
    pub max_frames: usize,
    /// Weight of the answer positions' x^2 (1: every position alike).
    pub answer_weight: f64,
    /// Also collect the output projection (the tied token embedding): the matmul whose
    /// logits pick the action tokens.
    pub process_output: bool,
    /// Also collect the mmproj's weights (`v.blk.*`, `mm.*`), for `--mmproj-quant` exports;
    /// off by default: it makes calibration about 6x slower, and on the steering policy the
    /// quantized mmproj drifts as much with it as without (docs/calibrate.md).
    pub vision: bool,
    pub engine: EngineOptions,
}

/// Calibration on text, as llama-imatrix runs: the text's tokens cut into chunks of `chunk`
/// positions, each evaluated from an empty cache and started with BOS.
#[derive(Debug, Clone)]
pub struct TextOptions {
    pub text_gguf: PathBuf,
    pub prompts: PathBuf,
    pub chunk: u32,
    /// At most this many chunks (0: all).
    pub max_chunks: usize,
    pub threads: Option<usize>,
}

/// What a run saw, for the command's summary.
#[derive(Debug, Clone)]
pub struct Summary {
    pub chunks: usize,
    pub positions: usize,
    pub answer_positions: usize,
    pub weights: usize,
}

/// The quantizer only reads F32/F16 weights as they are; activations of an already-quantized
/// file are not the reference's.
fn ensure_unquantized(text: &Path) -> Result<()> {
    use candle_core::quantized::GgmlDType;
    for (name, (t, _)) in crate::export::tensor_types(text)? {
        if !matches!(t, GgmlDType::F32 | GgmlDType::F16 | GgmlDType::BF16) {
            return Err(Error::Tensor {
                path: text.display().to_string(),
                name,
                msg: format!(
                    "is {t:?}: calibrate on the F32 export (`litevla export --quant f32`), \
                     whose activations are the reference's"
                ),
            });
        }
    }
    Ok(())
}

fn frames_of(ds: &Dataset, split: Split, max: usize) -> Result<Vec<crate::data::Row>> {
    let rows: Vec<_> = ds.rows(split)?.collect::<Result<_>>()?;
    if rows.is_empty() {
        return Err(Error::Dataset {
            location: ds.root().display().to_string(),
            msg: format!("the {split:?} split has no frames to calibrate on"),
        });
    }
    if max == 0 || max >= rows.len() {
        return Ok(rows);
    }
    let n = rows.len();
    Ok((0..max).map(|i| rows[i * n / max].clone()).collect())
}

/// Calibrates on `opts.data`'s frames: each frame's prompt and demonstrated answer through the
/// F32 pair, every matmul input of the text model collected.
pub fn calibrate_frames(opts: &FrameOptions, bar: &ProgressBar) -> Result<(Imatrix, Summary)> {
    if !(opts.answer_weight.is_finite() && opts.answer_weight > 0.0) {
        return Err(Error::Usage {
            flag: "--answer-weight".into(),
            msg: format!("{} is not a positive number", opts.answer_weight),
        });
    }
    ensure_unquantized(&opts.text)?;
    let ds = Dataset::open(&opts.data)?;
    let rows = frames_of(&ds, opts.split, opts.max_frames)?;
    let mmproj = PolicySpec {
        model: opts.text.display().to_string(),
        mmproj: opts.mmproj.clone(),
        ..Default::default()
    }
    .mmproj_path()?;
    let collector = Collector::new(opts.process_output);
    // SAFETY: the collector outlives the policy (dropped first, below), and is only read
    // through shared references while decodes run.
    let mut policy = unsafe {
        LlamaPolicy::open_hooked(
            &opts.text,
            &mmproj,
            None,
            &opts.engine,
            collector.hook(),
            opts.vision,
        )?
    };
    bar.set_length(rows.len() as u64);
    let (mut positions, mut answers) = (0usize, 0usize);
    let mut images = Vec::with_capacity(rows.len());
    for row in &rows {
        let path = ds.image_path(row);
        let frame = crate::model::image::load_frame(&path)?;
        let answer = policy.codec().encode(row.record.action);
        positions +=
            policy.eval_every_position(&frame, &row.record.instruction, &answer, |seg, _| {
                collector.set_weight(match seg {
                    Segment::Answer => opts.answer_weight,
                    Segment::Prompt | Segment::Image => 1.0,
                })
            })?;
        answers += answer.len();
        if let Some(e) = collector.take_error() {
            return Err(Error::Invalid(format!("{}: {e}", path.display())));
        }
        images.push(path);
        bar.inc(1);
    }
    drop(policy);
    let provenance = BTreeMap::from([
        ("model".into(), opts.text.display().to_string()),
        ("model_sha256".into(), FileDigest::of(&opts.text)?.sha256),
        ("mmproj_sha256".into(), FileDigest::of(&mmproj)?.sha256),
        ("split".into(), format!("{:?}", opts.split).to_lowercase()),
        ("frames".into(), rows.len().to_string()),
        (
            "frames_sha256".into(),
            frames_sha256(ds.root(), images.iter().map(PathBuf::as_path))?,
        ),
        ("answer_weight".into(), opts.answer_weight.to_string()),
        ("process_output".into(), opts.process_output.to_string()),
        ("vision".into(), opts.vision.to_string()),
    ]);
    let stats = collector.into_stats();
    let summary = Summary {
        chunks: rows.len(),
        positions,
        answer_positions: answers,
        weights: stats.len(),
    };
    let per_frame = (positions / rows.len().max(1)) as u32;
    let m = Imatrix::from_stats(
        stats,
        vec![opts.data.display().to_string()],
        rows.len() as u32,
        per_frame,
        provenance,
    );
    Ok((m, summary))
}

/// Calibrates on a text file as llama-imatrix does (`-f TEXT -c CHUNK`, every chunk one
/// batch): at least two chunks of tokens are needed, as there.
pub fn calibrate_text(opts: &TextOptions, bar: &ProgressBar) -> Result<(Imatrix, Summary)> {
    ensure_unquantized(&opts.text_gguf)?;
    let text = crate::fsutil::read_text(&opts.prompts)?;
    let collector = Collector::new(false);
    // SAFETY: as in calibrate_frames.
    let mut eval =
        unsafe { TextEval::open(&opts.text_gguf, opts.chunk, opts.threads, collector.hook())? };
    let tokens = eval.tokenize(&text)?;
    let n_ctx = eval.n_ctx();
    if tokens.len() < 2 * n_ctx {
        return Err(Error::Dataset {
            location: opts.prompts.display().to_string(),
            msg: format!(
                "{} tokens; a chunk size of {n_ctx} needs at least {} (two chunks, as llama-imatrix)",
                tokens.len(),
                2 * n_ctx
            ),
        });
    }
    let mut n_chunks = tokens.len() / n_ctx;
    if opts.max_chunks > 0 {
        n_chunks = n_chunks.min(opts.max_chunks);
    }
    bar.set_length(n_chunks as u64);
    let bos = eval.bos();
    for c in 0..n_chunks {
        let mut chunk = tokens[c * n_ctx..(c + 1) * n_ctx].to_vec();
        if let Some(b) = bos {
            chunk[0] = b;
        }
        eval.eval_chunk(&chunk)?;
        if let Some(e) = collector.take_error() {
            return Err(Error::Invalid(format!(
                "{} chunk {c}: {e}",
                opts.prompts.display()
            )));
        }
        bar.inc(1);
    }
    drop(eval);
    let provenance = BTreeMap::from([
        ("model".into(), opts.text_gguf.display().to_string()),
        (
            "model_sha256".into(),
            FileDigest::of(&opts.text_gguf)?.sha256,
        ),
        ("text_sha256".into(), FileDigest::of(&opts.prompts)?.sha256),
        ("chunks".into(), n_chunks.to_string()),
    ]);
    let stats = collector.into_stats();
    let summary = Summary {
        chunks: n_chunks,
        positions: n_chunks * n_ctx,
        answer_positions: 0,
        weights: stats.len(),
    };
    let m = Imatrix::from_stats(
        stats,
        vec![opts.prompts.display().to_string()],
        n_chunks as u32,
        n_ctx as u32,
        provenance,
    );
    Ok((m, summary))
}
