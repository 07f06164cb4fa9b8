//! What every training loop of litevla writes beside its weights and shares: the step
//! state, `metrics.jsonl` (truncated on resume), `checkpoint-N/` folders that appear whole or
//! not at all, the newest checkpoint, the loss plot and the step progress bar. Used by the
//! LoRA fine-tune (`train::trainer`) and the full-parameter pretraining (`pretrain`).

use super::optim::AdamW;
use crate::{Error, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

pub(crate) const CHECKPOINT_PREFIX: &str = "checkpoint-";
pub(crate) const STATE_FILE: &str = "state.json";
pub(crate) const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// The loop's position: the next step to take and the loss of every step taken.
#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct TrainState {
    pub(crate) step: u64,
    pub(crate) seed: u64,
    pub(crate) losses: Vec<(u64, f64)>,
}

impl TrainState {
    /// After an optimizer step: counts it, records its loss, moves the bar (loss, lr, frames/s
    /// since this run started at `start_step`, `per_step` frames a step) and returns the
    /// metrics row, for the caller to extend with its evaluation.
    pub(crate) fn record_step(
        &mut self,
        loss: f64,
        lr: f64,
        (start_step, per_step): (u64, usize),
        since: std::time::Instant,
        bar: &ProgressBar,
    ) -> serde_json::Value {
        self.step += 1;
        self.losses.push((self.step, loss));
        let steps = self.step - start_step;
        let seconds = since.elapsed().as_secs_f64().max(1e-9);
        let fps = (steps as usize * per_step) as f64 / seconds;
        bar.set_position(self.step);
        bar.set_message(format!(
            "loss {loss:.4} lr {lr:.2e} {:.2} steps/s {fps:.1} frames/s",
            steps as f64 / seconds
        ));
        serde_json::json!({ "step": self.step, "loss": loss, "lr": lr, "frames_per_s": fps })
    }
}

/// `metrics.jsonl`, truncated on resume to the rows up to the checkpoint's step.
pub(crate) struct MetricsLog {
    path: PathBuf,
    text: String,
}

impl MetricsLog {
    pub(crate) fn open(path: &Path, keep_until: u64) -> Result<Self> {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let kept: String = text
            .lines()
            .filter(|l| {
                serde_json::from_str::<serde_json::Value>(l)
                    .ok()
                    .and_then(|v| v["step"].as_u64())
                    .is_some_and(|s| s <= keep_until)
            })
            .map(|l| format!("{l}\n"))
            .collect();
        let log = Self {
            path: path.to_path_buf(),
            text: kept,
        };
        crate::fsutil::write_atomic(&log.path, log.text.as_bytes())?;
        Ok(log)
    }

    pub(crate) fn write(&mut self, row: &serde_json::Value) -> Result<()> {
        self.text.push_str(&format!("{row}\n"));
        crate::fsutil::write_atomic(&self.path, self.text.as_bytes())
    }
}

/// Writes `checkpoint-<step>/` under `out`: `write_weights` fills a temporary folder, then the
/// optimizer state and `state.json` join it and the folder is renamed into place, so a
/// kill at any point leaves either the whole checkpoint or none.
pub(crate) fn save_checkpoint(
    out: &Path,
    state: &TrainState,
    opt: &AdamW,
    write_weights: impl FnOnce(&Path) -> Result<()>,
) -> Result<PathBuf> {
    let name = format!("{CHECKPOINT_PREFIX}{:06}", state.step);
    let tmp = out.join(format!(".{name}.tmp"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
    write_weights(&tmp)?;
    crate::fsutil::save_safetensors_atomic(&opt.state(), &tmp.join(OPTIMIZER_FILE))?;
    let json = serde_json::to_string_pretty(state).expect("state serializes");
    crate::fsutil::write_atomic(&tmp.join(STATE_FILE), json.as_bytes())?;
    let dst = out.join(&name);
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))?;
    Ok(dst)
}

/// A fresh state at step 0, or with `resume` the newest checkpoint's: `opt` restored and
/// `restore_weights` called with the checkpoint folder.
pub(crate) fn start_or_resume(
    out: &Path,
    resume: bool,
    seed: u64,
    opt: &mut AdamW,
    restore_weights: impl FnOnce(&Path) -> Result<()>,
) -> Result<TrainState> {
    if resume {
        if let Some(ck) = latest_checkpoint(out)? {
            let state = restore_state(&ck, opt)?;
            restore_weights(&ck)?;
            tracing::info!("resumed from {} at step {}", ck.display(), state.step);
            return Ok(state);
        }
    }
    Ok(TrainState {
        step: 0,
        seed,
        losses: Vec::new(),
    })
}

/// Reads `state.json` and restores `opt` from a checkpoint folder.
fn restore_state(dir: &Path, opt: &mut AdamW) -> Result<TrainState> {
    let sp = dir.join(STATE_FILE);
    let text = crate::fsutil::read_text(&sp)?;
    let state: TrainState = serde_json::from_str(&text).map_err(|e| Error::Config {
        path: sp.display().to_string(),
        msg: e.to_string(),
    })?;
    let op = dir.join(OPTIMIZER_FILE);
    let ostate = candle_core::safetensors::load(&op, &candle_core::Device::Cpu)?;
    opt.restore(&ostate, state.step)?;
    Ok(state)
}

/// Checkpoint folders under `out`, oldest first.
pub(crate) fn checkpoints(out: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let Ok(entries) = std::fs::read_dir(out) else {
        return Ok(Vec::new());
    };
    let mut found = Vec::new();
    for e in entries {
        let e = e.map_err(|err| Error::io(out, err))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(step) = name
            .strip_prefix(CHECKPOINT_PREFIX)
            .and_then(|s| s.parse().ok())
        {
            found.push((step, e.path()));
        }
    }
    found.sort();
    Ok(found)
}

pub(crate) fn latest_checkpoint(out: &Path) -> Result<Option<PathBuf>> {
    Ok(checkpoints(out)?.pop().map(|c| c.1))
}

/// The step progress bar of `what` (hidden without `progress`), with the loop's message and
/// ETA.
pub(crate) fn step_bar(what: &str, total: u64, position: u64, progress: bool) -> ProgressBar {
    let bar = if progress {
        crate::progress::bar(total, what, "steps")
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} step {pos}/{len} {msg} ETA {eta}")
            .expect("valid template"),
    );
    bar.set_position(position);
    // A resumed run's jump to its checkpoint's step is not speed.
    bar.reset_eta();
    bar
}

/// Global gradient-norm clip; `max_norm <= 0` disables it.
pub(crate) fn clip(grads: &mut [candle_core::Tensor], max_norm: f64) -> Result<()> {
    if max_norm <= 0.0 {
        return Ok(());
    }
    let mut sq = 0.0f64;
    for g in grads.iter() {
        sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
    }
    let norm = sq.sqrt();
    if norm > max_norm {
        for g in grads.iter_mut() {
            *g = (&*g * (max_norm / (norm + 1e-6)))?;
        }
    }
    Ok(())
}

/// A seed derived from (seed, x): per-step dropout masks, per-epoch permutations, scenes.
pub(crate) fn mix(seed: u64, x: u64) -> u64 {
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(x.to_le_bytes());
    u64::from_le_bytes(h.finalize()[..8].try_into().expect("8 bytes"))
}

/// The k-th training sample: epoch k / n visits a fresh seeded permutation of the n items.
pub(crate) fn sample_index(seed: u64, k: usize, n: usize) -> usize {
    let epoch = (k / n) as u64;
    let mut perm: Vec<usize> = (0..n).collect();
    perm.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(seed, epoch) ^ 0x5eed));
    perm[k % n]
}

/// What a run's page says about its last evaluation: the verdict sentence, and a table.
pub(crate) struct RunPage<'a> {
    pub(crate) title: &'a str,
    /// What the loss is, for the axis ("action-token NLL").
    pub(crate) loss: &'a str,
    pub(crate) verdict: String,
    pub(crate) head: &'a [&'a str],
    pub(crate) rows: Vec<Vec<String>>,
}

/// `(step, value)` of every `metrics.jsonl` row with an eval field `key`.
fn eval_points(metrics: &str, key: &str) -> Vec<(f64, f64)> {
    metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| Some((v["step"].as_u64()? as f64, v["eval"][key].as_f64()?)))
        .collect()
}

/// The run's chart (`loss.svg` + `loss.png`: training loss per step, the eval loss, and the
/// eval token accuracy on the right axis, from `metrics.jsonl`) and its page (`report.html`).
pub(crate) fn write_run_report(out: &Path, losses: &[(u64, f64)], p: RunPage) -> Result<()> {
    use crate::report::{chart, Axis, LineChart, Marker, Page, Series, Tone};
    let metrics = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap_or_default();
    let mut series = vec![
        Series::line(
            "training loss",
            losses.iter().map(|&(s, l)| (s as f64, l)).collect(),
        ),
        Series::line("eval loss", eval_points(&metrics, "loss")).marker(Marker::Triangle),
        Series::line(
            "eval token accuracy",
            eval_points(&metrics, "token_accuracy"),
        )
        .marker(Marker::Circle)
        .on_secondary(),
    ];
    let baseline = eval_points(&metrics, "baseline_token_accuracy");
    if !baseline.is_empty() {
        series.push(
            Series::line("constant-action token accuracy", baseline)
                .marker(Marker::Square)
                .on_secondary(),
        );
    }
    let top = series
        .iter()
        .filter(|s| !s.secondary)
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max);
    let svg = chart::line_chart(&LineChart {
        title: format!("{}: loss and held-out token accuracy", p.title),
        x: Axis::new("step").integer(),
        y: Axis::new(format!("loss ({})", p.loss)).range(0.0, (top * 1.05).max(1e-3)),
        y2: Some(Axis::new("token accuracy").range(0.0, 1.0)),
        series,
        hlines: Vec::new(),
    })?;
    crate::report::write_chart(&out.join("loss.svg"), &svg)?;
    let mut page = Page::new(p.title);
    page.verdict(Tone::Info, &p.verdict);
    page.table(p.head, &p.rows);
    page.chart(&svg, "Training loss at every step; eval loss and token accuracy on the held-out split at each evaluation.");
    page.write(&out.join("report.html"))
}
