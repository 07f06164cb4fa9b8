//! `litevla bench-train`: the fine-tune step on one frame, timed, beside the same step in
//! PyTorch + PEFT (scripts/bench_train_torch.py) on the same checkpoint, sequence, LoRA
//! setting and thread count. The step is the trainer's own (`accumulated_grads`, `clip`,
//! AdamW) on cached frozen-vision features; the features are computed once, untimed, on both
//! sides.

use super::checkpoint::clip;
use super::optim::AdamW;
use super::recipe::Recipe;
use super::trainer::{accumulated_grads, Cached, Example};
use crate::action::{Action, ActionContract, Interval};
use crate::model::lora::{LoraAdapter, TargetModules};
use crate::model::ops::{self, Kernels};
use crate::model::{LoadedModel, Mode};
use crate::stats::median;
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use indicatif::ProgressBar;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The paper's setting (r=8, alpha=8 on the 7 text projections, AdamW), the bench's default.
pub const PAPER_RECIPE: &str = include_str!("../../recipes/smolvlm-256m-lora.toml");

#[derive(Debug, Clone)]
pub struct BenchTrainOptions {
    pub model: String,
    /// Recipe text whose `lora` and `optimizer` sections define the step.
    pub recipe: String,
    pub recipe_origin: String,
    pub steps: usize,
    pub warmup: usize,
    /// Also time the step with candle's composed ops instead of our kernels: the fused ops
    /// off, then `FrozenMatmul` off too (plain candle autograd).
    pub compare_composed: bool,
    /// Timed vision tower + connector forwards (inference, the feature cache's pass) per
    /// engine, after the untimed one that makes the step's features; 0 skips them.
    pub vision_runs: usize,
    /// Python with torch + transformers + peft; runs the PyTorch step when given.
    pub python: Option<PathBuf>,
    pub script: PathBuf,
    /// Folder for the step inputs handed to the script.
    pub work_dir: PathBuf,
    /// Where candle runs; the PyTorch step runs on the same device.
    pub device: crate::model::DeviceChoice,
}

#[derive(Debug, Clone, Serialize)]
pub struct StepTiming {
    pub engine: String,
    pub step_seconds: Vec<f64>,
    pub median_s: f64,
    pub peak_rss_bytes: Option<u64>,
    /// Loss of the first step: B starts at zero, so it is the base model's loss and must agree
    /// across engines (the check that both run the same sequence).
    pub first_loss: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct BenchTrainReport {
    pub threads: usize,
    pub seq_len: usize,
    pub n_target: usize,
    pub lora_params: usize,
    pub litevla: StepTiming,
    /// With `compare_composed`: the composed kernels, then composed kernels and matmul.
    pub composed: Vec<StepTiming>,
    /// The frame's image tiles, and litevla's vision forward times (`vision_runs` of them).
    pub vision_tiles: usize,
    pub vision_seconds: Vec<f64>,
    pub vision_median_s: Option<f64>,
    pub torch: Option<serde_json::Value>,
}

/// Peak resident set size of this process (`VmHWM`), in bytes.
pub fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Resets the peak (Linux `clear_refs` value 5), so each phase reports its own.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

pub fn bench_train(opts: &BenchTrainOptions, progress: &ProgressBar) -> Result<BenchTrainReport> {
    if opts.steps == 0 {
        return Err(Error::Invalid(
            "bench-train: --steps must be at least 1".into(),
        ));
    }
    let recipe = Recipe::parse(&opts.recipe, &opts.recipe_origin, &[])?;
    let dev = opts.device.open()?;
    let mut lm = LoadedModel::load(&opts.model, &dev)?;
    let img = crate::model::image::pattern_frame(lm.processor.tile_size() as u32);
    let instruction = "drive to the red cube";
    let enc = lm.processor.encode(&img, instruction)?;
    let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.0, 1.0)];
    let contract = ActionContract::build(
        lm.processor.tokenizer(),
        &recipe.codec,
        limits,
        Some(limits),
    )?;
    let target = contract.codec()?.encode(Action::from_array([0.2, -0.3]));
    let features = lm.model.frame_features(&enc.pixels, Mode::Infer)?.detach();
    let vision_seconds = (0..opts.vision_runs)
        .map(|_| {
            let t0 = Instant::now();
            lm.model.frame_features(&enc.pixels, Mode::Infer)?;
            // A GPU's kernels return before they ran.
            dev.synchronize()?;
            Ok(t0.elapsed().as_secs_f64())
        })
        .collect::<Result<Vec<_>>>()?;
    let n_prompt = enc.input_ids.len();
    let mut ids = enc.input_ids.clone();
    ids.extend(&target);
    let ex = Example {
        ids: ids.clone(),
        n_prompt,
        n_target: target.len(),
        features,
        slots: enc.pixels.tensor.dim(0)?,
        action: Action::from_array([0.2, -0.3]),
    };
    let lcfg = recipe.lora.config(&opts.model)?;
    let targets = lcfg.targets.clone();

    let ours = Kernels {
        frozen_matmul: true,
        fused: true,
    };
    let variants: Vec<(Kernels, &str)> = if opts.compare_composed {
        vec![
            (
                Kernels {
                    fused: false,
                    ..ours
                },
                "litevla, composed norm/attention/RoPE/SwiGLU/LoRA",
            ),
            (
                Kernels {
                    fused: false,
                    frozen_matmul: false,
                },
                "litevla, composed kernels and matmul",
            ),
        ]
    } else {
        Vec::new()
    };
    progress.set_length(((opts.warmup + opts.steps) * (1 + variants.len())) as u64);
    let run =
        |kernels: Kernels, engine: &str, lm: &mut LoadedModel| -> Result<(StepTiming, usize)> {
            ops::set_kernels(kernels);
            reset_peak_rss();
            let adapter = LoraAdapter::init(&mut lm.model, lcfg.clone(), recipe.seed)?;
            let vars = adapter.vars();
            let mut opt = AdamW::new(&vars)?;
            let mut times = Vec::new();
            let mut first_loss = f64::NAN;
            for i in 0..opts.warmup + opts.steps {
                adapter.train(i as u64);
                let t0 = Instant::now();
                let (mut g, loss) = accumulated_grads(lm, &vars, &[vec![&ex]], Cached::Connector)?;
                clip(&mut g, recipe.optimizer.max_grad_norm)?;
                opt.step(&vars, &g, recipe.optimizer.lr, &recipe.optimizer)?;
                dev.synchronize()?;
                let dt = t0.elapsed().as_secs_f64();
                if i == 0 {
                    first_loss = loss;
                }
                if i >= opts.warmup {
                    times.push(dt);
                }
                progress.inc(1);
            }
            ops::set_kernels(ours);
            let timing = StepTiming {
                engine: engine.into(),
                median_s: median(&times),
                step_seconds: times,
                peak_rss_bytes: peak_rss(),
                first_loss,
            };
            Ok((timing, adapter.num_params()))
        };
    progress.set_message("litevla");
    let (litevla, lora_params) = run(ours, "litevla", &mut lm)?;
    let mut composed = Vec::new();
    for (kernels, engine) in variants {
        progress.set_message("litevla composed");
        composed.push(run(kernels, engine, &mut lm)?.0);
    }
    let threads = candle_core::utils::get_num_threads();
    let torch = match &opts.python {
        None => None,
        Some(py) => {
            progress.set_message("pytorch");
            let pixels = enc.pixels.tensor.clone();
            drop(lm);
            Some(run_torch(
                opts,
                py,
                &ids,
                &pixels,
                &ex.features,
                n_prompt,
                &recipe,
                &targets,
                threads,
                &dev,
            )?)
        }
    };
    Ok(BenchTrainReport {
        threads,
        seq_len: ids.len(),
        n_target: target.len(),
        lora_params,
        litevla,
        composed,
        vision_tiles: enc.pixels.tensor.dim(0)?,
        vision_median_s: (!vision_seconds.is_empty()).then(|| median(&vision_seconds)),
        vision_seconds,
        torch,
    })
}

#[allow(clippy::too_many_arguments)]
fn run_torch(
    opts: &BenchTrainOptions,
    python: &Path,
    ids: &[u32],
    pixels: &Tensor,
    features: &Tensor,
    n_prompt: usize,
    recipe: &Recipe,
    targets: &TargetModules,
    threads: usize,
    dev: &Device,
) -> Result<serde_json::Value> {
    std::fs::create_dir_all(&opts.work_dir).map_err(|e| Error::io(&opts.work_dir, e))?;
    let inputs = opts.work_dir.join("step.safetensors");
    let ids_t = Tensor::new(
        ids.iter().map(|&i| i as i64).collect::<Vec<_>>(),
        &Device::Cpu,
    )?;
    crate::fsutil::save_safetensors_atomic(
        &HashMap::from([
            ("input_ids".to_string(), ids_t),
            ("pixel_values".to_string(), pixels.clone()),
            // The torch side reports how far its own features are from these.
            ("features".to_string(), features.clone()),
        ]),
        &inputs,
    )?;
    let o = &recipe.optimizer;
    let settings = serde_json::json!({
        "n_prompt": n_prompt,
        "r": recipe.lora.r,
        "alpha": recipe.lora.alpha,
        "dropout": recipe.lora.dropout,
        "target_modules": targets,
        "lr": o.lr, "beta1": o.beta1, "beta2": o.beta2, "eps": o.eps,
        "weight_decay": o.weight_decay, "max_grad_norm": o.max_grad_norm,
        // PyTorch's name for the same device: "cpu" or "cuda:N".
        "device": crate::model::device::label(dev),
    });
    let settings_path = opts.work_dir.join("step.json");
    crate::fsutil::write_atomic(&settings_path, settings.to_string().as_bytes())?;
    let files = crate::model::hub::resolve(&opts.model)?;
    let mut cmd = std::process::Command::new(python);
    cmd.arg(&opts.script)
        .arg("--checkpoint")
        .arg(&files.dir)
        .arg("--inputs")
        .arg(&inputs)
        .arg("--settings")
        .arg(&settings_path)
        .args(["--threads", &threads.to_string()])
        .args(["--steps", &opts.steps.to_string()])
        .args(["--warmup", &opts.warmup.to_string()])
        .args(["--vision-runs", &opts.vision_runs.to_string()]);
    crate::subprocess::run_json(cmd, &opts.script)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peak_rss_is_read_from_proc() {
        let before = peak_rss().expect("VmHWM on Linux");
        let big = vec![1u8; 64 << 20];
        std::hint::black_box(&big);
        assert!(peak_rss().unwrap() >= before.max(64 << 20));
    }
}
