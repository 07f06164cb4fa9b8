//! The constant baseline in closed loop: one command every step, whatever the camera shows.
//! With the train split's median command (`litevla sim --constant-baseline`) it is the
//! closed-loop twin of the fine-tune's constant baseline: the floor a learned policy must
//! clear before its success says anything about seeing.

use super::runner::{Observation, SimPolicy};
use crate::action::Action;
use crate::data::{Dataset, Split};
use crate::policy::{Decision, Timings};
use crate::{Error, Result};

#[derive(Debug, Clone, Copy)]
pub struct ConstantPolicy {
    action: Action,
}

impl ConstantPolicy {
    pub fn new(action: Action) -> Self {
        ConstantPolicy { action }
    }

    /// The median command of `ds`'s train split, and the row name that states it.
    pub fn train_median(ds: &Dataset) -> Result<(String, Self)> {
        let actions = ds
            .rows(Split::Train)?
            .map(|r| r.map(|r| r.record.action))
            .collect::<Result<Vec<_>>>()?;
        if actions.is_empty() {
            return Err(Error::Dataset {
                location: ds.root().display().to_string(),
                msg: "the train split has no frames".into(),
            });
        }
        let [v, w] = crate::data::stats::median_action(&actions);
        let name = format!("constant ({v:.2} m/s, {w:.2} rad/s)");
        Ok((name, ConstantPolicy::new(Action::from_array([v, w]))))
    }
}

impl SimPolicy for ConstantPolicy {
    fn needs_frame(&self) -> bool {
        false
    }

    fn decide(&mut self, _obs: &Observation<'_>) -> Result<Decision> {
        Ok(Decision {
            action: self.action,
            tokens: Vec::new(),
            refused: None,
            timings: Timings::default(),
        })
    }
}
