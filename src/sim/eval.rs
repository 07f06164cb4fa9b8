//! Closed-loop evaluation of policies side by side, and the sweep over injected latency
//! that tests where closed-loop control starts to work.

use super::config::SimConfig;
use super::episode::{episode_seed, sample_episode};
use super::runner::{run_episode, summarize, EvalSummary, Latency, RunResult, SimPolicy};
use crate::report::{chart, Axis, LineChart, Marker, Page, Series, Tone};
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
/// same worlds for every policy and latency); the runs in episode order.
pub fn evaluate<P: SimPolicy + ?Sized>(
    policy: &mut P,
    cfg: &SimConfig,
    seed: u64,
    episodes: u64,
    latency: Latency,
    bar: &ProgressBar,
) -> Result<Vec<RunResult>> {
    let mut results = Vec::with_capacity(episodes as usize);
    for i in 0..episodes {
        let spec = sample_episode(episode_seed(seed, i), cfg)?;
        results.push(run_episode(&spec, cfg, policy, latency)?);
        bar.inc(1);
    }
    Ok(results)
}

/// One sweep: the same seeded worlds at each latency for every policy run through it.
pub struct Sweep<'a> {
    pub cfg: &'a SimConfig,
    pub seed: u64,
    pub episodes: u64,
    /// Injected latencies in ms; `None` for the policy's measured wall time.
    pub latencies: Vec<Option<u64>>,
}

impl Sweep<'_> {
    /// Runs `policy` at every latency and appends one row per latency; returns the runs, one
    /// list per latency in `latencies` order.
    pub fn run<P: SimPolicy + ?Sized>(
        &self,
        name: &str,
        policy: &mut P,
        bar: &ProgressBar,
        rows: &mut Vec<SweepRow>,
    ) -> Result<Vec<Vec<RunResult>>> {
        let mut runs = Vec::with_capacity(self.latencies.len());
        for &ms in &self.latencies {
            bar.set_message(format!(
                "{name} @ {}",
                ms.map_or("measured".into(), |m| format!("{m} ms"))
            ));
            let results = evaluate(
                policy,
                self.cfg,
                self.seed,
                self.episodes,
                latency_of(ms),
                bar,
            )?;
            rows.push(SweepRow {
                policy: name.into(),
                latency_ms: ms,
                summary: summarize(&results),
            });
            runs.push(results);
        }
        Ok(runs)
    }

    /// `sim.json`, `sim.md`, `sim.html` and the success-against-latency chart (SVG + PNG) in
    /// `dir`; returns the Markdown.
    pub fn write(&self, dir: &std::path::Path, rows: &[SweepRow]) -> Result<String> {
        std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
        let md = markdown(rows, self.episodes, self.seed);
        let json = serde_json::to_string_pretty(rows).expect("rows serialize");
        crate::fsutil::write_atomic(&dir.join("sim.json"), json.as_bytes())?;
        crate::fsutil::write_atomic(&dir.join("sim.md"), md.as_bytes())?;
        let svg = sweep_svg(rows)?;
        crate::report::write_chart(&dir.join("success_vs_latency.svg"), &svg)?;
        let mut page = Page::new("Closed loop in the synthetic world");
        page.verdict(Tone::Info, verdict_sentence(rows));
        page.text(&format!(
            "{} episodes (seed {}), each policy on the same worlds at each latency; the decision is applied that long after its frame was taken.",
            self.episodes, self.seed
        ));
        page.table(&TABLE_HEAD, &rows.iter().map(row_cells).collect::<Vec<_>>());
        if rows.iter().any(|r| r.latency_ms.is_some()) {
            page.chart(
                &svg,
                "Success rate of every policy at each injected latency.",
            );
        }
        page.write(&dir.join("sim.html"))?;
        Ok(md)
    }
}

/// The policies in the rows, each once, in their first row's order.
fn policies(rows: &[SweepRow]) -> Vec<&str> {
    let mut names: Vec<&str> = Vec::new();
    for r in rows {
        if !names.contains(&r.policy.as_str()) {
            names.push(&r.policy);
        }
    }
    names
}

const TABLE_HEAD: [&str; 8] = [
    "policy",
    "latency",
    "success",
    "go-to success",
    "mean time to goal",
    "episodes with collision",
    "refusals",
    "mean latency",
];

/// Each policy's success in its first row (its lowest latency), in one sentence.
fn verdict_sentence(rows: &[SweepRow]) -> String {
    let mut parts = Vec::new();
    for name in policies(rows) {
        let r = rows
            .iter()
            .find(|r| r.policy == name)
            .expect("a row per policy");
        let s = &r.summary;
        parts.push(format!(
            "{} {}/{} ({}/{} go-to) at {}",
            r.policy,
            s.successes,
            s.episodes,
            s.goto_successes,
            s.goto_episodes,
            r.latency_label()
        ));
    }
    format!("successes: {}", parts.join("; "))
}

fn row_cells(r: &SweepRow) -> Vec<String> {
    let s = &r.summary;
    vec![
        r.policy.clone(),
        r.latency_label(),
        format!(
            "{}/{} ({:.0} %)",
            s.successes,
            s.episodes,
            100.0 * s.success_rate
        ),
        format!("{}/{}", s.goto_successes, s.goto_episodes),
        s.mean_time_to_goal_s
            .map_or("n/a".into(), |t| format!("{t:.2} s")),
        s.episodes_with_collision.to_string(),
        s.refusals.to_string(),
        format!("{:.0} ms", 1000.0 * s.mean_latency_s),
    ]
}

/// The latency to run at: a fixed injection, or `None` for measured.
pub fn latency_of(ms: Option<u64>) -> Latency {
    match ms {
        Some(ms) => Latency::Fixed(Duration::from_millis(ms)),
        None => Latency::Measured,
    }
}

/// Success rate against injected latency, one line and marker shape per policy (measured rows
/// are left out: they have no fixed x).
pub fn sweep_svg(rows: &[SweepRow]) -> Result<String> {
    let series = policies(rows)
        .into_iter()
        .enumerate()
        .map(|(i, name)| {
            let points = rows
                .iter()
                .filter(|r| r.policy == name)
                .filter_map(|r| {
                    r.latency_ms
                        .map(|ms| (ms as f64, r.summary.success_rate as f64))
                })
                .collect();
            Series::line(name, points).marker(Marker::nth(i))
        })
        .collect();
    chart::line_chart(&LineChart {
        title: "closed-loop success against decision latency".into(),
        x: Axis::new("injected latency (ms)").integer(),
        y: Axis::new("success rate").range(0.0, 1.05),
        y2: None,
        series,
        hlines: Vec::new(),
    })
}

/// The results as a Markdown table.
pub fn markdown(rows: &[SweepRow], episodes: u64, seed: u64) -> String {
    let mut out = format!(
        "Closed loop, {episodes} episodes (seed {seed}), each policy on the same worlds.\n\n| {} |\n|{}\n",
        TABLE_HEAD.join(" | "),
        "---|".repeat(TABLE_HEAD.len())
    );
    for r in rows {
        let _ = writeln!(out, "| {} |", row_cells(r).join(" | "));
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
        let sweep = Sweep {
            cfg: &cfg,
            seed: 7,
            episodes: 6,
            latencies: vec![Some(0), Some(1000)],
        };
        let mut rows = Vec::new();
        sweep
            .run(
                "expert",
                &mut ExpertPolicy::new(&cfg),
                &ProgressBar::hidden(),
                &mut rows,
            )
            .unwrap();
        assert_eq!(rows[0].summary.episodes, 6);
        assert!(rows[0].summary.success_rate >= rows[1].summary.success_rate);
        assert!(rows[0].summary.success_rate > 0.8, "{:?}", rows[0].summary);
        let svg = sweep_svg(&rows).unwrap();
        // One marker per row, and the legend's.
        assert_eq!(svg.matches("<circle").count(), 2 + 1);
        let dir = tempfile::tempdir().unwrap();
        let md = sweep.write(dir.path(), &rows).unwrap();
        for f in [
            "sim.json",
            "sim.md",
            "sim.html",
            "success_vs_latency.svg",
            "success_vs_latency.png",
        ] {
            assert!(dir.path().join(f).is_file(), "{f}");
        }
        assert_eq!(md.lines().filter(|l| l.starts_with("| expert")).count(), 2);
        assert!(md.contains("| 1000 ms |"));
    }
}
