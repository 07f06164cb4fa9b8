//! `litevla calibrate`: an importance matrix (llama.cpp's imatrix GGUF) from the F32 policy on
//! demonstration frames, or from a text file as llama-imatrix makes one.

use super::policy_args::EngineArgs;
use crate::calibrate::{calibrate_frames, calibrate_text, FrameOptions, Summary, TextOptions};
use crate::data::Split;
use crate::export::{export, ExportOptions, Quant};
use anyhow::Context;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// The F32 text GGUF (its mmproj beside it), or a merged checkpoint folder (exported to
    /// F32 first, into a folder beside --out that is removed afterwards).
    #[arg(long)]
    pub model: PathBuf,
    /// The mmproj of a GGUF --model (default: the one `litevla export` wrote beside it).
    #[arg(long)]
    pub mmproj: Option<PathBuf>,
    /// Dataset whose frames to calibrate on (each frame's demonstrated answer teacher-forced).
    #[arg(long, required_unless_present = "text", conflicts_with = "text")]
    pub data: Option<PathBuf>,
    /// Calibrate on the frames of this split; figures belong on the other.
    #[arg(long, value_enum, default_value = "train")]
    pub split: Split,
    /// At most this many frames, spread evenly over the split (0: all).
    #[arg(long, default_value_t = 0)]
    pub max_frames: usize,
    /// Weight of the answer positions' activations (the tokens the gate scores) against the
    /// image and prompt positions' 1.
    #[arg(long, default_value_t = 1.0)]
    pub answer_weight: f64,
    /// Also collect the output projection's input (llama-imatrix's flag; here it covers
    /// SmolVLM's tied token embedding, the matmul whose logits pick the action tokens).
    #[arg(long)]
    pub process_output: bool,
    /// Also collect the vision tower's weights (for `export --mmproj-quant q4_k_m|q8_0`); about
    /// 6x slower, and it did not pay on the steering policy (docs/calibrate.md).
    #[arg(long, conflicts_with = "text")]
    pub vision: bool,
    /// A text file instead of frames: llama-imatrix's computation (`-f FILE -c CHUNK`).
    #[arg(long)]
    pub text: Option<PathBuf>,
    /// With --text: positions per chunk (llama-imatrix's -c).
    #[arg(long, default_value_t = 512, requires = "text")]
    pub chunk: u32,
    /// With --text: at most this many chunks (0: all).
    #[arg(long, default_value_t = 0, requires = "text")]
    pub max_chunks: usize,
    /// The imatrix GGUF to write (for `litevla export --imatrix` or llama-quantize --imatrix).
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub engine: EngineArgs,
}

/// An F32 export of the checkpoint folder `model` into `dir`: its text file.
fn export_f32(model: &Path, dir: &Path, threads: Option<usize>) -> anyhow::Result<PathBuf> {
    let bar = crate::progress::bar(0, "export", "tensors");
    let opts = ExportOptions {
        model: model.to_path_buf(),
        out_dir: dir.to_path_buf(),
        name: Some("calibrate".into()),
        quant: Quant::F32,
        mmproj_quant: None,
        overrides: vec![],
        contract: None,
        threads: threads.unwrap_or(2) as i32,
        imatrix: None,
    };
    let r = export(&opts, &bar).with_context(|| format!("exporting {} to F32", model.display()))?;
    bar.finish_and_clear();
    Ok(r.text)
}

pub fn run(a: CalibrateArgs) -> anyhow::Result<ExitCode> {
    // The matrix weighs the rounding of the base's own weights; an adapter is never rounded.
    if a.engine.lora.is_some() {
        return Err(crate::Error::Usage {
            flag: "--lora".into(),
            msg: "calibrate collects the F32 model's own activations; it applies no adapter".into(),
        }
        .into());
    }
    if a.engine.device.device != crate::model::DeviceChoice::Auto {
        return Err(crate::Error::Usage {
            flag: "--device".into(),
            msg: "is where candle runs; calibrate runs llama.cpp's F32 GGUF (use --n-gpu-layers)"
                .into(),
        }
        .into());
    }
    let engine = a.engine.options();
    let staging = a.model.is_dir().then(|| {
        let mut s = a.out.clone().into_os_string();
        s.push(".f32-export.partial");
        PathBuf::from(s)
    });
    let result = (|| {
        let text = match &staging {
            Some(dir) => export_f32(&a.model, dir, engine.threads)?,
            None => a.model.clone(),
        };
        let bar = crate::progress::bar(0, "calibrate", "chunks");
        let (m, s) = match (&a.text, &a.data) {
            (Some(prompts), _) => calibrate_text(
                &TextOptions {
                    text_gguf: text,
                    prompts: prompts.clone(),
                    chunk: a.chunk,
                    max_chunks: a.max_chunks,
                    threads: engine.threads,
                },
                &bar,
            )?,
            (None, Some(data)) => calibrate_frames(
                &FrameOptions {
                    text,
                    mmproj: a.mmproj.clone(),
                    data: data.clone(),
                    split: a.split,
                    max_frames: a.max_frames,
                    answer_weight: a.answer_weight,
                    process_output: a.process_output,
                    vision: a.vision,
                    engine: engine.clone(),
                },
                &bar,
            )?,
            (None, None) => unreachable!("clap requires --data or --text"),
        };
        bar.finish_and_clear();
        m.write(&a.out)?;
        Ok::<Summary, anyhow::Error>(s)
    })();
    if let Some(dir) = &staging {
        let _ = std::fs::remove_dir_all(dir);
    }
    let s = result.with_context(|| format!("calibrating {}", a.model.display()))?;
    println!(
        "{}: {} weights from {} {} ({} positions, {} of them answer positions)",
        a.out.display(),
        s.weights,
        s.chunks,
        if a.text.is_some() { "chunks" } else { "frames" },
        s.positions,
        s.answer_positions
    );
    Ok(ExitCode::SUCCESS)
}
