//! `litevla pretrain`: run a pretraining recipe.

use anyhow::Context;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct PretrainArgs {
    /// The embedded default is recipes/pretrain-tiny.toml.
    #[command(flatten)]
    pub recipe: super::recipe_args::RecipeArgs,
    #[command(flatten)]
    pub device: crate::model::DeviceArg,
}

pub fn run(args: PretrainArgs) -> anyhow::Result<ExitCode> {
    let device = args.device.device.open()?;
    let a = &args.recipe;
    let (text, origin) = a.text(
        crate::pretrain::recipe::TINY,
        "embedded pretrain-tiny recipe",
    )?;
    let recipe = crate::pretrain::PretrainRecipe::parse(&text, &origin, &a.sets)?;
    let s = crate::pretrain::pretrain(&recipe, a.resume, true, &device)
        .with_context(|| format!("pretraining with {origin}"))?;
    let e = &s.eval;
    println!(
        "{}: {} steps of {} frames, final loss {:.4}, {} parameters trained, {:.3} s/step on {}",
        s.model.display(),
        s.steps,
        s.frames_per_step,
        s.final_loss,
        s.parameters,
        s.step_seconds,
        crate::model::device::label(&device)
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
