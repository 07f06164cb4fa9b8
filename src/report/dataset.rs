//! A dataset's action histograms for people, beside its `stats.json`: one per dimension with
//! q01 and q99 marked (`stats_<dimension>.svg` and `.png`).

use super::{chart, write_chart, Axis, Histogram};
use crate::data::ActionStats;
use crate::Result;
use std::path::Path;

/// The histograms' file stem: `stats_<dimension>`.
pub const STATS_PLOT_PREFIX: &str = "stats_";

/// One histogram per dimension: (file stem, SVG).
pub fn action_histograms(stats: &ActionStats) -> Result<Vec<(String, String)>> {
    stats
        .dims
        .iter()
        .map(|d| {
            let width = ((d.max - d.min) as f64 / d.histogram.len().max(1) as f64).max(1e-9);
            let svg = chart::histogram(&Histogram {
                title: format!(
                    "{} ({}), {} frames: mean {:.3}, std {:.3}",
                    d.name, d.unit, stats.frames, d.mean, d.std
                ),
                x: Axis::new(format!("{} ({})", d.name, d.unit)),
                lo: d.min as f64,
                width,
                series: vec![("frames".into(), d.histogram.clone())],
                marks: vec![
                    (format!("q01 {:.3}", d.q01), d.q01 as f64),
                    (format!("q99 {:.3}", d.q99), d.q99 as f64),
                ],
            })?;
            Ok((format!("{STATS_PLOT_PREFIX}{}", d.name), svg))
        })
        .collect()
}

/// Writes each histogram (SVG + PNG) into `root`, each atomically.
pub fn write_action_histograms(stats: &ActionStats, root: &Path) -> Result<()> {
    for (stem, svg) in action_histograms(stats)? {
        write_chart(&root.join(format!("{stem}.svg")), &svg)?;
    }
    Ok(())
}
