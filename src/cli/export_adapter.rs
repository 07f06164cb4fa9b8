//! `litevla export-adapter`: a PEFT LoRA adapter -> llama.cpp's adapter GGUF, for `--lora`.

use crate::export::adapter::{export_adapter, AdapterExport};
use crate::export::gguf::StoreType;
use anyhow::Context;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum AdapterType {
    F32,
    F16,
}

#[derive(Debug, clap::Args)]
pub struct ExportAdapterArgs {
    /// PEFT adapter folder (a fine-tune's `adapter/`, or any PEFT LoRA of SmolVLM's text model).
    #[arg(long)]
    pub adapter: PathBuf,
    /// The text GGUF it will run on (for an adapter trained with `--quantized-base`, that file).
    #[arg(long)]
    pub base: PathBuf,
    /// Output adapter GGUF.
    #[arg(long)]
    pub out: PathBuf,
    /// Type of the LoRA factors (convert_lora_to_gguf.py's --outtype).
    #[arg(long, value_enum, default_value = "f32")]
    pub outtype: AdapterType,
    /// `general.name` (default: the fine-tune's run folder name, or the adapter folder's).
    #[arg(long)]
    pub name: Option<String>,
    /// Action contract to embed (default: the fine-tune's contract.json beside the adapter).
    #[arg(long, conflicts_with = "no_contract")]
    pub contract: Option<PathBuf>,
    /// Write no contract (an adapter made outside litevla; the base's contract then applies).
    #[arg(long)]
    pub no_contract: bool,
}

pub fn run(a: ExportAdapterArgs) -> anyhow::Result<ExitCode> {
    let contract =
        crate::model::lora::contract_path(&a.adapter, a.contract.as_deref(), a.no_contract)?
            .map(|p| crate::action::ActionContract::load(&p))
            .transpose()?;
    let name = match &a.name {
        Some(n) => n.clone(),
        None => default_name(&a.adapter),
    };
    let opts = AdapterExport {
        adapter: a.adapter.clone(),
        base: a.base.clone(),
        out: a.out.clone(),
        store: match a.outtype {
            AdapterType::F32 => StoreType::F32,
            AdapterType::F16 => StoreType::F16,
        },
        name,
        contract,
    };
    let r = export_adapter(&opts)
        .with_context(|| format!("exporting adapter {}", a.adapter.display()))?;
    println!(
        "wrote {} ({} bytes, sha256 {}): {} adapted weights, r {}, alpha {}",
        r.out.path, r.out.bytes, r.out.sha256, r.modules, r.rank, r.alpha
    );
    match &r.bound_to {
        Some(b) => println!(
            "bound to {} (sha256 {}) and {} (sha256 {}): the runtime refuses any other base",
            b.text.path, b.text.sha256, b.mmproj.path, b.mmproj.sha256
        ),
        None => println!(
            "not bound to a base file (trained over a full-precision checkpoint): it applies to \
             any export of that checkpoint"
        ),
    }
    Ok(ExitCode::SUCCESS)
}

/// A fine-tune writes `RUN/adapter/`: the run's name says more than "adapter".
fn default_name(adapter: &std::path::Path) -> String {
    let abs = std::path::absolute(adapter).unwrap_or_else(|_| adapter.to_path_buf());
    let named = |p: &std::path::Path| p.file_name().map(|n| n.to_string_lossy().into_owned());
    match named(&abs) {
        Some(n) if n == "adapter" => abs.parent().and_then(named).unwrap_or(n),
        Some(n) => n,
        None => "adapter".into(),
    }
}
