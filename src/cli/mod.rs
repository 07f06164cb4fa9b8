//! Command-line interface: each subcommand is a thin call into a library stage.

mod data;
mod fine_tune;
mod sim;

use clap::{Parser, Subcommand};

mod infer;

use std::process::ExitCode;

mod scaffold;

mod export;

mod validate;

mod bench;

#[derive(Debug, Parser)]
#[command(
    name = "litevla",
    version,
    about = "SmolVLM vision-language-action toolchain: fine-tune, export, validate, deploy"
)]
pub struct Cli {
    /// More log output (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run one frame + instruction through the candle model; print tokens, optionally dump tensors.
    Infer(infer::InferArgs),
    /// Closed-loop evaluation of policies in the synthetic world (success against latency);
    /// `render` and `expert` look at the world itself.
    Sim(sim::SimArgs),
    /// Write a random-init SmolVLM checkpoint in HF layout (weights, tokenizer, configs).
    Scaffold(scaffold::ScaffoldArgs),
    /// Datasets: check, stats, import.
    Data(data::DataArgs),
    /// LoRA fine-tuning from a recipe (action-token NLL, frozen vision, resumable).
    FineTune(fine_tune::FineTuneArgs),
    /// Write the GGUF text model + mmproj (+ manifest) that stock llama.cpp runs.
    Export(export::ExportArgs),
    /// End-to-end latency of a policy (GGUF pair or checkpoint), with peers; see docs/runtime.md.
    Bench(bench::BenchArgs),
    /// The action-drift gate: reference vs candidate on held-out frames (exit 0 pass, 1 fail,
    /// 2 could not run).
    Validate(validate::ValidateArgs),
}

pub fn init_tracing(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Infer(a) => infer::run(a).map(|()| ExitCode::SUCCESS),
        Command::Sim(cmd) => sim::run(cmd),
        Command::Scaffold(args) => scaffold::run(args),
        Command::Data(a) => data::run(a),
        Command::FineTune(a) => fine_tune::run(a),
        Command::Export(a) => export::run(a),
        Command::Validate(a) => validate::run(a),
        Command::Bench(a) => bench::run(a),
    }
}
