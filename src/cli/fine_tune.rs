//! `litevla fine-tune`: run a training recipe.

use anyhow::Context;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct FineTuneArgs {
    /// The embedded default is the demo recipe (recipes/demo.toml).
    #[command(flatten)]
    pub recipe: super::recipe_args::RecipeArgs,
    /// Train over the weights that ship: the text GGUF `litevla export` made from the recipe's
    /// base (e.g. its Q4_K_M file), dequantized, with the vision tower as its mmproj holds it.
    /// The adapter applies to that file only (`litevla export-adapter`, then `--lora`).
    #[arg(long, value_name = "FILE.gguf")]
    pub quantized_base: Option<std::path::PathBuf>,
    /// The mmproj of that pair (default: the one export wrote beside it).
    #[arg(long, requires = "quantized_base")]
    pub quantized_mmproj: Option<std::path::PathBuf>,
}

pub fn run(args: FineTuneArgs) -> anyhow::Result<ExitCode> {
    let a = &args.recipe;
    let (text, origin) = a.text(crate::train::recipe::DEMO, "embedded demo recipe")?;
    let mut recipe = crate::train::Recipe::parse(&text, &origin, &a.sets)?;
    if let Some(gguf) = &args.quantized_base {
        let pair = crate::runtime::PolicySpec {
            model: gguf.display().to_string(),
            mmproj: args.quantized_mmproj.clone(),
            ..Default::default()
        };
        let mmproj = pair.mmproj_path()?;
        let dir = recipe.output.join("quantized-base");
        let bar = crate::progress::bar(0, "quantized base", "tensors");
        let b = crate::import::dequantized::dequantized_base(
            &recipe.base_model,
            gguf,
            &mmproj,
            &dir,
            &bar,
        )
        .with_context(|| format!("reading the quantized base {}", gguf.display()))?;
        bar.finish_and_clear();
        println!(
            "training over {} + {} (text types {:?}), dequantized into {}",
            b.text.path,
            b.mmproj.path,
            b.text_types,
            dir.display()
        );
        recipe.base_model = dir.display().to_string();
    }
    let s = crate::train::fine_tune(&recipe, a.resume, true)
        .with_context(|| format!("fine-tuning with {origin}"))?;
    let e = &s.eval;
    println!(
        "{}: {} steps, final loss {:.4}, {} LoRA parameters, {:.3} s/step",
        s.output.display(),
        s.steps,
        s.final_loss,
        s.lora_params,
        s.step_seconds
    );
    let per_frame = s.feature_seconds / s.feature_frames.max(1) as f64;
    let uncached = s.step_seconds + per_frame * s.frames_per_step as f64;
    println!(
        "frozen vision features: {} frames in {:.1} s, computed once; recomputing them would make a step {:.3} s ({:.1}x slower)",
        s.feature_frames, s.feature_seconds, uncached, uncached / s.step_seconds
    );
    println!(
        "validation ({} frames): token accuracy {:.3} (constant baseline {:.3}); MAE linear_x {:.4} m/s (baseline {:.4}), angular_z {:.4} rad/s (baseline {:.4}); {} refusals",
        e.frames, e.token_accuracy, e.baseline_token_accuracy, e.mae[0], e.baseline_mae[0], e.mae[1], e.baseline_mae[1], e.refusals
    );
    Ok(ExitCode::SUCCESS)
}
