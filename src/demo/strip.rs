//! The front page's strip: the first held-out go-to episode of the closed loop's FP32 runs at
//! 0 ms, a few of its frames with the expert's command, FP32's answer and Q4_K_M's answer on the
//! same frame drawn on them, so a reader sees what the policy saw and did.

use crate::action::Action;
use crate::policy::Policy;
use crate::report::arrows::{self, Scale};
use crate::report::Card;
use crate::sim::{
    episode_seed, expert_command, sample_episode, Renderer, RunResult, SimConfig, Task,
};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Frames in the strip, evenly spaced over the episode.
const FRAMES: usize = 6;

/// One frame of the strip, as `strip.json` records it beside its `strip-NN.png`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct StripFrame {
    pub time_s: f32,
    pub expert: Action,
    pub fp32: Action,
    pub q4_k_m: Action,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct Strip {
    /// The episode driven; `None` when none of the closed loop's episodes is a go-to task.
    pub episode: Option<u64>,
    pub instruction: String,
    /// Whether FP32 reached the goal in this run.
    pub success: bool,
    pub frames: Vec<StripFrame>,
}

/// The first go-to episode of `runs` (FP32's closed-loop runs at 0 ms, episode i drawn from
/// `episode_seed(seed, i)`): `strip.json` and `strip-NN.png` in `dir`, the frames FP32 answered
/// with Q4_K_M's answer on each (an empty strip when no episode is a go-to task).
pub(super) fn write_strip(
    dir: &Path,
    cfg: &SimConfig,
    seed: u64,
    runs: &[RunResult],
    q4: &mut dyn Policy,
) -> Result<Strip> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let Some((episode, run)) = runs
        .iter()
        .enumerate()
        .find(|(_, r)| matches!(r.task, Task::GoTo(_)))
    else {
        let empty = Strip {
            episode: None,
            instruction: String::new(),
            success: false,
            frames: Vec::new(),
        };
        return save(dir, empty);
    };
    let spec = sample_episode(episode_seed(seed, episode as u64), cfg)?;
    let n = run.decisions.len();
    let mut picks: Vec<usize> = (0..FRAMES.min(n))
        .map(|j| j * (n - 1) / (FRAMES.min(n) - 1).max(1))
        .collect();
    picks.dedup();
    let renderer = Renderer::new(&spec.world, cfg.image_size, &cfg.camera);
    let mut shots = Vec::new();
    for &k in &picks {
        let d = &run.decisions[k];
        // The frame index seeds the sensor noise: the frame FP32 answered, as it saw it.
        let frame = renderer.render(d.state.pose, k as u64);
        let q = q4.act(&frame, &spec.instruction)?;
        let f = StripFrame {
            time_s: d.captured_s,
            expert: expert_command(&spec, d.state.pose, cfg),
            fp32: d.action,
            q4_k_m: q.action,
        };
        shots.push((frame, f));
    }
    let scale = Scale::covering(
        shots
            .iter()
            .flat_map(|(_, f)| [&f.expert, &f.fp32, &f.q4_k_m]),
    );
    for (j, (frame, f)) in shots.iter().enumerate() {
        let png = arrows::draw_actions(
            frame,
            &arrows::compared(f.expert, f.fp32, f.q4_k_m),
            scale,
            192,
        )?;
        crate::fsutil::write_atomic(&dir.join(format!("strip-{j:02}.png")), &png)?;
    }
    let strip = Strip {
        episode: Some(episode as u64),
        instruction: spec.instruction.clone(),
        success: run.success,
        frames: shots.into_iter().map(|(_, f)| f).collect(),
    };
    save(dir, strip)
}

fn save(dir: &Path, strip: Strip) -> Result<Strip> {
    let json = serde_json::to_string_pretty(&strip).expect("strip serializes");
    crate::fsutil::write_atomic(&dir.join("strip.json"), json.as_bytes())?;
    Ok(strip)
}

/// The strip's frames as page cards, read back from `dir`.
pub(super) fn cards(dir: &Path) -> Result<Option<(Strip, Vec<Card>)>> {
    let json = dir.join("strip.json");
    if !json.is_file() {
        return Ok(None);
    }
    let strip: Strip = super::manifest::read_json(&json)?;
    if strip.frames.is_empty() {
        return Ok(None);
    }
    let cards = strip
        .frames
        .iter()
        .enumerate()
        .map(|(j, f)| {
            let path = dir.join(format!("strip-{j:02}.png"));
            Ok(Card {
                png: std::fs::read(&path).map_err(|e| Error::io(&path, e))?,
                alt: format!("frame at {:.1} s", f.time_s),
                lines: vec![
                    format!("t = {:.1} s", f.time_s),
                    format!("expert: {}", arrows::describe(&f.expert)),
                    format!("FP32: {}", arrows::describe(&f.fp32)),
                    format!("Q4_K_M: {}", arrows::describe(&f.q4_k_m)),
                ],
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Some((strip, cards)))
}
