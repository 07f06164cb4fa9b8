//! `litevla demo`: the whole toolchain on the embedded default, in one command: by default the
//! steering route on the committed pretrained base, `--scaffold` the unpretrained learning proof.

use crate::demo::{markdown, run_demo, DemoOptions};
use clap::Args;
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
    /// The learning proof instead of the steering route: scaffold a random-init tiny base and
    /// fine-tune it with the embedded recipes/demo.toml in the clean world (it learns when to
    /// drive and stop, not how to steer; docs/recipes.md).
    #[arg(long, conflicts_with = "base")]
    pub scaffold: bool,
    /// The scaffold route, pretraining the scaffold for N full-parameter steps
    /// (recipes/pretrain-tiny.toml) before the fine-tune; 0 fine-tunes the scaffold itself.
    #[arg(long, default_value_t = 0, value_name = "N", conflicts_with = "base")]
    pub pretrain_steps: u64,
    /// Fine-tune this base (checkpoint folder or Hub id) instead of the committed pretrained
    /// stand-in base (checkpoints/tiny-pretrained/model): a `litevla pretrain` output's model
    /// folder (its scenes join the seed check), or HuggingFaceTB/SmolVLM-256M-Instruct; the
    /// recipe and world are then the embedded ones unless given.
    #[arg(long, value_name = "MODEL")]
    pub base: Option<String>,
    /// Fine-tuning recipe; the demo sets its paths and step counts [default: the steering
    /// route's recipes/demo-steer.toml; with --scaffold or --base, the embedded recipes/demo.toml].
    #[arg(long, value_name = "FILE")]
    pub recipe: Option<PathBuf>,
    /// LoRA steps of the fine-tune [default: 600 on the committed base; with --scaffold or
    /// --base 200, or 80 with --quick].
    #[arg(long, value_name = "N")]
    pub train_steps: Option<u64>,
    /// World (demonstrations and closed loop) [default: recipes/demo-steer-world.toml on the
    /// committed base; with --scaffold or --base, the embedded recipes/demo-world.toml].
    #[arg(long, value_name = "FILE")]
    pub world: Option<PathBuf>,
    /// DAgger rounds after the first fine-tune: the merged policy drives --dagger-runs new
    /// worlds, the expert labels every state it reached, and the fine-tune runs again on the
    /// demonstrations plus those runs [default: 1 on the committed base without --quick, else 0].
    #[arg(long, value_name = "N")]
    pub dagger_rounds: Option<u64>,
    /// Policy runs per DAgger round.
    #[arg(long, value_name = "N", default_value_t = STEER_DAGGER_RUNS)]
    pub dagger_runs: u64,
}

/// The steering route's defaults, files of the clone the binary was built from: the committed
/// base (its provenance is checked by tests/pretrained_base.rs) and the route's recipe and world.
const REPO: &str = env!("CARGO_MANIFEST_DIR");
const STEER_BASE: &str = "checkpoints/tiny-pretrained/model";
const STEER_RECIPE: &str = "recipes/demo-steer.toml";
const STEER_WORLD: &str = "recipes/demo-steer-world.toml";
/// LoRA steps of the steering route at both sizes (docs/demo.md, "The steering route").
const STEER_TRAIN_STEPS: u64 = 600;
/// The steering route's DAgger round at full size (docs/demo.md, "DAgger").
const STEER_DAGGER_ROUNDS: u64 = 1;
const STEER_DAGGER_RUNS: u64 = 20;

pub fn run(a: DemoArgs) -> anyhow::Result<ExitCode> {
    let sized = DemoOptions::new(a.out.clone(), a.quick, a.force);
    let steer = !a.scaffold && a.base.is_none() && a.pretrain_steps == 0;
    let repo = std::path::Path::new(REPO);
    let (base, recipe, world, train_steps) = if steer {
        let base = repo.join(STEER_BASE);
        anyhow::ensure!(
            base.join("model.safetensors").is_file(),
            "{}: the committed pretrained base is missing (a binary built outside its clone?); \
             pass --base MODEL, or --scaffold for the unpretrained learning proof",
            base.display()
        );
        (
            Some(base.display().to_string()),
            Some(a.recipe.unwrap_or_else(|| repo.join(STEER_RECIPE))),
            Some(a.world.unwrap_or_else(|| repo.join(STEER_WORLD))),
            a.train_steps.unwrap_or(STEER_TRAIN_STEPS),
        )
    } else {
        (
            a.base,
            a.recipe,
            a.world,
            a.train_steps.unwrap_or(sized.train_steps),
        )
    };
    let steer_rounds = if steer && !a.quick {
        STEER_DAGGER_ROUNDS
    } else {
        0
    };
    let opts = DemoOptions {
        train_steps,
        dagger_rounds: a.dagger_rounds.unwrap_or(steer_rounds),
        dagger_runs: a.dagger_runs,
        pretrain_steps: a.pretrain_steps,
        base,
        recipe,
        world,
        ..sized
    };
    let m = run_demo(&opts, &crate::progress::multi())?;
    print!("{}", markdown(&m));
    println!("run manifest: {}", a.out.join("demo.json").display());
    Ok(if m.verdict == Some(true) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(super::exit::FAIL)
    })
}
