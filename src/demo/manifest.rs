//! What a demo run is asked and what it records: its options, `demo.json` (every stage with
//! the hashes of what it consumed and produced, the seed sets, the final table).

use crate::sim::episode_seed;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Sizes of one demo run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DemoOptions {
    pub out: PathBuf,
    pub quick: bool,
    pub force: bool,
    pub episodes: u64,
    /// Optimizer steps of the base's pretraining (embedded recipes/pretrain-tiny.toml); 0:
    /// no pretraining, the fine-tune starts from the scaffold. Off by default: a base that
    /// steers takes 1800 steps (16 minutes on 2 cores), more than the demo's budgets hold, so
    /// `base` takes one pretrained once instead (docs/demo.md, "The steering route").
    #[serde(default)]
    pub pretrain_steps: u64,
    /// A base checkpoint (folder or Hub id) the fine-tune starts from, in place of the
    /// scaffold and its pretraining: a `litevla pretrain` output, or the real SmolVLM.
    #[serde(default)]
    pub base: Option<String>,
    /// A fine-tuning recipe in place of the embedded recipes/demo.toml (its paths and step
    /// counts are the demo's).
    #[serde(default)]
    pub recipe: Option<PathBuf>,
    /// A world in place of the embedded recipes/demo-world.toml.
    #[serde(default)]
    pub world: Option<PathBuf>,
    pub train_steps: u64,
    /// DAgger rounds after the first fine-tune: each runs the last merged policy on
    /// `dagger_runs` new worlds, adds the expert's labels along those runs to the data and
    /// fine-tunes again from the base (docs/demo.md, "DAgger").
    #[serde(default)]
    pub dagger_rounds: u64,
    #[serde(default)]
    pub dagger_runs: u64,
    pub sim_episodes: u64,
    pub sim_latencies_ms: Vec<u64>,
    pub bench_runs: usize,
}

impl DemoOptions {
    pub fn new(out: PathBuf, quick: bool, force: bool) -> Self {
        if quick {
            DemoOptions {
                out,
                quick,
                force,
                episodes: 16,
                pretrain_steps: 0,
                base: None,
                recipe: None,
                world: None,
                train_steps: 80,
                dagger_rounds: 0,
                dagger_runs: 0,
                sim_episodes: 2,
                sim_latencies_ms: vec![0, 500],
                bench_runs: 5,
            }
        } else {
            DemoOptions {
                out,
                quick,
                force,
                episodes: 40,
                pretrain_steps: 0,
                base: None,
                recipe: None,
                world: None,
                train_steps: 200,
                dagger_rounds: 0,
                dagger_runs: 0,
                // The goals are judged on at least 30 held-out episodes (21 go-to, 9 stop).
                sim_episodes: 30,
                sim_latencies_ms: vec![0, 150, 500, 1000],
                bench_runs: 30,
            }
        }
    }
}

/// One stage as the run manifest records it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageRecord {
    pub name: String,
    /// sha256 over the stage's parameters and its inputs' hashes: equal means "same work".
    pub key: String,
    pub inputs: BTreeMap<String, String>,
    pub outputs: BTreeMap<String, String>,
    pub seconds: f64,
    pub skipped: bool,
}

/// `demo.json`: every stage, with hashes, so a shipped GGUF traces back to data and recipe.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RunManifest {
    pub tool_version: String,
    pub machine: String,
    pub recipe: String,
    /// The pretraining recipe of the base, as run.
    #[serde(default)]
    pub pretrain_recipe: String,
    pub world: String,
    /// Master seeds and counts of every seeded set of worlds, checked disjoint.
    #[serde(default)]
    pub seeds: BTreeMap<String, SeedSet>,
    pub options: Option<DemoOptions>,
    pub stages: Vec<StageRecord>,
    pub table: Vec<TableRow>,
    pub verdict: Option<bool>,
}

/// Episodes (or scenes) `episode_seed(master, i)` for i in 0..count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeedSet {
    pub master: u64,
    pub count: u64,
}

impl SeedSet {
    pub(super) fn seeds(self) -> impl Iterator<Item = u64> {
        (0..self.count).map(move |i| episode_seed(self.master, i))
    }
}

/// One row of the final table: a policy, how good, how far from FP32, how it drives, how fast.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TableRow {
    pub policy: String,
    pub token_accuracy: Option<f64>,
    pub mae: Option<[f64; 2]>,
    pub baseline_token_accuracy: Option<f64>,
    pub baseline_mae: Option<[f64; 2]>,
    pub agreement_with_fp32: Option<f64>,
    pub gate: Option<bool>,
    /// Success at 0 ms injected latency in closed loop.
    pub sim_success: Option<f64>,
    /// The closed loop at 0 ms in full (go-to and stop counts).
    #[serde(default)]
    pub sim: Option<crate::sim::EvalSummary>,
    pub latency_ms: Option<f64>,
    pub bytes: Option<u64>,
}

/// A JSON file of the run (a stage's output, the last run's manifest).
pub(super) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = crate::fsutil::read_text(path)?;
    serde_json::from_str(&text).map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))
}
