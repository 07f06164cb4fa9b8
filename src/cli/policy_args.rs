//! The flags every command that runs a policy shares: which policy, and how its engine runs.

use crate::runtime::{EngineOptions, PolicySpec, ReleaseGate, RuntimeLora};
use std::path::PathBuf;

/// One policy to load through [`crate::runtime::open_policy`].
#[derive(Debug, Clone, clap::Args)]
pub struct PolicyArgs {
    /// Text `.gguf` (llama.cpp engine; mmproj beside it) or a checkpoint folder / Hub id
    /// (candle reference, with its action_contract.json).
    #[arg(long)]
    pub model: String,
    /// mmproj GGUF (default: the one `litevla export` wrote beside the text file).
    #[arg(long)]
    pub mmproj: Option<PathBuf>,
    /// PEFT adapter folder on a candle base checkpoint.
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// Action contract the policy must use (default: the model's own).
    #[arg(long)]
    pub contract: Option<PathBuf>,
    #[command(flatten)]
    pub engine: EngineArgs,
    #[command(flatten)]
    pub release: ReleaseArgs,
}

/// Which release record a GGUF pair must be covered by before it loads (see docs/runtime.md).
#[derive(Debug, Clone, clap::Args)]
pub struct ReleaseArgs {
    /// Refuse to start unless this release.json is a PASS for the exact files loaded.
    #[arg(long = "release", value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Refuse a GGUF without a PASS release record beside it (NAME-<quant>.release.json,
    /// else release.json).
    #[arg(long)]
    pub require_release: bool,
    /// Check the record's signature (FILE.sig) with this ed25519 public key (PEM).
    #[arg(long)]
    pub public_key: Option<PathBuf>,
}

impl PolicyArgs {
    pub fn spec(&self) -> PolicySpec {
        PolicySpec {
            model: self.model.clone(),
            mmproj: self.mmproj.clone(),
            adapter: self.adapter.clone(),
            contract: self.contract.clone(),
            engine: self.engine.options(),
            release: ReleaseGate {
                record: self.release.record.clone(),
                require: self.release.require_release,
                public_key: self.release.public_key.clone(),
            },
        }
    }
}

/// How the engine runs (llama.cpp; candle reads `threads`, `n_ctx`, `max_new_tokens` and
/// `device`).
#[derive(Debug, Clone, clap::Args)]
pub struct EngineArgs {
    /// CPU threads (llama.cpp, mtmd and candle); default: all cores.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Text layers on the GPU for CUDA builds (-1: all).
    #[arg(long, default_value_t = -1, allow_hyphen_values = true)]
    pub n_gpu_layers: i32,
    /// Keep the mmproj on the CPU.
    #[arg(long)]
    pub mmproj_cpu: bool,
    #[arg(long, default_value_t = 512)]
    pub n_ctx: u32,
    /// Default: the codec's answer length (at most 12).
    #[arg(long)]
    pub max_new_tokens: Option<usize>,
    /// Disable llama.cpp weight repacking (default: only when ggml was built with AMX).
    #[arg(long)]
    pub no_repack: bool,
    /// Encode both image chunks even when they are the same pixels (stock llama.cpp's work).
    #[arg(long)]
    pub no_tile_reuse: bool,
    /// A LoRA adapter GGUF (`litevla export-adapter`) llama.cpp applies over the text GGUF's
    /// weights at runtime; refused unless it was made for that base.
    #[arg(long, value_name = "ADAPTER.gguf")]
    pub lora: Option<PathBuf>,
    /// The adapter's scale (1: as trained).
    #[arg(long, default_value_t = 1.0, requires = "lora")]
    pub lora_scale: f32,
    // Where a checkpoint policy (the candle engine) runs.
    #[command(flatten)]
    pub device: crate::model::DeviceArg,
}

impl EngineArgs {
    pub fn options(&self) -> EngineOptions {
        if let Some(t) = self.threads {
            // candle's kernels size their rayon pool from this; set before any pool exists.
            std::env::set_var("RAYON_NUM_THREADS", t.to_string());
        }
        EngineOptions {
            n_ctx: self.n_ctx,
            max_new_tokens: self.max_new_tokens,
            threads: self.threads,
            n_gpu_layers: self.n_gpu_layers,
            mmproj_gpu: !self.mmproj_cpu,
            no_repack: self.no_repack.then_some(true),
            reuse_tile_embedding: !self.no_tile_reuse,
            lora: self.lora.clone().map(|path| RuntimeLora {
                path,
                scale: self.lora_scale,
            }),
            device: self.device.device,
            ..EngineOptions::default()
        }
    }
}
