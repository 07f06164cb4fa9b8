//! Closed-loop evaluation of policies side by side, and the sweep over injected latency
//! that tests where closed-loop control starts to work.

use super::config::SimConfig;
use super::episode::{episode_seed, sample_episode};
use super::runner::{run_episode, summarize, EvalSummary, Latency, SimPolicy};
use crate::Result;
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::fmt::Write;
use std::time::Duration;

/// One policy at one latency.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepRow {
    pub policy: String,
    /// Injected latency in ms; `None` for the policy's measured wall time.
    pub latency_ms: Option<u64>,
    pub summary: EvalSummary,
}

impl SweepRow {
    pub fn latency_label(&self) -> String {
        self.latency_ms
            .map_or("measured".into(), |ms| format!("{ms} ms"))
    }
}

/// Runs `policy` on `episodes` seeded episodes (episode i uses `episode_seed(seed, i)`, the
/// same worlds for every policy and latency).
pub fn evaluate<P: SimPolicy + ?Sized>(
    policy: &mut P,
    cfg: &SimConfig,
    seed: u64,
    episodes: u64,
    latency: Latency,
    bar: &ProgressBar,
) -> Result<EvalSummary> {
    let mut results = Vec::with_capacity(episodes as usize);
    for i in 0..episodes {
        let spec = sample_episode(episode_seed(seed, i), cfg)?;
        results.push(run_episode(&spec, cfg, policy, latency)?);
        bar.inc(1);
    }
    Ok(summarize(&results))
}

/// The latency to run at: a fixed injection, or `None` for measured.
pub fn latency_of(ms: Option<u64>) -> Latency {
    match ms {
        Some(ms) => Latency::Fixed(Duration::from_millis(ms)),
        None => Latency::Measured,
    }
}

/// Success rate against injected latency, one line per policy (measured rows are left out:
/// they have no fixed x).
pub fn sweep_svg(rows: &[SweepRow]) -> String {
    let mut names: Vec<&str> = Vec::new();
    for r in rows {
        if !names.contains(&r.policy.as_str()) {
            names.push(&r.policy);
        }
    }
    let series: Vec<crate::plot::Series> = names
        .iter()
        .map(|&name| crate::plot::Series {
            name,
            points: rows
                .iter()
                .filter(|r| r.policy == name)
                .filter_map(|r| {
                    r.latency_ms
                        .map(|ms| (ms as f64, r.summary.success_rate as f64))
                })
                .collect(),
        })
        .collect();
    crate::plot::line_chart(
        "closed-loop success against decision latency",
        "latency (ms)",
        "success rate",
        &series,
    )
}

/// The results as a Markdown table.
pub fn markdown(rows: &[SweepRow], episodes: u64, seed: u64) -> String {
    let mut out = format!(
        "Closed loop, {episodes} episodes (seed {seed}), each policy on the same worlds.\n\n\
         | policy | latency | success | go-to success | mean time to goal | episodes with collision | refusals | mean latency |\n\
         |---|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        let s = &r.summary;
        let _ = writeln!(
            out,
            "| {} | {} | {}/{} ({:.0} %) | {}/{} | {} | {} | {} | {:.0} ms |",
            r.policy,
            r.latency_label(),
            s.successes,
            s.episodes,
            100.0 * s.success_rate,
            s.goto_successes,
            s.goto_episodes,
            s.mean_time_to_goal_s
                .map_or("n/a".into(), |t| format!("{t:.2} s")),
            s.episodes_with_collision,
            s.refusals,
            1000.0 * s.mean_latency_s
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::ExpertPolicy;

    #[test]
    fn expert_degrades_with_latency_and_the_plot_has_one_point_per_row() {
        let cfg = SimConfig::default();
        let mut rows = Vec::new();
        for ms in [0, 1000] {
            let summary = evaluate(
                &mut ExpertPolicy::new(&cfg),
                &cfg,
                7,
                6,
                latency_of(Some(ms)),
                &ProgressBar::hidden(),
            )
            .unwrap();
            rows.push(SweepRow {
                policy: "expert".into(),
                latency_ms: Some(ms),
                summary,
            });
        }
        assert_eq!(rows[0].summary.episodes, 6);
        assert!(rows[0].summary.success_rate >= rows[1].summary.success_rate);
        assert!(rows[0].summary.success_rate > 0.8, "{:?}", rows[0].summary);
        let svg = sweep_svg(&rows);
        assert_eq!(svg.matches("<circle").count(), 2);
        let md = markdown(&rows, 6, 7);
        assert_eq!(md.lines().filter(|l| l.starts_with("| expert")).count(), 2);
        assert!(md.contains("| 1000 ms |"));
    }
}
