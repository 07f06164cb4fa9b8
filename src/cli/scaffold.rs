//! `litevla scaffold`: write a random-init SmolVLM checkpoint in HF layout.

use crate::model::scaffold::{
    parameter_count, write_scaffold_with, InitScheme, Preset, WeightDtype,
};
use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct ScaffoldArgs {
    /// Architecture to scaffold.
    #[arg(long, value_enum)]
    pub preset: Preset,
    /// Output directory; must be absent or empty unless --force.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the weights (same seed, same bytes).
    #[arg(long)]
    pub seed: u64,
    /// Storage dtype of the weights.
    #[arg(long, value_enum, default_value_t = WeightDtype::F32)]
    pub dtype: WeightDtype,
    /// How weights are drawn: `hf` (N(0, initializer_range), transformers' own) or `fan-in`
    /// (variance-preserving; the demo's base, see docs/recipes.md).
    #[arg(long, value_enum, default_value_t = InitScheme::Hf)]
    pub init: InitScheme,
    /// Replace a non-empty output directory.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: ScaffoldArgs) -> anyhow::Result<ExitCode> {
    let start = Instant::now();
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template("{msg:>20} [{bar:40}] {percent:>3}% {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    write_scaffold_with(
        args.preset,
        &args.out,
        args.seed,
        args.dtype,
        args.init,
        &bar,
        args.force,
    )
    .with_context(|| {
        format!(
            "scaffolding {} into {}",
            args.preset.name(),
            args.out.display()
        )
    })?;
    bar.finish_and_clear();
    println!(
        "wrote {} ({} parameters, {:?}, seed {}, {} init) to {} in {:.1}s",
        args.preset.name(),
        parameter_count(&args.preset.config()),
        args.dtype,
        args.seed,
        args.init.name(),
        args.out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}
