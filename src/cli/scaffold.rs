//! `litevla scaffold`: write a random-init SmolVLM checkpoint in HF layout, optionally with
//! pretrained text weights from a GGUF (`--text-from`).

use crate::import::scaffold_with_text;
use crate::model::scaffold::{
    parameter_count, write_scaffold_spec, InitScheme, Preset, ScaffoldSpec, WeightDtype,
};
use anyhow::Context;
use indicatif::ProgressStyle;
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
    /// Take the text model (and tokenizer) from this llama-architecture GGUF, e.g.
    /// SmolLM2-135M-Instruct (scripts/fetch-smollm2.sh) for `smolvlm-256m`; vision and
    /// connector stay scaffolded. See docs/model.md.
    #[arg(long, value_name = "FILE.gguf")]
    pub text_from: Option<PathBuf>,
    /// Replace a non-empty output directory.
    #[arg(long)]
    pub force: bool,
}

pub fn run(args: ScaffoldArgs) -> anyhow::Result<ExitCode> {
    let start = Instant::now();
    let bar = crate::progress::bar(0, "scaffold", "parameters").with_style(
        ProgressStyle::with_template("{msg:>20} [{bar:40}] {percent:>3}% {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let spec = ScaffoldSpec {
        preset: args.preset,
        seed: args.seed,
        dtype: args.dtype,
        init: args.init,
        text: None,
        progress: &bar,
    };
    let context = || {
        format!(
            "scaffolding {} into {}",
            args.preset.name(),
            args.out.display()
        )
    };
    let imported = match &args.text_from {
        Some(gguf) => Some(
            scaffold_with_text(&spec, gguf, &args.out, args.force)
                .with_context(|| format!("{} with text from {}", context(), gguf.display()))?,
        ),
        None => {
            write_scaffold_spec(&spec, &args.out, args.force).with_context(context)?;
            None
        }
    };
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
    if let (Some(s), Some(gguf)) = (imported, &args.text_from) {
        let types: Vec<String> = s.types.iter().map(|(t, n)| format!("{t} x{n}")).collect();
        println!(
            "text model from {}: {} tensors ({}) dequantized to F32, tokenizer of {} tokens and \
             {} merges{}",
            gguf.display(),
            s.tensors,
            types.join(", "),
            s.tokens,
            s.merges,
            if s.tied {
                "; lm_head from the tied embeddings"
            } else {
                ""
            }
        );
    }
    Ok(ExitCode::SUCCESS)
}
