//! litevla: fine-tune SmolVLM on image-to-action demonstrations, export to GGUF, validate
//! action drift, and run the policy on a robot.

pub mod action;
pub mod artifact;
pub mod calibrate;
pub mod cli;
pub mod data;
pub mod demo;
pub mod error;
pub mod export;
pub mod fsutil;
pub mod import;
pub mod llama_backend;
pub mod model;
pub mod policy;
pub mod pretrain;
pub mod progress;
pub mod release;
pub mod report;
pub mod ros;
pub mod runtime;
pub mod sim;
pub mod stats;
pub mod subprocess;
pub mod thresholds;
pub mod torch;
pub mod train;
pub mod validate;

pub use error::{Error, Result};
