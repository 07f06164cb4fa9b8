//! LoRA fine-tuning (`litevla fine-tune`): supervised image -> action tokens, loss on the
//! action tokens and the end token only (the paper's eq. 1).

pub mod bench;
pub(crate) mod checkpoint;
pub mod optim;
pub mod recipe;
pub mod trainer;

pub use recipe::Recipe;
pub use trainer::{fine_tune, Evaluation, RunSummary};
