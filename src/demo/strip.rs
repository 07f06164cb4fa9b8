//! The front page's strip: the first held-out go-to episode driven by the FP32 policy, a few
//! of its frames with the expert's command, FP32's answer and Q4_K_M's answer on the same frame
//! drawn on them, so a reader sees what the policy saw and did.

use crate::action::Action;
use crate::policy::Policy;
use crate::report::arrows::{self, Scale};
use crate::report::Card;
use crate::sim::{
    episode_seed, expert_command, run_episode, sample_episode, Latency, Renderer, SimConfig, Task,
};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::Duration;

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

/// Drives the first go-to episode of `episodes` (seed `seed`) with `fp32` at zero latency and
/// writes `strip.json` and `strip-NN.png` into `dir` (an empty strip when no episode is a
/// go-to task).
pub(super) fn write_strip(
    dir: &Path,
    cfg: &SimConfig,
    seed: u64,
    episodes: u64,
    fp32: &mut dyn Policy,
    q4: &mut dyn Policy,
) -> Result<Strip> {
    let mut found = None;
    for i in 0..episodes {
        let spec = sample_episode(episode_seed(seed, i), cfg)?;
        if matches!(spec.task, Task::GoTo(_)) {
            found = Some((i, spec));
            break;
        }
    }
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let Some((episode, spec)) = found else {
        let empty = Strip {
            episode: None,
            instruction: String::new(),
            success: false,
            frames: Vec::new(),
        };
        return save(dir, empty);
    };
    let run = run_episode(&spec, cfg, fp32, Latency::Fixed(Duration::ZERO))?;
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
        episode: Some(episode),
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
