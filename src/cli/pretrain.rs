//! `litevla pretrain`: run a pretraining recipe.

use anyhow::Context;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct PretrainArgs {
    /// Recipe TOML (docs/recipes.md); without it, the embedded recipes/pretrain-tiny.toml.
    #[arg(long)]
    pub recipe: Option<PathBuf>,
    /// Override a recipe key, e.g. `--set train.max_steps=20` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Continue from the newest checkpoint in the recipe's output folder.
    #[arg(long)]
    pub resume: bool,
}

pub fn run(a: PretrainArgs) -> anyhow::Result<ExitCode> {
    let (text, origin) = match &a.recipe {
        Some(p) => (
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            p.display().to_string(),
        ),
        None => (
            crate::pretrain::recipe::TINY.to_string(),
            "embedded pretrain-tiny recipe".into(),
        ),
    };
    let recipe = crate::pretrain::PretrainRecipe::parse(&text, &origin, &a.sets)?;
    let s = crate::pretrain::pretrain(&recipe, a.resume, true)
        .with_context(|| format!("pretraining with {origin}"))?;
    let e = &s.eval;
    println!(
        "{}: {} steps of {} frames, final loss {:.4}, {} parameters trained, {:.3} s/step",
        s.model.display(),
        s.steps,
        s.frames_per_step,
        s.final_loss,
        s.parameters,
        s.step_seconds
    );
    let exact: Vec<String> = e
        .exact
        .iter()
        .map(|(k, v)| format!("{k} {:.2}", v))
        .collect();
    println!(
        "held-out ({} scenes, {} questions): loss {:.4}, token accuracy {:.3}; exact answers: {}; bearing MAE {:.1} deg (constant \"ahead\" {:.1}, {} unreadable)",
        e.scenes,
        e.questions,
        e.loss,
        e.token_accuracy,
        exact.join(", "),
        e.bearing_mae_deg,
        e.bearing_baseline_mae_deg,
        e.bearing_unreadable
    );
    Ok(ExitCode::SUCCESS)
}
