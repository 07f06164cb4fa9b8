//! `litevla infer`: one frame through the candle model, for debugging and outside checks.

use crate::model::generate::{generate, GenerateOptions};
use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct InferArgs {
    /// Checkpoint: a local HF-layout folder or a Hub repo id (e.g. HuggingFaceTB/SmolVLM-256M-Instruct).
    #[arg(long)]
    pub model: String,
    /// Camera frame (PNG or JPEG).
    #[arg(long)]
    pub image: PathBuf,
    #[arg(long)]
    pub instruction: String,
    #[arg(long, default_value_t = 12)]
    pub max_new_tokens: usize,
    /// Write input_ids, pixel_values, prompt_logits and step_logits as safetensors here.
    #[arg(long)]
    pub dump: Option<PathBuf>,
    #[command(flatten)]
    pub device: crate::model::DeviceArg,
}

pub fn run(args: InferArgs) -> Result<()> {
    let dev = args.device.device.open()?;
    let t0 = Instant::now();
    let lm = crate::model::LoadedModel::load(&args.model, &dev)
        .with_context(|| format!("loading model {}", args.model))?;
    let load = t0.elapsed();
    let frame = crate::model::image::load_frame(&args.image)?;
    let t1 = Instant::now();
    let enc = lm.processor.encode(&frame, &args.instruction)?;
    let preprocess = t1.elapsed();
    let t2 = Instant::now();
    let feats = lm
        .model
        .frame_features(&enc.pixels, crate::model::Mode::Infer)?;
    let encode = t2.elapsed();
    let opts = GenerateOptions {
        max_new_tokens: args.max_new_tokens,
        eos: lm.eos_ids()?,
        keep_logits: args.dump.is_some(),
        constraint: None,
    };
    let g = generate(&lm.model, &enc.input_ids, Some(&feats), &opts)?;
    let text = lm
        .processor
        .tokenizer()
        .decode(&g.tokens, false)
        .map_err(|e| anyhow::anyhow!("decoding tokens: {e}"))?;
    println!("prompt tokens: {}", enc.input_ids.len());
    println!("tokens: {:?}", g.tokens);
    println!("text: {text:?}");
    eprintln!(
        "on {}: load {:.0} ms, preprocess {:.1} ms, vision {:.0} ms, prefill {:.0} ms, decode {:.0} ms ({} tokens)",
        crate::model::device::label(&dev),
        ms(load),
        ms(preprocess),
        ms(encode),
        ms(g.prefill),
        ms(g.decode),
        g.tokens.len()
    );
    if let Some(dir) = &args.dump {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let mut t: HashMap<String, Tensor> = HashMap::new();
        let n = enc.input_ids.len();
        t.insert(
            "input_ids".into(),
            Tensor::from_vec(enc.input_ids.clone(), n, &Device::Cpu)?,
        );
        t.insert("pixel_values".into(), enc.pixels.tensor.clone());
        t.insert("image_features".into(), feats);
        if let Some(p) = g.prompt_logits {
            t.insert("prompt_logits".into(), p);
        }
        if !g.step_logits.is_empty() {
            t.insert("step_logits".into(), Tensor::stack(&g.step_logits, 0)?);
        }
        t.insert(
            "generated_ids".into(),
            Tensor::new(g.tokens.as_slice(), &Device::Cpu)?,
        );
        let path = dir.join("infer.safetensors");
        crate::fsutil::save_safetensors_atomic(&t, &path)?;
        println!("dump: {}", path.display());
    }
    Ok(())
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}
