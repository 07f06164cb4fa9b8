//! `litevla merge`: fold a LoRA adapter into its base checkpoint.

use crate::model::merge::{merge, MergeOptions};
use anyhow::Context;
use indicatif::ProgressStyle;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// Base checkpoint the adapter was trained on (folder or Hub repo id).
    #[arg(long)]
    pub base: String,
    /// PEFT adapter folder (adapter_config.json + adapter_model.safetensors).
    #[arg(long)]
    pub adapter: PathBuf,
    /// Output checkpoint folder; must be absent or empty unless --force.
    #[arg(long)]
    pub out: PathBuf,
    /// Action contract to store as action_contract.json (default: contract.json in the
    /// adapter folder or its parent, as fine-tune writes it).
    #[arg(long, conflicts_with = "no_contract")]
    pub contract: Option<PathBuf>,
    /// Merge without an action contract (e.g. an adapter made outside litevla).
    #[arg(long)]
    pub no_contract: bool,
    /// Replace a non-empty output folder.
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: MergeArgs) -> anyhow::Result<ExitCode> {
    let start = Instant::now();
    let bar = crate::progress::bar(0, "merge", "modules").with_style(
        ProgressStyle::with_template("{msg:>25} [{bar:40}] {pos}/{len} modules {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let opts = MergeOptions {
        base: a.base.clone(),
        adapter: a.adapter.clone(),
        out: a.out.clone(),
        contract: a.contract,
        no_contract: a.no_contract,
        force: a.force,
    };
    let r = merge(&opts, &bar)
        .with_context(|| format!("merging adapter {} into {}", a.adapter.display(), a.base))?;
    bar.finish_and_clear();
    println!(
        "merged {} modules (scale {}) into {} tensors; wrote {} in {:.1}s",
        r.merged.len(),
        r.scale,
        r.tensors,
        a.out.display(),
        start.elapsed().as_secs_f64()
    );
    match &r.contract {
        Some(p) => println!("action contract from {}", p.display()),
        None => println!("no action contract (--no-contract)"),
    }
    Ok(ExitCode::SUCCESS)
}
