//! `litevla fidelity`: text fidelity of quantized GGUFs against a reference GGUF.

use crate::validate::fidelity::{measure, read_prompts};
use anyhow::Context;
use indicatif::ProgressStyle;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct FidelityArgs {
    /// The reference text GGUF (e.g. the F32 export).
    #[arg(long)]
    pub reference: PathBuf,
    /// A text GGUF of the same model to compare (repeatable).
    #[arg(long, required = true)]
    pub candidate: Vec<PathBuf>,
    /// Prompt set: one prompt per line (`#` comments, `\n` escapes); e.g.
    /// tests/fixtures/fidelity/prompts.txt.
    #[arg(long)]
    pub prompts: PathBuf,
    /// Write the figures as JSON here too.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// CPU threads for llama.cpp (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

pub fn run(args: FidelityArgs) -> anyhow::Result<ExitCode> {
    let prompts = read_prompts(&args.prompts)?;
    let threads = args
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let bar = crate::progress::bar(0, "fidelity", "prompts").with_style(
        ProgressStyle::with_template("prompts [{bar:40}] {pos}/{len} {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let candidates: Vec<&std::path::Path> = args.candidate.iter().map(PathBuf::as_path).collect();
    let report = crate::llama_backend::with_llama_log_errors_only(|| {
        measure(&args.reference, &candidates, &prompts, threads, &bar)
    })
    .with_context(|| format!("fidelity against {}", args.reference.display()))?;
    bar.finish_and_clear();
    print!("{}", report.markdown());
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report)? + "\n";
        crate::fsutil::write_atomic(path, text.as_bytes())?;
    }
    Ok(ExitCode::SUCCESS)
}
