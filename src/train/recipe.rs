//! Fine-tuning recipes (TOML, schema in docs/recipes.md). Unknown keys are errors.

use crate::action::CodecRequest;
use crate::model::lora::{self, TargetModules};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The embedded default: the tiny scaffold on synthesized demonstrations (the demo).
pub const DEMO: &str = include_str!("../../recipes/demo.toml");

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    /// Base checkpoint: a local HF-layout folder or a Hub repo id.
    pub base_model: String,
    /// Dataset folder (docs/dataset.md); must pass `litevla data check`.
    pub dataset: PathBuf,
    /// Run folder: adapters, checkpoints, metrics.jsonl, loss.svg/.png, report.html.
    pub output: PathBuf,
    pub seed: u64,
    #[serde(default)]
    pub codec: CodecRequest,
    pub lora: LoraRecipe,
    pub optimizer: AdamWRecipe,
    pub schedule: ScheduleRecipe,
    pub train: TrainRecipe,
    /// Drift-gate thresholds for exports of this model (`litevla validate --thresholds`
    /// reads them from the recipe); default: the gate's defaults.
    #[serde(default)]
    pub validate: Option<crate::thresholds::Thresholds>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraRecipe {
    pub r: usize,
    pub alpha: f64,
    pub dropout: f32,
    /// Regexes over HF module names, or the shorthands `text`, `connector`, `vision`.
    pub targets: Vec<String>,
}

impl LoraRecipe {
    pub fn target_modules(&self) -> Result<TargetModules> {
        if self.targets.is_empty() {
            return Err(Error::Invalid("lora.targets is empty".into()));
        }
        let pats: Vec<&str> = self
            .targets
            .iter()
            .map(|t| match t.as_str() {
                "text" => lora::TEXT_TARGETS,
                "connector" => lora::CONNECTOR_TARGETS,
                "vision" => lora::VISION_TARGETS,
                other => other,
            })
            .collect();
        Ok(TargetModules::any_of(&pats))
    }

    /// The adapter this recipe attaches to `base_model` (PEFT's plain LoRA scaling).
    pub fn config(&self, base_model: &str) -> Result<lora::LoraConfig> {
        Ok(lora::LoraConfig {
            r: self.r,
            alpha: self.alpha,
            dropout: self.dropout,
            targets: self.target_modules()?,
            base_model: base_model.to_string(),
            use_rslora: false,
        })
    }

    /// Whether any target lies in the connector (then only the tower's outputs are cached).
    pub fn adapts_connector(&self) -> bool {
        self.targets
            .iter()
            .any(|t| t == "connector" || t.contains("connector"))
    }

    /// Whether any target lies in the vision tower (then its outputs cannot be cached).
    pub fn adapts_vision(&self) -> bool {
        self.targets
            .iter()
            .any(|t| t == "vision" || t.contains("vision_model"))
    }
}

/// AdamW with decoupled weight decay (PyTorch's `torch.optim.AdamW`), every value explicit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamWRecipe {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Global gradient-norm clip; 0 disables it.
    pub max_grad_norm: f64,
}

/// Linear warmup from 0 to `optimizer.lr`, then cosine decay to `min_lr_ratio * lr`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleRecipe {
    pub warmup_steps: u64,
    pub min_lr_ratio: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainRecipe {
    /// Frames per micro-batch.
    pub batch_size: usize,
    /// Micro-batches summed into one optimizer step.
    pub grad_accum: usize,
    /// Optimizer steps; training stops at `max_steps` or after `max_epochs`, whichever is first.
    pub max_steps: u64,
    pub max_epochs: u64,
    /// Validate every N steps (0: only at the end).
    pub eval_every: u64,
    /// Checkpoint every N steps (0: only at the end).
    pub checkpoint_every: u64,
    /// Log a metrics row every N steps.
    pub log_every: u64,
    /// Cap on validation frames per evaluation (0: all).
    pub max_eval_frames: usize,
}

impl Recipe {
    /// Parses `text` after applying `--set key=value` overrides (dotted keys; the value is
    /// read as a TOML value, or taken as a string when it is not one).
    pub fn parse(text: &str, origin: &str, sets: &[String]) -> Result<Self> {
        let bad = |msg: String| Error::Config {
            path: origin.to_string(),
            msg,
        };
        let doc = toml_with_sets(text, origin, sets)?;
        let recipe: Recipe = doc.try_into().map_err(|e| bad(e.to_string()))?;
        recipe.validate().map_err(bad)?;
        Ok(recipe)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let t = &self.train;
        if t.batch_size == 0 || t.grad_accum == 0 || t.log_every == 0 {
            return Err("train.batch_size, grad_accum and log_every must be at least 1".into());
        }
        if t.max_steps == 0 && t.max_epochs == 0 {
            return Err("set train.max_steps or train.max_epochs".into());
        }
        self.optimizer.check()?;
        self.schedule.check()
    }

    /// Learning rate at optimizer step `step` (0-based) of `total`.
    pub fn lr_at(&self, step: u64, total: u64) -> f64 {
        self.schedule.lr_at(self.optimizer.lr, step, total)
    }
}

impl AdamWRecipe {
    pub(crate) fn check(&self) -> std::result::Result<(), String> {
        if !(self.lr > 0.0 && (0.0..1.0).contains(&self.beta1) && (0.0..1.0).contains(&self.beta2))
        {
            return Err("optimizer: lr > 0 and betas in [0, 1) required".into());
        }
        Ok(())
    }
}

impl ScheduleRecipe {
    pub(crate) fn check(&self) -> std::result::Result<(), String> {
        if !(0.0..=1.0).contains(&self.min_lr_ratio) {
            return Err("schedule.min_lr_ratio must be in [0, 1]".into());
        }
        Ok(())
    }

    /// Learning rate at optimizer step `step` (0-based) of `total`, peaking at `lr`.
    pub fn lr_at(&self, lr: f64, step: u64, total: u64) -> f64 {
        let w = self.warmup_steps;
        if step < w {
            return lr * (step + 1) as f64 / w as f64;
        }
        let span = total.saturating_sub(w).max(1) as f64;
        let progress = ((step - w) as f64 / span).min(1.0);
        let min = lr * self.min_lr_ratio;
        min + (lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

/// A recipe's TOML table after `--set key=value` overrides (dotted keys; the value is read
/// as a TOML value, or taken as a string when it is not one). Shared by every recipe kind.
pub(crate) fn toml_with_sets(text: &str, origin: &str, sets: &[String]) -> Result<toml::Table> {
    let bad = |msg: String| Error::Config {
        path: origin.to_string(),
        msg,
    };
    let mut doc: toml::Table = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
    for set in sets {
        let (key, value) = set
            .split_once('=')
            .ok_or_else(|| bad(format!("--set {set:?}: expected key=value")))?;
        let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        let mut parts: Vec<&str> = key.trim().split('.').collect();
        let last = parts.pop().expect("split yields one part");
        let mut table = &mut doc;
        for p in parts {
            table = table
                .entry(p)
                .or_insert_with(|| toml::Value::Table(Default::default()))
                .as_table_mut()
                .ok_or_else(|| bad(format!("--set {key}: {p} is not a table")))?;
        }
        table.insert(last.to_string(), value);
    }
    Ok(doc)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_recipes_parse() {
        let demo = Recipe::parse(DEMO, "demo.toml", &[]).unwrap();
        assert_eq!(demo.lora.r, 8);
        let shipped = |name: &str| {
            let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("recipes")
                .join(name);
            Recipe::parse(&std::fs::read_to_string(p).unwrap(), name, &[]).unwrap()
        };
        let paper = shipped("smolvlm-256m-lora.toml");
        assert_eq!(paper.base_model, "HuggingFaceTB/SmolVLM-256M-Instruct");
        assert_eq!((paper.lora.r, paper.lora.alpha), (8, 8.0));
        // The real-text run keeps the paper's adapter on the text projections.
        let real = shipped("smolvlm-256m-real-text.toml");
        assert_eq!((real.lora.r, real.lora.alpha), (8, 8.0));
        assert!(!real.lora.adapts_vision() && !real.lora.adapts_connector());
        // The steering route keeps the paper's r and alpha, with the turn rate first.
        let steer = shipped("demo-steer.toml");
        assert_eq!((steer.lora.r, steer.lora.alpha), (8, 8.0));
        assert_eq!(steer.codec.order, ["angular_z", "linear_x"]);
    }

    #[test]
    fn set_overrides_and_unknown_keys_are_rejected() {
        let r = Recipe::parse(
            DEMO,
            "demo",
            &[
                "train.max_steps=7".into(),
                "dataset=/tmp/x y".into(),
                "optimizer.lr=0.5".into(),
            ],
        )
        .unwrap();
        assert_eq!(r.train.max_steps, 7);
        assert_eq!(r.dataset, PathBuf::from("/tmp/x y"));
        assert_eq!(r.optimizer.lr, 0.5);
        let err = Recipe::parse(DEMO, "demo", &["train.max_stepz=7".into()]).unwrap_err();
        assert!(err.to_string().contains("max_stepz"), "{err}");
    }

    #[test]
    fn schedule_warms_up_then_decays_by_cosine() {
        let mut r = Recipe::parse(DEMO, "demo", &[]).unwrap();
        r.optimizer.lr = 1.0;
        r.schedule.warmup_steps = 4;
        r.schedule.min_lr_ratio = 0.0;
        assert_eq!(r.lr_at(0, 104), 0.25);
        assert_eq!(r.lr_at(3, 104), 1.0);
        assert!((r.lr_at(54, 104) - 0.5).abs() < 1e-12);
        assert!(r.lr_at(104, 104).abs() < 1e-12);
    }
}
