//! The constant baseline in closed loop: one command every step, whatever the camera shows.
//! With the train split's median command (`litevla sim --constant-baseline`) it is the
//! closed-loop twin of the fine-tune's constant baseline: the floor a learned policy must
//! clear before its success says anything about seeing.

use super::runner::{Observation, SimPolicy};
use crate::action::Action;
use crate::policy::{Decision, Timings};
use crate::Result;

#[derive(Debug, Clone, Copy)]
pub struct ConstantPolicy {
    action: Action,
}

impl ConstantPolicy {
    pub fn new(action: Action) -> Self {
        ConstantPolicy { action }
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
