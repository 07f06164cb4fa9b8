//! What the PyTorch trainer reads (`OUTPUT/torch/`, docs/torch.md): the train split as
//! litevla's processor makes it, the step plan from litevla's sampler and schedule, the
//! optimizer settings and the adapter's initial factors. The Python side reimplements none of
//! them, so both engines train on the same frames in the same order from the same start.

use crate::train::trainer::{Example, Setup};
use crate::train::Recipe;
use crate::{Error, Result};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// The folder under the run folder.
pub const INPUTS_DIR: &str = "torch";
/// The Python trainer, written into the inputs folder so the command it is launched with
/// names a file that matches this binary.
pub const SCRIPT: &str = include_str!("../../python/litevla_torch_train.py");
pub const SCRIPT_FILE: &str = "litevla_torch_train.py";
/// Bumped with any change the script must follow (it refuses another format).
const PLAN_FORMAT: u32 = 1;

#[derive(Debug, Serialize)]
struct PlanFile<'a> {
    format: u32,
    /// The base's local folder (a Hub id resolved), which transformers loads.
    base_model: String,
    world: usize,
    batch_size: usize,
    grad_accum: usize,
    total_steps: u64,
    seed: u64,
    log_every: u64,
    checkpoint_every: u64,
    optimizer: &'a crate::train::recipe::AdamWRecipe,
    examples: Vec<ExampleMeta>,
}

#[derive(Debug, Serialize)]
struct ExampleMeta {
    n_prompt: usize,
    n_target: usize,
    /// Image slots in the prompt; the stored tiles are the unique ones.
    slots: usize,
}

/// What rank 0 reports when the run ends (`OUTPUT/torch/summary.json`).
#[derive(Debug, Deserialize)]
pub struct Summary {
    pub steps: u64,
    pub final_loss: f64,
    pub losses: Vec<(u64, f64)>,
    pub step_seconds: f64,
    pub feature_seconds: f64,
    pub feature_frames: usize,
    pub world: usize,
    pub torch: String,
    pub lora_params: usize,
}

impl Summary {
    pub fn read(inputs: &Path) -> Result<Self> {
        let p = inputs.join("summary.json");
        if !p.exists() {
            return Err(Error::Invalid(format!(
                "{}: the torch run has not finished (rank 0 writes it last): run the launch \
                 line to its end, with --resume after an interruption",
                p.display()
            )));
        }
        let text = crate::fsutil::read_text(&p)?;
        serde_json::from_str(&text).map_err(|e| Error::Config {
            path: p.display().to_string(),
            msg: e.to_string(),
        })
    }
}

/// The frame of each of a step's `batch * accum * world` slots, in the order
/// (micro-batch, rank, position): slot k of step s is the trainer's global sample
/// `s * per_step + k`, so one process (world 1) sees exactly what `litevla fine-tune` sees, and
/// B frames on each of 2 ranks are the 2B frames one rank would take.
pub(crate) fn schedule(seed: u64, total: u64, per_step: usize, n: usize) -> Vec<Vec<usize>> {
    (0..total as usize)
        .map(|s| {
            (0..per_step)
                .map(|k| crate::train::checkpoint::sample_index(seed, s * per_step + k, n))
                .collect()
        })
        .collect()
}

/// Writes the inputs folder for `world` processes; returns the step count.
pub(crate) fn write(
    setup: &Setup,
    train: &[Example],
    recipe: &Recipe,
    world: usize,
    dir: &Path,
) -> Result<u64> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let t = &recipe.train;
    let total = crate::train::trainer::total_steps(recipe, train.len(), world);
    let per_step = t.batch_size * t.grad_accum * world;
    let plan = schedule(recipe.seed, total, per_step, train.len());
    let flat: Vec<i64> = plan.iter().flatten().map(|&i| i as i64).collect();
    let lr: Vec<f64> = (0..total).map(|s| recipe.lr_at(s, total)).collect();
    let dev = Device::Cpu;
    let mut tensors = HashMap::new();
    tensors.insert(
        "schedule".to_string(),
        Tensor::from_vec(flat, (total as usize, per_step), &dev)?,
    );
    tensors.insert("lr".to_string(), Tensor::new(lr, &dev)?);
    crate::fsutil::save_safetensors_atomic(&tensors, &dir.join("plan.safetensors"))?;

    let mut frames = HashMap::new();
    for (i, ex) in train.iter().enumerate() {
        let ids: Vec<i64> = ex.ids.iter().map(|&x| x as i64).collect();
        frames.insert(format!("ids.{i}"), Tensor::new(ids, &dev)?);
        frames.insert(format!("pixels.{i}"), ex.features.clone());
    }
    crate::fsutil::save_safetensors_atomic(&frames, &dir.join("train.safetensors"))?;

    let file = PlanFile {
        format: PLAN_FORMAT,
        base_model: setup.lm.files.dir.display().to_string(),
        world,
        batch_size: t.batch_size,
        grad_accum: t.grad_accum,
        total_steps: total,
        seed: recipe.seed,
        log_every: t.log_every,
        checkpoint_every: t.checkpoint_every,
        optimizer: &recipe.optimizer,
        examples: train
            .iter()
            .map(|ex| ExampleMeta {
                n_prompt: ex.n_prompt,
                n_target: ex.n_target,
                slots: ex.slots,
            })
            .collect(),
    };
    let json = serde_json::to_string_pretty(&file).expect("plan serializes");
    crate::fsutil::write_atomic(&dir.join("plan.json"), json.as_bytes())?;
    setup.adapter.save(&dir.join("init-adapter"))?;
    crate::fsutil::write_atomic(&dir.join(SCRIPT_FILE), SCRIPT.as_bytes())?;
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slot_k_of_step_s_is_the_trainers_global_sample_s_per_step_plus_k() {
        // So any split of a step's slots into ranks covers the frames one process takes (the
        // ranks' slicing itself is the script's, checked by tests/torch_engine.rs).
        let one = schedule(3, 4, 8, 13);
        let two = schedule(3, 2, 16, 13);
        assert_eq!(one.concat(), two.concat());
        for (s, row) in one.iter().enumerate() {
            for (k, &i) in row.iter().enumerate() {
                assert_eq!(i, crate::train::checkpoint::sample_index(3, s * 8 + k, 13));
            }
        }
    }
}
