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
}

pub fn run(a: DemoArgs) -> anyhow::Result<ExitCode> {
    let opts = DemoOptions::new(a.out.clone(), a.quick, a.force);
    let m = run_demo(&opts, &MultiProgress::new())?;
    print!("{}", markdown(&m));
    println!("run manifest: {}", a.out.join("demo.json").display());
    Ok(if m.verdict == Some(true) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
