//! The PyTorch engine of `litevla fine-tune` (`--engine torch`, docs/torch.md): the same recipe
//! and dataset trained with DDP under torchrun or Accelerate, for users past one machine.
//! litevla prepares the inputs (its own processor output, sampler, schedule and initial
//! adapter), launches `python/litevla_torch_train.py` (or prints the line for a scheduler), and
//! after the run evaluates the adapter with its own evaluator and writes the run's page, so
//! merge, export, validate and the release record take the run folder unchanged.

pub mod inputs;
pub mod launch;

pub use inputs::Summary;
pub use launch::{Launcher, TorchOptions};

use crate::data::Split;
use crate::train::trainer::{restore_adapter, Baseline, Cached, FeatureCache, Setup};
use crate::train::{Recipe, RunSummary};
use crate::{Error, Result};
use std::path::Path;

/// What `fine-tune --engine torch` did.
pub enum TorchRun {
    /// The inputs are prepared and this line starts the run (`--print-command`); after it,
    /// `--finish` evaluates and writes the page.
    Printed { line: String },
    Trained {
        run: Box<RunSummary>,
        summary: Summary,
    },
}

/// Which part of the run this call does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Prepare, launch here, evaluate.
    All,
    /// Prepare and print the launch line.
    Print,
    /// Evaluate the adapter a finished launch left, and write the page.
    Finish,
}

pub fn fine_tune(
    recipe: &Recipe,
    resume: bool,
    progress: bool,
    device: &candle_core::Device,
    opts: &TorchOptions,
    stage: Stage,
) -> Result<TorchRun> {
    let out = &recipe.output;
    // An interpreter that cannot train is found before minutes of preparation.
    if stage == Stage::All {
        launch::check_python(&opts.python)?;
    }
    // `device` is where litevla evaluates the adapter; the ranks take Accelerate's device.
    let setup = Setup::new(recipe, resume || stage == Stage::Finish, device)?;
    if setup.level != Cached::Connector {
        return Err(Error::Config {
            path: "recipe lora.targets".into(),
            msg: "the torch engine trains adapters of the text model (text, lm_head); vision or \
                  connector targets need the candle engine"
                .into(),
        });
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let dir = out.join(inputs::INPUTS_DIR);
    // The processor's tiles, not features: the frozen tower runs on the ranks.
    let train = setup.examples(
        Split::Train,
        &mut FeatureCache::new(Cached::Pixels),
        progress,
    )?;
    if stage != Stage::Finish {
        setup.contract.save(&out.join("contract.json"))?;
        inputs::write(&setup, &train, recipe, opts.world(), &dir)?;
        let quiet = !progress || crate::progress::is_off();
        let argv = opts.argv(&dir.join(inputs::SCRIPT_FILE), &dir, out, resume, quiet);
        if stage == Stage::Print {
            return Ok(TorchRun::Printed {
                line: launch::shell_line(&argv),
            });
        }
        launch::run(&argv)?;
    }
    let summary = Summary::read(&dir)?;
    // PEFT trained the factors litevla's adapter has, no more (a target pattern read another
    // way would adapt other modules).
    if summary.lora_params != setup.adapter.num_params() {
        return Err(Error::Invalid(format!(
            "{}: the torch run trained {} LoRA parameters, litevla's adapter has {}",
            dir.join("summary.json").display(),
            summary.lora_params,
            setup.adapter.num_params()
        )));
    }
    let adapter_dir = out.join("adapter");
    restore_adapter(&adapter_dir, &setup.adapter)?;
    let val = setup.examples(
        Split::Val,
        &mut FeatureCache::new(Cached::Connector),
        progress,
    )?;
    let eval = setup.evaluate(&val, &Baseline::new(&train), recipe.train.max_eval_frames)?;
    record_eval(&out.join("metrics.jsonl"), &eval)?;
    setup.finish(out, &summary.losses, &eval)?;
    let t = &recipe.train;
    Ok(TorchRun::Trained {
        run: Box::new(RunSummary {
            output: out.clone(),
            steps: summary.steps,
            final_loss: summary.final_loss,
            eval,
            lora_params: setup.adapter.num_params(),
            feature_seconds: summary.feature_seconds,
            feature_frames: summary.feature_frames,
            step_seconds: summary.step_seconds,
            frames_per_step: t.batch_size * t.grad_accum * summary.world,
        }),
        summary,
    })
}

/// Puts the final evaluation into the last `metrics.jsonl` row, where the candle trainer
/// writes it, so the page's chart and anything reading the log find it in one place.
fn record_eval(path: &Path, eval: &crate::train::Evaluation) -> Result<()> {
    let text = crate::fsutil::read_text(path)?;
    let mut rows: Vec<serde_json::Value> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str(l).map_err(|e| Error::Config {
                path: path.display().to_string(),
                msg: e.to_string(),
            })
        })
        .collect::<Result<_>>()?;
    let last = rows.last_mut().ok_or_else(|| Error::Config {
        path: path.display().to_string(),
        msg: "no step rows: the torch run logged nothing".into(),
    })?;
    last["eval"] = serde_json::to_value(eval).expect("serializes");
    let body: String = rows.iter().map(|r| format!("{r}\n")).collect();
    crate::fsutil::write_atomic(path, body.as_bytes())
}
