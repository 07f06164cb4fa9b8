//! Pretraining the stand-in base (`litevla pretrain`): full-parameter FP32 training of a
//! scaffolded SmolVLM on vision-language questions about synthetic scenes, answered from the
//! world's privileged state (`sim::qa`). The action task is never shown: the fine-tune's
//! LoRA then maps what the base learned to see onto action tokens, as it does for the real
//! pretrained SmolVLM.

pub mod recipe;
pub mod trainer;

pub use recipe::PretrainRecipe;
pub use trainer::{pretrain, PretrainSummary, QaEvaluation, RunRecord, MODEL_DIR};
