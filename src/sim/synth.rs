//! Demonstrations from the synthetic world: the expert drives, the camera records, and the
//! dataset writer stores frames + actions in the project's dataset format.

use super::{episode_seed, sample_episode, ExpertDemo, SimConfig};
use crate::action::Interval;
use crate::data::{
    ActionStats, Camera, Dataset, DatasetWriter, Manifest, Record, Split, WriteSummary,
    WriterOptions,
};
use crate::{Error, Result};
use indicatif::ProgressBar;
use std::path::Path;

#[derive(Debug, Clone)]
pub struct SynthOptions {
    /// Successful expert episodes to write (failed demonstrations are skipped and replaced).
    pub episodes: u64,
    /// Master seed: episode attempt i uses `episode_seed(seed, i)`.
    pub seed: u64,
    pub sim: SimConfig,
    pub writer: WriterOptions,
}

#[derive(Debug)]
pub struct SynthSummary {
    pub written: WriteSummary,
    /// Expert demonstrations that timed out and were not written.
    pub skipped: u64,
    pub stats: ActionStats,
}

/// Write `opts.episodes` expert demonstrations to `out`, then its `stats.json` (train split).
/// `progress` counts episodes; its message shows frames written.
pub fn synthesize(out: &Path, opts: &SynthOptions, progress: &ProgressBar) -> Result<SynthSummary> {
    let cfg = &opts.sim;
    cfg.validate()?;
    let r = &cfg.robot;
    let limits = [
        Interval::new(-r.max_linear, r.max_linear),
        Interval::new(-r.max_angular, r.max_angular),
    ];
    let camera = Camera {
        width: cfg.image_size,
        height: cfg.image_size,
    };
    let source = format!("litevla sim (seed {}, {} px)", opts.seed, cfg.image_size);
    let mut manifest = Manifest::twist(camera, limits, source);
    manifest.fps = Some(1.0 / cfg.control_period_s);
    let mut writer = DatasetWriter::with_options(out, manifest, opts.writer.clone())?;
    // The world travels with its frames, so closed-loop evaluation can rebuild it.
    writer.add_file(super::config::WORLD_FILE, cfg.to_toml().as_bytes())?;
    progress.set_length(opts.episodes);
    // A bounded number of attempts, so a config the expert cannot solve fails instead of looping.
    let max_attempts = opts.episodes * 2 + 16;
    let (mut written, mut skipped, mut attempt) = (0u64, 0u64, 0u64);
    while written < opts.episodes {
        if attempt == max_attempts {
            return Err(Error::Invalid(format!(
                "the expert failed {skipped} of {attempt} episodes; check the sim config"
            )));
        }
        let spec = sample_episode(episode_seed(opts.seed, attempt), cfg)?;
        attempt += 1;
        let demo = ExpertDemo::new(spec, cfg)?;
        if !demo.success() {
            skipped += 1;
            continue;
        }
        push_steps(&mut writer, written, &demo, cfg)?;
        written += 1;
        progress.inc(1);
        progress.set_message(format!("{} frames", writer.frames()));
    }
    let written = writer.finish()?;
    let stats = finish_with_stats(&written)?;
    Ok(SynthSummary {
        written,
        skipped,
        stats,
    })
}

/// Writes `demo`'s steps as episode `episode`: its frames and the expert's labels.
pub(super) fn push_steps(
    writer: &mut DatasetWriter,
    episode: u64,
    demo: &ExpertDemo,
    cfg: &SimConfig,
) -> Result<()> {
    for step in demo.steps(cfg) {
        let record = Record {
            episode,
            step: step.index as u64,
            instruction: step.instruction,
            action: step.action,
            done: Some(step.done),
        };
        writer.push(&record, &step.frame)?;
    }
    Ok(())
}

/// The train split's action statistics of a finished dataset, saved beside it with their
/// histograms (the codec's ranges come from them).
pub(super) fn finish_with_stats(written: &WriteSummary) -> Result<ActionStats> {
    let stats = ActionStats::compute(&Dataset::open(&written.dir)?, Split::Train)?;
    stats.save(&written.dir)?;
    crate::report::write_action_histograms(&stats, &written.dir)?;
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sha2::{Digest, Sha256};

    fn synth(dir: &Path, seed: u64) -> SynthSummary {
        let opts = SynthOptions {
            episodes: 3,
            seed,
            sim: SimConfig {
                image_size: 64,
                ..SimConfig::default()
            },
            writer: WriterOptions::default(),
        };
        synthesize(dir, &opts, &ProgressBar::hidden()).unwrap()
    }

    /// sha256 over every file's relative path and bytes, in sorted order.
    fn tree_hash(root: &Path) -> String {
        let mut files = Vec::new();
        let mut stack = vec![root.to_path_buf()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    files.push(p);
                }
            }
        }
        files.sort();
        let mut h = Sha256::new();
        for f in files {
            h.update(f.strip_prefix(root).unwrap().to_string_lossy().as_bytes());
            h.update(std::fs::read(&f).unwrap());
        }
        format!("{:x}", h.finalize())
    }

    #[test]
    fn same_seed_same_bytes_and_the_result_passes_check() {
        let tmp = tempfile::tempdir().unwrap();
        let (a, b, c) = (
            tmp.path().join("a"),
            tmp.path().join("b"),
            tmp.path().join("c"),
        );
        let s = synth(&a, 5);
        synth(&b, 5);
        synth(&c, 6);
        assert_eq!(s.written.episodes, 3);
        assert!(s.written.frames > 3 * 5);
        assert_eq!(tree_hash(&a), tree_hash(&b));
        assert_ne!(tree_hash(&a), tree_hash(&c));
        let report = crate::data::check(&a, &ProgressBar::hidden());
        assert!(report.is_ok(), "{:?}", report.problems);
        assert!(a.join("stats.json").is_file());
    }
}
