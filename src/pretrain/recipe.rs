//! Pretraining recipes (TOML, schema in docs/recipes.md "Pretraining the stand-in base").
//! Unknown keys are errors, as in fine-tuning recipes; `--set` works the same way.

use crate::sim::SimConfig;
use crate::train::recipe::{toml_with_sets, AdamWRecipe, ScheduleRecipe};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The embedded recipe the demo pretrains its base with.
pub const TINY: &str = include_str!("../../recipes/pretrain-tiny.toml");

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainRecipe {
    /// Base checkpoint (Idefics3, HF layout or Hub id): every weight is trained.
    pub base_model: String,
    /// Run folder: `model/` (the pretrained checkpoint, HF layout), checkpoints,
    /// metrics.jsonl, loss.svg/.png, report.html, summary.json.
    pub output: PathBuf,
    /// Master seed of the training scenes (scene k: `episode_seed(scene_seed, k)`); keep it
    /// apart from the fine-tuning and evaluation seeds.
    pub scene_seed: u64,
    /// Master seed of the held-out scenes the evaluation asks about.
    pub eval_seed: u64,
    /// Seeds which questions each scene is asked.
    pub seed: u64,
    /// The rooms the scenes are drawn from (any subset of `litevla data synth --world`'s
    /// keys; the rest keep their defaults).
    #[serde(default)]
    pub world: SimConfig,
    pub qa: QaRecipe,
    pub optimizer: AdamWRecipe,
    pub schedule: ScheduleRecipe,
    pub train: PretrainTrain,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QaRecipe {
    /// Questions asked about each frame (the vision tower runs once for all of them).
    pub questions_per_frame: usize,
    /// Held-out scenes in each evaluation.
    pub eval_scenes: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainTrain {
    /// Frames (scenes) per optimizer step.
    pub batch_size: usize,
    pub max_steps: u64,
    /// Evaluate every N steps (0: only at the end).
    pub eval_every: u64,
    /// Checkpoint every N steps (0: only at the end); older checkpoints are removed.
    pub checkpoint_every: u64,
    /// Log a metrics row every N steps.
    pub log_every: u64,
    /// The first N steps train the connector and text model only, the vision tower frozen
    /// (its forward pass without a backward: a fraction of a full step), so the text model
    /// first learns to read the image; then every weight trains. Default 0.
    #[serde(default)]
    pub frozen_tower_steps: u64,
    /// Distinct training scenes, each reused once per epoch in a seeded order (questions drawn
    /// anew each time); while the tower is frozen, each one's tower output is computed once and
    /// kept (256 KiB a scene on the tiny preset). 0: a fresh scene for every frame. Default 0.
    #[serde(default)]
    pub scene_pool: u64,
}

impl PretrainRecipe {
    /// Parses `text` after `--set key=value` overrides; errors name `origin` and the key.
    pub fn parse(text: &str, origin: &str, sets: &[String]) -> Result<Self> {
        let bad = |msg: String| Error::Config {
            path: origin.to_string(),
            msg,
        };
        let doc = toml_with_sets(text, origin, sets)?;
        let recipe: PretrainRecipe = doc.try_into().map_err(|e| bad(e.to_string()))?;
        recipe.validate().map_err(bad)?;
        Ok(recipe)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let t = &self.train;
        if t.batch_size == 0 || t.max_steps == 0 || t.log_every == 0 {
            return Err("train.batch_size, max_steps and log_every must be at least 1".into());
        }
        if self.qa.questions_per_frame == 0 || self.qa.eval_scenes == 0 {
            return Err("qa.questions_per_frame and qa.eval_scenes must be at least 1".into());
        }
        if self.scene_seed == self.eval_seed {
            return Err("scene_seed and eval_seed must differ (held-out scenes)".into());
        }
        // Frozen vars get zero gradients, which leave Adam's zero moments at zero, but AdamW's
        // decoupled decay would still shrink them.
        if t.frozen_tower_steps > 0 && self.optimizer.weight_decay != 0.0 {
            return Err(
                "train.frozen_tower_steps needs optimizer.weight_decay = 0 (the decay \
                        would move the frozen tower)"
                    .into(),
            );
        }
        let drawn = t.max_steps.saturating_mul(t.batch_size as u64);
        if t.scene_pool > drawn {
            return Err(format!(
                "train.scene_pool ({}) exceeds the frames the run draws (max_steps x batch_size = {drawn})",
                t.scene_pool
            ));
        }
        self.optimizer.check()?;
        self.schedule.check()?;
        self.world.validate().map_err(|e| format!("[world]: {e}"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_recipe_parses_and_unknown_keys_are_rejected() {
        let r = PretrainRecipe::parse(TINY, "pretrain-tiny.toml", &[]).unwrap();
        assert_ne!(r.scene_seed, r.eval_seed);
        let r = PretrainRecipe::parse(TINY, "t", &["train.max_steps=3".into()]).unwrap();
        assert_eq!(r.train.max_steps, 3);
        for bad in [
            "train.max_stepz=3",
            "world.room.max_objectz=2",
            "qa.colour=1",
        ] {
            let e = PretrainRecipe::parse(TINY, "t.toml", &[bad.into()])
                .unwrap_err()
                .to_string();
            let key = bad.rsplit('.').next().unwrap().split('=').next().unwrap();
            assert!(e.contains("t.toml") && e.contains(key), "{bad}: {e}");
        }
        let e = PretrainRecipe::parse(TINY, "t", &["world.room.max_objects=9".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("[world]"), "{e}");
        let frozen = ["train.frozen_tower_steps=5".to_string()];
        PretrainRecipe::parse(TINY, "t", &frozen).unwrap();
        let decayed = [frozen[0].clone(), "optimizer.weight_decay=0.01".into()];
        let e = PretrainRecipe::parse(TINY, "t", &decayed)
            .unwrap_err()
            .to_string();
        let pool = ["train.max_steps=3".into(), "train.scene_pool=100".into()];
        let p = PretrainRecipe::parse(TINY, "t", &pool)
            .unwrap_err()
            .to_string();
        assert!(p.contains("scene_pool") && p.contains("= 48"), "{p}");
        assert!(
            e.contains("frozen_tower_steps") && e.contains("weight_decay"),
            "{e}"
        );
    }
}
