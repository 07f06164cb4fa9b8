//! `litevla data ...`: dataset commands.

use crate::action::Interval;
use crate::data::lerobot::{import_lerobot, ImportOptions};
use crate::data::{check, ActionStats, Dataset, ImageFormat, Split, WriterOptions, STATS_FILE};
use anyhow::Context;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, Args)]
pub struct DataArgs {
    #[command(subcommand)]
    pub command: DataCommand,
}

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Validate a dataset: every problem with file and line; exit 1 if there is any.
    Check { dir: PathBuf },
    /// Action statistics (min/max/mean/std/q01/q99) -> DIR/stats.json and DIR/stats_<dimension>.svg/.png.
    Stats {
        dir: PathBuf,
        /// Split to compute on (the codec's ranges should come from train).
        #[arg(long, value_enum, default_value_t = Split::Train)]
        split: Split,
    },
    /// Import a LeRobot v2.1 / v3.0 dataset folder.
    ImportLerobot(ImportArgs),
    /// Write expert demonstrations from the synthetic world (frames, actions, splits, stats).
    Synth(SynthArgs),
}

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output dataset folder (written atomically: it appears only when complete).
    #[arg(long)]
    out: PathBuf,
    /// Successful episodes to write.
    #[arg(long, default_value_t = 100)]
    episodes: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera frame side in pixels: the model's tile size (512 for SmolVLM-256M, 256 for
    /// tiny). Default: the world config's, else 256.
    #[arg(long)]
    size: Option<u32>,
    /// World config (TOML, any subset of the sim's fields; see docs/dataset.md). Its
    /// `image_size` is replaced by --size when both are given.
    #[arg(long)]
    world: Option<PathBuf>,
    /// Fraction of episodes held out as the validation split.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f32,
    /// Replace an existing dataset at --out.
    #[arg(long)]
    overwrite: bool,
    /// DAgger: this policy (checkpoint folder, Hub id or `.gguf` with its mmproj beside it)
    /// drives --episodes new worlds (--seed) at zero latency and the expert labels every
    /// state it reaches. --out gets --from's episodes, its split kept, then these runs in
    /// train.
    #[arg(long, value_name = "POLICY", requires = "from", conflicts_with_all = ["size", "val_fraction"])]
    dagger: Option<String>,
    /// The dataset the --dagger runs join; its world.toml is the runs' world unless --world.
    #[arg(long, value_name = "DATA", requires = "dagger")]
    from: Option<PathBuf>,
    /// End a --dagger run that has not reached its goal after this many simulated seconds
    /// [default: the world's max_episode_s].
    #[arg(long, value_name = "S", requires = "dagger")]
    max_run_s: Option<f32>,
    #[command(flatten)]
    engine: super::policy_args::EngineArgs,
}

#[derive(Debug, Args)]
pub struct ImportArgs {
    /// LeRobot dataset folder (with meta/info.json).
    pub src: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Numeric feature holding the velocity command, e.g. `action`.
    #[arg(long)]
    pub action_key: String,
    #[arg(long, default_value_t = 0)]
    pub linear_index: usize,
    #[arg(long, default_value_t = 1)]
    pub angular_index: usize,
    /// Camera feature (image or video); default: the first in info.json.
    #[arg(long)]
    pub image_key: Option<String>,
    /// One instruction for all frames instead of each episode's task.
    #[arg(long)]
    pub instruction: Option<String>,
    /// Symmetric velocity limits for the manifest [m/s, rad/s]; default: the largest |value|.
    #[arg(long, requires = "max_angular")]
    pub max_linear: Option<f32>,
    #[arg(long, requires = "max_linear")]
    pub max_angular: Option<f32>,
    /// Store frames as JPEG of this quality instead of PNG.
    #[arg(long)]
    pub jpeg_quality: Option<u8>,
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Replace OUT if it exists.
    #[arg(long)]
    pub overwrite: bool,
}

/// A bar of `len` `unit`s (a spinner without `len`) that says `what`.
fn bar(len: Option<u64>, what: &str, unit: &str) -> ProgressBar {
    let pb = crate::progress::bar(len.unwrap_or(0), what, unit);
    let template = match len {
        Some(_) => "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} ({per_sec}, eta {eta})",
        None => {
            pb.unset_length();
            "{msg} [{elapsed_precise}] {spinner} {pos} ({per_sec})"
        }
    };
    pb.set_style(ProgressStyle::with_template(template).expect("valid template"));
    pb.set_message(what.to_string());
    pb
}

fn synth(a: SynthArgs) -> anyhow::Result<ExitCode> {
    use crate::sim::synth::{synthesize, SynthOptions};
    if let (Some(policy), Some(from)) = (&a.dagger, &a.from) {
        return dagger(&a, policy, from);
    }
    let mut sim = match &a.world {
        Some(p) => crate::sim::SimConfig::load(p)?,
        None => crate::sim::SimConfig::default(),
    };
    if let Some(size) = a.size {
        sim.image_size = size;
    }
    let opts = SynthOptions {
        episodes: a.episodes,
        seed: a.seed,
        sim,
        writer: WriterOptions {
            split_seed: a.seed,
            val_fraction: a.val_fraction,
            overwrite: a.overwrite,
            ..Default::default()
        },
    };
    let pb = bar(Some(a.episodes), "synthesize", "episodes");
    let t0 = std::time::Instant::now();
    let s =
        synthesize(&a.out, &opts, &pb).with_context(|| format!("writing {}", a.out.display()))?;
    pb.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "{}: {} episodes, {} frames ({} train / {} val episodes) in {:.1} s, {:.0} frames/s; {} failed demonstrations skipped",
        s.written.dir.display(),
        s.written.episodes,
        s.written.frames,
        s.written.splits.train.len(),
        s.written.splits.val.len(),
        secs,
        s.written.frames as f64 / secs,
        s.skipped
    );
    Ok(ExitCode::SUCCESS)
}

fn dagger(a: &SynthArgs, policy: &str, from: &std::path::Path) -> anyhow::Result<ExitCode> {
    use crate::sim::dagger::{aggregate, DaggerOptions};
    let ds = Dataset::open(from)?;
    let sim = match &a.world {
        Some(p) => crate::sim::SimConfig::load(p)?,
        None => crate::sim::SimConfig::of_dataset(from, ds.manifest().camera.width)?,
    };
    let spec = crate::runtime::PolicySpec {
        model: policy.to_string(),
        engine: a.engine.options(),
        ..Default::default()
    };
    let mut policy =
        crate::runtime::open_policy(&spec).with_context(|| format!("loading policy {policy}"))?;
    let opts = DaggerOptions {
        episodes: a.episodes,
        seed: a.seed,
        sim,
        max_run_s: a.max_run_s,
        overwrite: a.overwrite,
    };
    let pb = bar(Some(a.episodes), "dagger", "runs");
    let t0 = std::time::Instant::now();
    let s = aggregate(from, &a.out, policy.as_mut(), &opts, &pb)
        .with_context(|| format!("writing {}", a.out.display()))?;
    pb.finish_and_clear();
    let w = &s.written;
    println!(
        "{}: {} episodes, {} frames ({} train / {} val episodes): {} episodes ({} frames) of {}, \
         then {} policy runs ({} frames; {} reached the goal) in {:.1} s",
        w.dir.display(),
        w.episodes,
        w.frames,
        w.splits.train.len(),
        w.splits.val.len(),
        s.copied_episodes,
        s.copied_frames,
        from.display(),
        a.episodes,
        w.frames - s.copied_frames,
        s.succeeded,
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

pub fn run(args: DataArgs) -> anyhow::Result<ExitCode> {
    match args.command {
        DataCommand::Synth(a) => synth(a),
        DataCommand::Check { dir } => {
            // Problems of a dataset are a verdict (exit 1); no folder at all is nothing to judge.
            anyhow::ensure!(dir.is_dir(), "{}: not a dataset folder", dir.display());
            let report = check(&dir, &bar(Some(0), "checking images", "images"));
            if report.is_ok() {
                print!("{}", report.summary);
                println!("{}: ok", dir.display());
                return Ok(ExitCode::SUCCESS);
            }
            for p in &report.problems {
                println!("{}: {p}", dir.display());
            }
            eprintln!("{}: {} problem(s)", dir.display(), report.problems.len());
            Ok(ExitCode::from(super::exit::FAIL))
        }
        DataCommand::Stats { dir, split } => {
            let ds = Dataset::open(&dir)?;
            let stats = ActionStats::compute(&ds, split)?;
            stats.save(&dir)?;
            crate::report::write_action_histograms(&stats, &dir)?;
            println!(
                "{:<10} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
                "action", "unit", "min", "max", "mean", "std", "q01", "q99"
            );
            for d in &stats.dims {
                println!(
                    "{:<10} {:>6} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9.4}",
                    d.name, d.unit, d.min, d.max, d.mean, d.std, d.q01, d.q99
                );
            }
            println!(
                "{} frames ({split:?}) -> {}",
                stats.frames,
                dir.join(STATS_FILE).display()
            );
            Ok(ExitCode::SUCCESS)
        }
        DataCommand::ImportLerobot(a) => {
            let mut opts = ImportOptions::new(a.action_key);
            opts.linear_index = a.linear_index;
            opts.angular_index = a.angular_index;
            opts.image_key = a.image_key;
            opts.instruction = a.instruction;
            opts.limits = a
                .max_linear
                .zip(a.max_angular)
                .map(|(v, w)| [Interval::new(-v, v), Interval::new(-w, w)]);
            opts.writer = WriterOptions {
                image_format: a
                    .jpeg_quality
                    .map_or(ImageFormat::Png, |quality| ImageFormat::Jpeg { quality }),
                split_seed: a.seed,
                val_fraction: a.val_fraction,
                overwrite: a.overwrite,
            };
            let pb = bar(None, "importing frames", "frames");
            let s = import_lerobot(&a.src, &a.out, &opts, &pb)
                .with_context(|| format!("importing {}", a.src.display()))?;
            pb.finish_and_clear();
            println!(
                "{} frames in {} episodes ({} train, {} val) -> {}",
                s.frames,
                s.episodes,
                s.splits.train.len(),
                s.splits.val.len(),
                s.dir.display()
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}
