//! Command-line interface: each subcommand is a thin call into a library stage.

mod bench;
mod bench_train;
mod calibrate;
mod data;
mod demo;
mod export;
mod export_adapter;
mod fidelity;
mod fine_tune;
mod infer;
mod merge;
mod policy_args;
mod pretrain;
mod recipe_args;
mod release;
mod run;
mod scaffold;
mod sim;
mod validate;
mod verify;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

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
    /// No progress: neither the terminal's bars nor, off a terminal, the plain lines every
    /// LITEVLA_PROGRESS_INTERVAL_SECS seconds (10 by default).
    #[arg(short, long, global = true)]
    pub quiet: bool,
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
    /// The whole path on the embedded default: scaffold, synthesize, fine-tune, merge,
    /// export, validate, simulate, bench; one table at the end.
    Demo(demo::DemoArgs),
    /// Write a random-init SmolVLM checkpoint in HF layout (weights, tokenizer, configs).
    Scaffold(scaffold::ScaffoldArgs),
    /// Datasets: check, stats, import.
    Data(data::DataArgs),
    /// Full-parameter pretraining of a scaffolded base on questions about synthetic scenes
    /// (not the action task), resumable.
    Pretrain(pretrain::PretrainArgs),
    /// LoRA fine-tuning from a recipe (action-token NLL, frozen vision, resumable).
    FineTune(fine_tune::FineTuneArgs),
    /// Fold a LoRA adapter into its base: an HF-layout checkpoint with merged FP32 weights.
    Merge(merge::MergeArgs),
    /// Write the GGUF text model + mmproj (+ manifest) that stock llama.cpp runs.
    Export(export::ExportArgs),
    /// Write a PEFT LoRA adapter as llama.cpp's adapter GGUF, applied at runtime with --lora
    /// over the base text GGUF (quantized or not), as convert_lora_to_gguf.py writes it.
    ExportAdapter(export_adapter::ExportAdapterArgs),
    Calibrate(calibrate::CalibrateArgs),
    /// End-to-end latency of a policy (GGUF pair or checkpoint), with peers; see docs/runtime.md.
    Bench(bench::BenchArgs),
    /// The action-drift gate: reference vs candidate on held-out frames (exit 0 pass, 1 fail,
    /// 2 could not run).
    Validate(validate::ValidateArgs),
    /// Text fidelity of quantized GGUFs against a reference GGUF: top-1 agreement and mean KL
    /// divergence (llama.cpp's --kl-divergence) over every position of a prompt set.
    Fidelity(fidelity::FidelityArgs),
    /// Check a release record: exit 0 only for a PASS whose hashes match the files (and,
    /// with --public-key, whose signature is valid).
    Verify(verify::VerifyArgs),
    /// Release signing keys.
    Release(release::ReleaseArgs),
    /// Median fine-tune step time and peak RSS (one frame, paper's LoRA) vs PyTorch + PEFT.
    BenchTrain(bench_train::BenchTrainArgs),
    /// The ROS 2 node: camera in, cmd_vel out at a steady heartbeat, zero on every fault.
    Run(Box<run::RunArgs>),
}

/// The exit codes every command keeps, as `validate` documents them: a command that judges
/// (validate, verify, data check, demo) exits [`exit::FAIL`] for a verdict of "no", and any
/// error, from a bad flag or config to an unreadable or refused file, exits
/// [`exit::COULD_NOT_RUN`] (clap's usage errors exit 2 too), so a pipeline never reads a typo
/// as "the model drifts".
pub mod exit {
    /// A judged FAIL: the gate's verdict, a dataset with problems, a release that does not
    /// cover the files.
    pub const FAIL: u8 = 1;
    /// Could not run or judge.
    pub const COULD_NOT_RUN: u8 = 2;
}

pub fn init_tracing(verbose: u8) {
    // RustDDS (the ROS 2 node's DDS) warns on every send to a peer it reaches only over
    // loopback; one level quieter than the rest keeps the node's log readable.
    let default = match verbose {
        0 => "warn,rustdds=error",
        1 => "info,rustdds=warn",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    // Colour only on a terminal: a log file or CI output would carry the escape codes.
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    crate::progress::set_output(crate::progress::choose(cli.quiet));
    match cli.command {
        Command::Infer(a) => infer::run(a).map(|()| ExitCode::SUCCESS),
        Command::Sim(cmd) => sim::run(cmd),
        Command::Scaffold(args) => scaffold::run(args),
        Command::Demo(a) => demo::run(a),
        Command::Data(a) => data::run(a),
        Command::Pretrain(a) => pretrain::run(a),
        Command::FineTune(a) => fine_tune::run(a),
        Command::Merge(a) => merge::run(a),
        Command::Export(a) => export::run(a),
        Command::ExportAdapter(a) => export_adapter::run(a),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Validate(a) => validate::run(a),
        Command::Verify(a) => verify::run(a),
        Command::Release(a) => release::run(a),
        Command::Bench(a) => bench::run(a),
        Command::BenchTrain(a) => bench_train::run(a),
        Command::Fidelity(a) => fidelity::run(a),
        Command::Run(a) => run::run(*a),
    }
}
