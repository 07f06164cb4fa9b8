//! `litevla demo`: the whole toolchain on the embedded default, in one command.

use crate::demo::{markdown, run_demo, DemoOptions};
use clap::Args;
use indicatif::MultiProgress;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Where every artifact goes (checkpoints, data, export, reports, demo.json, demo.md).
    #[arg(long, default_value = "demo")]
    pub out: PathBuf,
    /// The CI size: fewer episodes, steps, frames and runs (a few minutes on 2 cores).
    #[arg(long)]
    pub quick: bool,
    /// Rerun every stage, even those whose inputs did not change.
    #[arg(long)]
    pub force: bool,
    /// Pretrain the scaffold for N full-parameter steps (recipes/pretrain-tiny.toml) before
    /// the fine-tune; 0 (the default) fine-tunes the scaffold itself.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub pretrain_steps: u64,
    /// Fine-tune this base (checkpoint folder or Hub id) instead of scaffolding one: a
    /// `litevla pretrain` output's model folder (its scenes join the seed check), or
    /// HuggingFaceTB/SmolVLM-256M-Instruct.
    #[arg(long, value_name = "MODEL", conflicts_with = "pretrain_steps")]
    pub base: Option<String>,
    /// Fine-tuning recipe in place of the embedded recipes/demo.toml; the demo sets its
    /// paths and step counts (e.g. recipes/demo-steer.toml, docs/demo.md).
    #[arg(long, value_name = "FILE")]
    pub recipe: Option<PathBuf>,
    /// LoRA steps of the fine-tune [default: 200, or 80 with --quick].
    #[arg(long, value_name = "N")]
    pub train_steps: Option<u64>,
    /// World (demonstrations and closed loop) in place of the embedded recipes/demo-world.toml.
    #[arg(long, value_name = "FILE")]
    pub world: Option<PathBuf>,
}

pub fn run(a: DemoArgs) -> anyhow::Result<ExitCode> {
    let sized = DemoOptions::new(a.out.clone(), a.quick, a.force);
    let opts = DemoOptions {
        train_steps: a.train_steps.unwrap_or(sized.train_steps),
        pretrain_steps: a.pretrain_steps,
        base: a.base,
        recipe: a.recipe,
        world: a.world,
        ..sized
    };
    let m = run_demo(&opts, &MultiProgress::new())?;
    print!("{}", markdown(&m));
    println!("run manifest: {}", a.out.join("demo.json").display());
    Ok(if m.verdict == Some(true) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
