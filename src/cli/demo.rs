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
}

pub fn run(a: DemoArgs) -> anyhow::Result<ExitCode> {
    let opts = DemoOptions {
        pretrain_steps: a.pretrain_steps,
        ..DemoOptions::new(a.out.clone(), a.quick, a.force)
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
