//! `litevla bench-train`: the fine-tune step's speed and memory vs PyTorch + PEFT.

use crate::train::bench::{bench_train, BenchTrainOptions, StepTiming, PAPER_RECIPE};
use anyhow::Context;
use indicatif::ProgressStyle;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct BenchTrainArgs {
    /// Checkpoint to train on (e.g. `litevla scaffold --preset smolvlm-256m`).
    #[arg(long)]
    pub model: String,
    /// Recipe whose [lora] and [optimizer] define the step (default: the paper's,
    /// recipes/smolvlm-256m-lora.toml, built in).
    #[arg(long)]
    pub recipe: Option<PathBuf>,
    /// Timed steps per engine.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Untimed steps first.
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    /// Also time the step with candle's composed ops: norm, attention, RoPE, SwiGLU and the LoRA
    /// projection composed (the step before the fused kernels), then the frozen matmul too.
    #[arg(long)]
    pub compare_composed: bool,
    /// Timed vision tower + connector forwards per engine (the feature cache's inference
    /// pass on the bench frame); 0 skips them.
    #[arg(long, default_value_t = 3)]
    pub vision_runs: usize,
    /// Python with torch, transformers and peft: runs the same step in PyTorch too.
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// The PyTorch side (default: the source tree's copy, so the command runs from any folder,
    /// as `litevla bench --peers` does).
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/bench_train_torch.py"))]
    pub script: PathBuf,
    /// Write the full report (per-step times) as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    // Where candle's step runs; the PyTorch step runs on the same device.
    #[command(flatten)]
    pub device: crate::model::DeviceArg,
}

fn mib(b: Option<u64>) -> String {
    b.map_or("?".into(), |b| {
        format!("{:.0} MiB", b as f64 / (1 << 20) as f64)
    })
}

pub fn run(a: BenchTrainArgs) -> anyhow::Result<ExitCode> {
    let (recipe, origin) = match &a.recipe {
        Some(p) => (
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            p.display().to_string(),
        ),
        None => (
            PAPER_RECIPE.to_string(),
            "recipes/smolvlm-256m-lora.toml".into(),
        ),
    };
    // The step inputs handed to the PyTorch script; removed afterwards.
    let work = std::env::temp_dir().join(format!("litevla-bench-train-{}", std::process::id()));
    let opts = BenchTrainOptions {
        model: a.model.clone(),
        recipe,
        recipe_origin: origin,
        steps: a.steps,
        warmup: a.warmup,
        compare_composed: a.compare_composed,
        vision_runs: a.vision_runs,
        python: a.python,
        script: a.script,
        work_dir: work.clone(),
        device: a.device.device,
    };
    let bar = crate::progress::bar(0, "bench-train", "steps").with_style(
        ProgressStyle::with_template("{msg:>18} [{bar:40}] {pos}/{len} steps {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let r = bench_train(&opts, &bar);
    let _ = std::fs::remove_dir_all(&work);
    let r = r.with_context(|| format!("bench-train on {}", a.model))?;
    bar.finish_and_clear();
    println!(
        "{} threads, sequence {} tokens ({} action), {} LoRA parameters, median of {} steps after {} warm-up",
        r.threads, r.seq_len, r.n_target, r.lora_params, a.steps, a.warmup
    );
    let show = |t: &StepTiming| {
        println!(
            "{:<48} median {:.3} s/step  peak RSS {}  first loss {:.5}",
            t.engine,
            t.median_s,
            mib(t.peak_rss_bytes),
            t.first_loss
        )
    };
    show(&r.litevla);
    r.composed.iter().for_each(show);
    if let [kernels, plain] = &r.composed[..] {
        println!(
            "fused-kernel speedup: {:.2}x, frozen-matmul speedup: {:.2}x, both: {:.2}x",
            kernels.median_s / r.litevla.median_s,
            plain.median_s / kernels.median_s,
            plain.median_s / r.litevla.median_s
        );
    }
    if let Some(t) = &r.torch {
        let med = t["median_s"].as_f64().unwrap_or(f64::NAN);
        println!(
            "{:<48} median {:.3} s/step  peak RSS {}  first loss {:.5}",
            format!(
                "{} + PEFT ({}, {} threads)",
                t["engine"].as_str().unwrap_or("torch"),
                t["attn_implementation"].as_str().unwrap_or("?"),
                t["threads"]
            ),
            med,
            mib(t["peak_rss_bytes"].as_u64()),
            t["first_loss"].as_f64().unwrap_or(f64::NAN)
        );
        println!(
            "ratio litevla / torch: {:.2} (<= 1 means litevla is at least as fast)",
            r.litevla.median_s / med
        );
    }
    if let Some(ours) = r.vision_median_s {
        let theirs = r.torch.as_ref().and_then(|t| t["vision_median_s"].as_f64());
        println!(
            "vision tower + connector, {} tiles: litevla median {ours:.3} s{}",
            r.vision_tiles,
            theirs.map_or(String::new(), |t| format!(
                ", torch {t:.3} s, ratio {:.2} (features differ by at most {:.1e})",
                ours / t,
                r.torch
                    .as_ref()
                    .and_then(|t| t["vision_max_abs_diff"].as_f64())
                    .unwrap_or(f64::NAN)
            ))
        );
    }
    if let Some(p) = &a.json {
        let json = serde_json::to_string_pretty(&r)?;
        crate::fsutil::write_atomic(p, json.as_bytes())?;
    }
    Ok(ExitCode::SUCCESS)
}
