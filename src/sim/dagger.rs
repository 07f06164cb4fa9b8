//! DAgger in the synthetic world (Ross, Gordon and Bagnell, 2011): a learned policy drives new
//! worlds at zero latency, the expert labels every state the policy reached, and the labelled
//! runs join the demonstrations it was trained on. Demonstrations only show the states the
//! expert visits; a policy's own small errors take it to states it never saw labelled, where
//! its errors grow. Its runs are kept whether they succeed or not: the failed ones hold the
//! states it most needs taught.

use super::synth::{finish_with_stats, push_steps};
use super::{episode_seed, sample_episode, ExpertDemo, SimConfig, SimPolicy, WORLD_FILE};
use crate::data::{ActionStats, Dataset, DatasetWriter, Split, WriteSummary, WriterOptions};
use crate::{Error, Result};
use indicatif::ProgressBar;
use std::path::Path;

#[derive(Debug, Clone)]
pub struct DaggerOptions {
    /// Policy runs to add.
    pub episodes: u64,
    /// Master seed of the runs' worlds. It must not be the source's own (its runs would replay
    /// the demonstrations' worlds, the held-out ones among them).
    pub seed: u64,
    /// The world the runs happen in (the source's `world.toml` when it has one).
    pub sim: SimConfig,
    /// A run ends here if it has not reached its goal (default: the world's `max_episode_s`).
    /// A policy that has lost its target circles or presses on a wall until the limit; past a
    /// few seconds those frames no longer show the target, so the expert's labels there cannot
    /// be learned from the camera.
    pub max_run_s: Option<f32>,
    /// Replace an existing dataset at the destination.
    pub overwrite: bool,
}

#[derive(Debug)]
pub struct DaggerSummary {
    pub written: WriteSummary,
    /// Episodes and frames copied from the source (its split kept).
    pub copied_episodes: usize,
    pub copied_frames: u64,
    /// Policy runs that reached the goal (go-to) or held still (stop).
    pub succeeded: u64,
    pub stats: ActionStats,
}

/// Writes `out`: every episode of `source` (train and val as they were), then `opts.episodes`
/// runs of `policy`, labelled by the expert, in train. `progress` counts the runs.
pub fn aggregate<P: SimPolicy + ?Sized>(
    source: &Path,
    out: &Path,
    policy: &mut P,
    opts: &DaggerOptions,
    progress: &ProgressBar,
) -> Result<DaggerSummary> {
    let cfg = &opts.sim;
    cfg.validate()?;
    let mut run_cfg = cfg.clone();
    if let Some(s) = opts.max_run_s {
        if !(s > 0.0 && s.is_finite()) {
            return Err(Error::Usage {
                flag: "--max-run-s".into(),
                msg: format!("must be positive, got {s}"),
            });
        }
        run_cfg.max_episode_s = s.min(cfg.max_episode_s);
    }
    let ds = Dataset::open(source)?;
    let camera = ds.manifest().camera;
    if (camera.width, camera.height) != (cfg.image_size, cfg.image_size) {
        return Err(Error::Invalid(format!(
            "{}: frames are {}x{}, the world renders {1}x{1}; give the dataset's world",
            source.display(),
            camera.width,
            cfg.image_size
        )));
    }
    let seed_clash = source.join(WORLD_FILE).is_file() && opts.seed == ds.splits().seed;
    if seed_clash {
        return Err(Error::Invalid(format!(
            "{}: seed {} made this dataset's demonstrations; its runs would replay their worlds \
             (the held-out ones among them); choose another seed",
            source.display(),
            opts.seed
        )));
    }
    let mut manifest = ds.manifest().clone();
    manifest.source = format!(
        "{} + DAgger: {} policy runs labelled by the expert (seed {})",
        manifest.source, opts.episodes, opts.seed
    );
    let options = WriterOptions {
        split_seed: ds.splits().seed,
        overwrite: opts.overwrite,
        ..WriterOptions::default()
    };
    let mut writer = DatasetWriter::with_options(out, manifest, options)?;
    writer.add_file(WORLD_FILE, cfg.to_toml().as_bytes())?;
    progress.set_length(opts.episodes);
    progress.set_message("copying the demonstrations");
    let mut last_episode = None;
    let mut episodes = std::collections::BTreeSet::new();
    for row in ds.rows(Split::All)? {
        let row = row?;
        writer.push(&row.record, &ds.load_image(&row)?)?;
        episodes.insert(row.record.episode);
        last_episode = last_episode.max(Some(row.record.episode));
    }
    let copied_frames = writer.frames();
    let first = last_episode.map_or(0, |e| e + 1);
    let mut succeeded = 0;
    for i in 0..opts.episodes {
        let spec = sample_episode(episode_seed(opts.seed, i), cfg)?;
        let run = ExpertDemo::relabel(spec, &run_cfg, policy)?;
        succeeded += run.success() as u64;
        push_steps(&mut writer, first + i, &run, &run_cfg)?;
        progress.inc(1);
        progress.set_message(format!(
            "{} frames, {succeeded} of {} runs reached the goal",
            writer.frames() - copied_frames,
            i + 1
        ));
    }
    let written = writer.finish_keeping_val(&ds.splits().val)?;
    let stats = finish_with_stats(&written)?;
    Ok(DaggerSummary {
        written,
        copied_episodes: episodes.len(),
        copied_frames,
        succeeded,
        stats,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::Action;
    use crate::policy::{Decision, Timings};
    use crate::sim::synth::{synthesize, SynthOptions};
    use crate::sim::{expert_command, Observation};

    /// Drives straight on: it never turns toward the target, so its runs leave the expert's
    /// states and the expert's labels there must turn.
    struct Straight;

    impl SimPolicy for Straight {
        fn needs_frame(&self) -> bool {
            true
        }

        fn decide(&mut self, obs: &Observation<'_>) -> Result<Decision> {
            assert!(obs.frame.is_some());
            Ok(Decision {
                action: Action {
                    linear_x: 0.2,
                    angular_z: 0.0,
                },
                tokens: Vec::new(),
                refused: None,
                timings: Timings::default(),
            })
        }
    }

    fn world() -> SimConfig {
        SimConfig {
            image_size: 32,
            max_episode_s: 3.0,
            ..SimConfig::default()
        }
    }

    #[test]
    fn the_aggregate_keeps_the_source_and_its_split_and_labels_the_runs_by_the_expert() {
        let tmp = tempfile::tempdir().unwrap();
        let (src, out) = (tmp.path().join("src"), tmp.path().join("out"));
        let cfg = world();
        let synth = SynthOptions {
            episodes: 5,
            seed: 3,
            sim: cfg.clone(),
            writer: WriterOptions {
                split_seed: 3,
                val_fraction: 0.4,
                ..WriterOptions::default()
            },
        };
        let made = synthesize(&src, &synth, &ProgressBar::hidden()).unwrap();
        let mut opts = DaggerOptions {
            episodes: 3,
            seed: 3,
            sim: cfg.clone(),
            max_run_s: None,
            overwrite: false,
        };
        let clash = aggregate(&src, &out, &mut Straight, &opts, &ProgressBar::hidden());
        assert!(clash.unwrap_err().to_string().contains("seed 3"));
        opts.seed = 4;
        let s = aggregate(&src, &out, &mut Straight, &opts, &ProgressBar::hidden()).unwrap();
        assert_eq!(s.copied_episodes, 5);
        assert_eq!(s.copied_frames, made.written.frames);
        assert_eq!(s.written.episodes, 8);
        assert_eq!(s.written.splits.val, made.written.splits.val);
        assert_eq!(s.written.splits.train.len(), 6);
        assert!(crate::data::check(&out, &ProgressBar::hidden()).is_ok());
        // Every run's frames are labelled with the expert's command at the state it shows:
        // replay each run and compare.
        let ds = Dataset::open(&out).unwrap();
        let rows: Vec<_> = ds.rows(Split::All).unwrap().map(|r| r.unwrap()).collect();
        let mut turned = 0;
        for i in 0..3 {
            let spec = sample_episode(episode_seed(4, i), &cfg).unwrap();
            let run = ExpertDemo::relabel(spec.clone(), &cfg, &mut Straight).unwrap();
            let mine: Vec<_> = rows.iter().filter(|r| r.record.episode == 5 + i).collect();
            assert_eq!(mine.len(), run.len());
            for (row, d) in mine.iter().zip(&run.result.decisions) {
                let label = expert_command(&spec, d.state.pose, &cfg);
                assert_eq!(row.record.action, label);
                assert_eq!(row.record.instruction, spec.instruction);
                turned += (label.angular_z != 0.0) as usize;
            }
        }
        assert!(turned > 0, "the expert never corrected the straight runs");
        // A run limit ends every failed run there: at most one decision per control period.
        opts.max_run_s = Some(1.0);
        opts.overwrite = true;
        let capped = aggregate(&src, &out, &mut Straight, &opts, &ProgressBar::hidden()).unwrap();
        let per_run = (1.0 / cfg.control_period_s).round() as u64;
        assert!(capped.written.frames - capped.copied_frames <= 3 * per_run);
        assert!(s.written.frames - s.copied_frames > 3 * per_run);
        opts.max_run_s = Some(0.0);
        let e = aggregate(&src, &out, &mut Straight, &opts, &ProgressBar::hidden()).unwrap_err();
        assert!(e.to_string().contains("--max-run-s"), "{e}");
    }
}
