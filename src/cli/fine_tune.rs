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
    /// `candle` trains here; `torch` runs the same recipe on PyTorch DDP (docs/torch.md).
    #[arg(long, value_enum, default_value_t = Engine::Candle)]
    pub engine: Engine,
    // Where candle trains; with the torch engine, where litevla evaluates its adapter.
    #[command(flatten)]
    pub device: crate::model::DeviceArg,
    #[command(flatten)]
    pub torch: TorchArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Engine {
    Candle,
    Torch,
}

/// The torch engine's launch (refused with `--engine candle`).
#[derive(Debug, clap::Args)]
pub struct TorchArgs {
    /// Processes per node (one per GPU; on CPUs, each takes its share of the cores).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub nproc: u64,
    /// Nodes; give the rendezvous (e.g. `--rdzv_endpoint=HOST:PORT`) after `--`.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub nnodes: u64,
    #[arg(long, value_enum, default_value_t = crate::torch::Launcher::Torchrun)]
    pub launcher: crate::torch::Launcher,
    /// Python with python/requirements.txt installed [default: $LITEVLA_PYTHON, else python3].
    #[arg(long)]
    pub python: Option<std::path::PathBuf>,
    /// torch threads per process (0: torch's default; torchrun sets 1 with several processes).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Prepare the inputs and print the launch line for a cluster scheduler instead of running.
    #[arg(long, conflicts_with = "finish")]
    pub print_command: bool,
    /// After a printed launch ran: evaluate its adapter and write the run's page.
    #[arg(long)]
    pub finish: bool,
    /// Passed to the launcher before the script (after `--`), e.g. `--node_rank=1`.
    #[arg(last = true, value_name = "LAUNCHER ARGS")]
    pub launcher_args: Vec<String>,
}

impl TorchArgs {
    /// The first flag given that only the torch engine reads.
    fn first_given(&self) -> Option<&'static str> {
        [
            (self.nproc != 1, "--nproc"),
            (self.nnodes != 1, "--nnodes"),
            (
                self.launcher != crate::torch::Launcher::Torchrun,
                "--launcher",
            ),
            (self.python.is_some(), "--python"),
            (self.threads != 0, "--threads"),
            (self.print_command, "--print-command"),
            (self.finish, "--finish"),
            (!self.launcher_args.is_empty(), "-- LAUNCHER ARGS"),
        ]
        .into_iter()
        .find_map(|(given, flag)| given.then_some(flag))
    }
}

pub fn run(args: FineTuneArgs) -> anyhow::Result<ExitCode> {
    if args.engine == Engine::Candle {
        if let Some(flag) = args.torch.first_given() {
            return Err(crate::Error::Usage {
                flag: flag.into(),
                msg: "is an option of the torch engine: add --engine torch".into(),
            }
            .into());
        }
    }
    let device = args.device.device.open()?;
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
    let s = match args.engine {
        Engine::Candle => crate::train::fine_tune(&recipe, a.resume, true, &device)
            .with_context(|| format!("fine-tuning with {origin}"))?,
        Engine::Torch => match torch(&recipe, a.resume, &device, &args.torch)
            .with_context(|| format!("fine-tuning with {origin} on PyTorch"))?
        {
            Some(s) => s,
            None => return Ok(ExitCode::SUCCESS),
        },
    };
    println!(
        "{}: {} steps, final loss {:.4}, {} LoRA parameters, {:.3} s/step on {}",
        s.output.display(),
        s.steps,
        s.final_loss,
        s.lora_params,
        s.step_seconds,
        crate::model::device::label(&device)
    );
    if args.engine == Engine::Torch {
        println!(
            "frozen vision features: {} frames in {:.1} s on each rank, computed once",
            s.feature_frames, s.feature_seconds
        );
        print_eval(&s.eval);
        return Ok(ExitCode::SUCCESS);
    }
    let per_frame = s.feature_seconds / s.feature_frames.max(1) as f64;
    let uncached = s.step_seconds + per_frame * s.frames_per_step as f64;
    println!(
        "frozen vision features: {} frames in {:.1} s, computed once; recomputing them would make a step {:.3} s ({:.1}x slower)",
        s.feature_frames, s.feature_seconds, uncached, uncached / s.step_seconds
    );
    print_eval(&s.eval);
    Ok(ExitCode::SUCCESS)
}

fn print_eval(e: &crate::train::Evaluation) {
    println!(
        "validation ({} frames): token accuracy {:.3} (constant baseline {:.3}); MAE linear_x {:.4} m/s (baseline {:.4}), angular_z {:.4} rad/s (baseline {:.4}); {} refusals",
        e.frames, e.token_accuracy, e.baseline_token_accuracy, e.mae[0], e.baseline_mae[0], e.mae[1], e.baseline_mae[1], e.refusals
    );
}

/// The torch engine's run, or `None` when it only printed the launch line.
fn torch(
    recipe: &crate::train::Recipe,
    resume: bool,
    device: &candle_core::Device,
    t: &TorchArgs,
) -> anyhow::Result<Option<crate::train::RunSummary>> {
    use crate::torch::{Stage, TorchRun};
    let python = t.python.clone().unwrap_or_else(|| {
        std::env::var_os("LITEVLA_PYTHON")
            .map(Into::into)
            .unwrap_or_else(|| "python3".into())
    });
    let opts = crate::torch::TorchOptions {
        python,
        launcher: t.launcher,
        nproc: t.nproc as usize,
        nnodes: t.nnodes as usize,
        launcher_args: t.launcher_args.clone(),
        threads: t.threads,
    };
    let stage = if t.print_command {
        Stage::Print
    } else if t.finish {
        Stage::Finish
    } else {
        Stage::All
    };
    Ok(
        match crate::torch::fine_tune(recipe, resume, true, device, &opts, stage)? {
            TorchRun::Printed { line } => {
                println!("{line}");
                eprintln!(
                "prepared {}; run the line above on every node (the run folder must be shared), \
                 then `litevla fine-tune --engine torch --finish` with this recipe",
                recipe.output.join(crate::torch::inputs::INPUTS_DIR).display()
            );
                None
            }
            TorchRun::Trained { run, summary } => {
                println!(
                    "torch {} on {} processes: the adapter is litevla's layout in {}",
                    summary.torch,
                    summary.world,
                    run.output.join("adapter").display()
                );
                Some(*run)
            }
        },
    )
}
