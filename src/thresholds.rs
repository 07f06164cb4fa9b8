//! The drift gate's pass/fail limits: `validate` judges by them, and a recipe's `[validate]`
//! table carries them beside the training settings (so the trainer reads them without the
//! gate's runtime).

use crate::action::Action;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Pass/fail limits on the drift between reference and candidate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Thresholds {
    /// Largest fraction of frames whose action tokens may differ from the reference's.
    pub max_disagreement: f64,
    /// Largest p99 absolute difference per dimension in physical units, by action name
    /// (dimensions a file leaves out keep their defaults).
    pub max_abs_error: std::collections::BTreeMap<String, f64>,
    /// Largest fraction of frames the candidate may refuse beyond the reference's refusals.
    pub max_extra_refusals: f64,
}

impl Default for Thresholds {
    /// 5 % of frames may differ; p99 errors within 0.05 m/s and 0.15 rad/s (5 % of the
    /// default robot's velocity spans); no more than 1 % extra refusals.
    fn default() -> Self {
        Thresholds {
            max_disagreement: 0.05,
            max_abs_error: [("linear_x".into(), 0.05), ("angular_z".into(), 0.15)]
                .into_iter()
                .collect(),
            max_extra_refusals: 0.01,
        }
    }
}

impl Thresholds {
    /// A thresholds file, or a recipe whose `[validate]` table holds them.
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_text(path)?;
        let origin = path.display().to_string();
        let doc: toml::Table = toml::from_str(&text).map_err(|e| Error::Config {
            path: origin.clone(),
            msg: e.to_string(),
        })?;
        match doc.get("validate") {
            // A recipe: its [validate] table holds the thresholds.
            Some(toml::Value::Table(v)) if doc.contains_key("base_model") => Self::from_toml(
                &toml::to_string(v).map_err(|e| Error::Config {
                    path: origin.clone(),
                    msg: format!("[validate]: {e}"),
                })?,
                &format!("{origin} [validate]"),
            ),
            Some(v) if doc.contains_key("base_model") => Err(Error::Config {
                path: origin,
                msg: format!(
                    "`validate` must be a table of thresholds, not {}",
                    v.type_str()
                ),
            }),
            _ => Self::from_toml(&text, &origin),
        }
    }

    fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let bad = |msg: String| Error::Config {
            path: origin.to_string(),
            msg,
        };
        let mut t: Thresholds = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        // A file that lists some dimensions keeps the defaults of the others.
        for (k, v) in Thresholds::default().max_abs_error {
            t.max_abs_error.entry(k).or_insert(v);
        }
        t.validate().map_err(bad)?;
        Ok(t)
    }

    /// Sets one `--max-abs-error DIM=VALUE`.
    pub fn set_abs_error(&mut self, spec: &str) -> Result<()> {
        let bad = |msg: String| Error::Usage {
            flag: "--max-abs-error".into(),
            msg: format!("{spec:?}: {msg}"),
        };
        let (dim, v) = spec
            .split_once('=')
            .ok_or_else(|| bad("expected DIM=VALUE".into()))?;
        let v: f64 = v
            .trim()
            .parse()
            .map_err(|_| bad("expected DIM=VALUE".into()))?;
        self.max_abs_error.insert(dim.trim().to_string(), v);
        self.validate().map_err(bad)
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        for (name, v) in &self.max_abs_error {
            if !Action::NAMES.contains(&name.as_str()) {
                return Err(format!(
                    "max_abs_error names {name:?}, not one of {:?}",
                    Action::NAMES
                ));
            }
            if !(v.is_finite() && *v >= 0.0) {
                return Err(format!("max_abs_error.{name} = {v} must be >= 0"));
            }
        }
        for (what, v) in [
            ("max_disagreement", self.max_disagreement),
            ("max_extra_refusals", self.max_extra_refusals),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{what} = {v} must be a fraction in [0, 1]"));
            }
        }
        Ok(())
    }
}
