//! `litevla sim ...`: look at the synthetic world and measure the expert.

use crate::sim::{
    episode_seed, run_episode, sample_episode, summarize, write_trajectory_svg, ConstantPolicy,
    ExpertDemo, ExpertPolicy, Latency, SimConfig,
};
use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use indicatif::ProgressStyle;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

/// `litevla sim --policy P ...` evaluates policies in closed loop; the subcommands look at
/// the world and its expert.
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SimArgs {
    #[command(subcommand)]
    command: Option<SimCommand>,
    #[command(flatten)]
    eval: EvalArgs,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A policy to evaluate: checkpoint folder, hub id or `.gguf` (mmproj beside it);
    /// repeatable for a side-by-side table. The expert is always the upper-bound row.
    #[arg(long)]
    policy: Vec<String>,
    /// Episodes per policy and latency (the same seeded worlds for all).
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    /// Injected decision latencies to sweep, in ms.
    #[arg(long, value_delimiter = ',', default_value = "0,150,500,1000")]
    latency_ms: Vec<u64>,
    /// Also run each policy at its own measured wall time per decision.
    #[arg(long)]
    measured: bool,
    /// World config (TOML); default: the one a dataset recorded (--data), else the default
    /// world.
    #[arg(long, conflicts_with = "data")]
    world: Option<PathBuf>,
    /// Evaluate in the world this synthesized dataset was made in (its world.toml).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Also run the constant baseline: the median command of --data's train split, every
    /// step (the fine-tune's constant baseline, in closed loop). Needs --data.
    #[arg(long, requires = "data")]
    constant_baseline: bool,
    /// Master seed of the episodes. The default differs from `data synth`'s, so the worlds
    /// are not the training demonstrations.
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Report folder: sim.json, sim.md, sim.html, success_vs_latency.svg/.png.
    #[arg(long, default_value = "reports/sim")]
    out: PathBuf,
    #[command(flatten)]
    engine: super::policy_args::EngineArgs,
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Render one camera frame of a seeded episode (PNG), and optionally the expert's path.
    Render(RenderArgs),
    /// Run the privileged expert in closed loop on seeded episodes and print its summary.
    Expert(ExpertArgs),
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image side in pixels.
    #[arg(long, default_value_t = 256)]
    size: u32,
    /// Which step of the expert's demonstration to show (0 = the start).
    #[arg(long, default_value_t = 0)]
    step: usize,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Also write the expert's top-down trajectory here (SVG).
    #[arg(long)]
    plot: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct ExpertArgs {
    /// Master seed; episode i uses episode_seed(seed, i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 40)]
    episodes: u64,
    /// Injected decision latency in milliseconds.
    #[arg(long, default_value_t = 0)]
    latency_ms: u64,
    /// Write one trajectory SVG per episode into this folder.
    #[arg(long)]
    plot_dir: Option<PathBuf>,
    /// Write the summary as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn run(a: SimArgs) -> anyhow::Result<ExitCode> {
    match a.command {
        Some(SimCommand::Render(a)) => render(a),
        Some(SimCommand::Expert(a)) => expert(a),
        None => eval(a.eval),
    }
}

fn eval(a: EvalArgs) -> anyhow::Result<ExitCode> {
    use crate::sim::eval::Sweep;
    let dataset = a
        .data
        .as_deref()
        .map(crate::data::Dataset::open)
        .transpose()?;
    let cfg = match (&a.world, &a.data, &dataset) {
        (Some(w), _, _) => SimConfig::load(w)?,
        (None, Some(d), Some(ds)) => SimConfig::of_dataset(d, ds.manifest().camera.width)?,
        _ => SimConfig::default(),
    };
    let constant = match (&dataset, a.constant_baseline) {
        (Some(ds), true) => Some(ConstantPolicy::train_median(ds)?),
        _ => None,
    };
    let mut latencies: Vec<Option<u64>> = a.latency_ms.iter().map(|&ms| Some(ms)).collect();
    if a.measured {
        latencies.push(None);
    }
    if latencies.is_empty() {
        bail!("nothing to run: give --latency-ms or --measured");
    }
    let mut policies = Vec::new();
    for p in &a.policy {
        let spec = crate::runtime::PolicySpec {
            model: p.clone(),
            engine: a.engine.options(),
            ..Default::default()
        };
        let policy =
            crate::runtime::open_policy(&spec).with_context(|| format!("loading policy {p}"))?;
        policies.push((p.clone(), policy));
    }
    let sweep = Sweep {
        cfg: &cfg,
        seed: a.seed,
        episodes: a.episodes,
        latencies,
    };
    let rows_per_latency = policies.len() as u64 + 1 + constant.is_some() as u64;
    let runs = rows_per_latency * sweep.latencies.len() as u64 * a.episodes;
    let bar = crate::progress::bar(runs, "sim", "episodes").with_style(
        ProgressStyle::with_template("{msg} {bar:40} {pos}/{len} episodes {elapsed} (eta {eta})")
            .expect("static template"),
    );
    let mut rows = Vec::new();
    sweep.run("expert", &mut ExpertPolicy::new(&cfg), &bar, &mut rows)?;
    if let Some((name, mut policy)) = constant {
        sweep.run(&name, &mut policy, &bar, &mut rows)?;
    }
    for (name, policy) in policies.iter_mut() {
        sweep.run(name, policy.as_mut(), &bar, &mut rows)?;
    }
    bar.finish_and_clear();
    let md = sweep.write(&a.out, &rows)?;
    print!("{md}");
    println!("report: {}", a.out.display());
    Ok(ExitCode::SUCCESS)
}

fn render(a: RenderArgs) -> anyhow::Result<ExitCode> {
    let cfg = SimConfig {
        image_size: a.size,
        ..SimConfig::default()
    };
    let spec = sample_episode(a.seed, &cfg)?;
    let demo = ExpertDemo::new(spec, &cfg)?;
    if a.step >= demo.len() {
        bail!(
            "--step {} is past the demonstration's last step {}",
            a.step,
            demo.len() - 1
        );
    }
    let step = demo.steps(&cfg).nth(a.step).context("step exists")?;
    let mut png = Vec::new();
    step.frame
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .context("encode PNG")?;
    crate::fsutil::write_atomic(&a.out, &png)?;
    if let Some(plot) = &a.plot {
        write_trajectory_svg(plot, &demo.spec, &cfg, &demo.result)?;
    }
    println!(
        "seed {}: \"{}\", step {}/{}, action v={:.3} m/s omega={:.3} rad/s -> {}",
        a.seed,
        step.instruction,
        step.index,
        demo.len() - 1,
        step.action.linear_x,
        step.action.angular_z,
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn expert(a: ExpertArgs) -> anyhow::Result<ExitCode> {
    let cfg = SimConfig::default();
    if let Some(dir) = &a.plot_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
    }
    let latency = Latency::Fixed(Duration::from_millis(a.latency_ms));
    let bar = crate::progress::bar(a.episodes, "sim expert", "episodes").with_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes {elapsed}")
            .expect("static template"),
    );
    let mut results = Vec::new();
    for i in 0..a.episodes {
        let spec = sample_episode(episode_seed(a.seed, i), &cfg)?;
        let result = run_episode(&spec, &cfg, &mut ExpertPolicy::new(&cfg), latency)?;
        if let Some(dir) = &a.plot_dir {
            write_trajectory_svg(
                &dir.join(format!("episode_{i:04}.svg")),
                &spec,
                &cfg,
                &result,
            )?;
        }
        results.push(result);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let s = summarize(&results);
    println!(
        "expert, {} ms latency: {}/{} succeeded ({:.1} %), mean time to goal {}, \
         {} episode(s) with collisions ({} in all)",
        a.latency_ms,
        s.successes,
        s.episodes,
        100.0 * s.success_rate,
        s.mean_time_to_goal_s
            .map_or("n/a".into(), |t| format!("{t:.2} s")),
        s.episodes_with_collision,
        s.collisions
    );
    if let Some(path) = &a.json {
        crate::fsutil::write_atomic(path, serde_json::to_string_pretty(&s)?.as_bytes())?;
    }
    Ok(ExitCode::SUCCESS)
}
