//! Per-dimension action statistics (`stats.json`), the source of the bins codec's q01/q99
//! ranges.

use super::problem::ProblemKind;
use super::reader::Dataset;
use super::split::Split;
use super::{FRAMES_FILE, STATS_FILE};
use crate::action::{Action, Interval, DIMS};
use crate::fsutil::read_text;
use crate::stats::linear_quantile;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const STATS_VERSION: u32 = 1;
const HIST_BINS: usize = 40;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DimStats {
    pub name: String,
    pub unit: String,
    pub min: f32,
    pub max: f32,
    pub mean: f32,
    /// Population standard deviation (numpy's default, ddof = 0).
    pub std: f32,
    /// Quantiles with numpy's default (linear) interpolation, as OpenVLA computes them.
    pub q01: f32,
    pub q99: f32,
    /// Counts of `HIST_BINS` equal bins over [min, max].
    pub histogram: Vec<u64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionStats {
    pub stats_version: u32,
    /// The split the statistics were computed on.
    pub split: Split,
    pub frames: u64,
    /// sha256 of `frames.jsonl` when computed: stale statistics are detected, not used.
    pub frames_sha256: String,
    pub dims: Vec<DimStats>,
}

/// Per dimension, the upper median of `actions` (`sorted[n / 2]`): the constant command that
/// minimizes the mean absolute error on them. What the fine-tune's and the closed loop's
/// constant baselines predict. `actions` must not be empty.
pub fn median_action(actions: &[Action]) -> [f32; DIMS] {
    std::array::from_fn(|d| {
        let mut v: Vec<f32> = actions.iter().map(|a| a.to_array()[d]).collect();
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    })
}

/// sha256 of a dataset's `frames.jsonl`, hex.
pub fn frames_digest(root: &Path) -> Result<String> {
    Ok(crate::artifact::FileDigest::of(&root.join(FRAMES_FILE))?.sha256)
}

fn dim_stats(d: usize, mut xs: Vec<f32>) -> DimStats {
    xs.sort_by(f32::total_cmp);
    let n = xs.len() as f64;
    let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    let (min, max) = (xs[0], xs[xs.len() - 1]);
    let mut histogram = vec![0u64; HIST_BINS];
    let span = (max - min) as f64;
    for &x in &xs {
        let i = if span > 0.0 {
            (((x - min) as f64 / span) * HIST_BINS as f64) as usize
        } else {
            0
        };
        histogram[i.min(HIST_BINS - 1)] += 1;
    }
    DimStats {
        name: Action::NAMES[d].into(),
        unit: Action::UNITS[d].into(),
        min,
        max,
        mean: mean as f32,
        std: var.sqrt() as f32,
        q01: linear_quantile(&xs, 0.01),
        q99: linear_quantile(&xs, 0.99),
        histogram,
    }
}

impl ActionStats {
    /// Statistics of the actions of `split` (rows only; no image is read).
    pub fn compute(ds: &Dataset, split: Split) -> Result<Self> {
        let mut cols: [Vec<f32>; DIMS] = Default::default();
        for row in ds.rows(split)? {
            for (c, v) in cols.iter_mut().zip(row?.record.action.to_array()) {
                c.push(v);
            }
        }
        let frames = cols[0].len() as u64;
        if frames == 0 {
            return Err(Error::Dataset {
                location: ds.root().display().to_string(),
                msg: format!("the {split:?} split has no frames"),
            });
        }
        Ok(ActionStats {
            stats_version: STATS_VERSION,
            split,
            frames,
            frames_sha256: frames_digest(ds.root())?,
            dims: cols
                .into_iter()
                .enumerate()
                .map(|(d, c)| dim_stats(d, c))
                .collect(),
        })
    }

    /// The q01/q99 range of each dimension (what the bins codec normalizes by).
    pub fn quantile_ranges(&self) -> [Interval; DIMS] {
        std::array::from_fn(|d| Interval::new(self.dims[d].q01, self.dims[d].q99))
    }

    /// Writes `stats.json` into `root` atomically (the histograms people read are
    /// `report::write_action_histograms`).
    pub fn save(&self, root: &Path) -> Result<()> {
        let json = serde_json::to_string_pretty(self).expect("stats serialize");
        crate::fsutil::write_atomic(&root.join(STATS_FILE), json.as_bytes())
    }

    /// The saved statistics of `ds`, refused when `frames.jsonl` changed since they were made.
    pub fn load_current(ds: &Dataset) -> Result<Self> {
        let s = Self::load(ds.root())?;
        if s.frames_sha256 != frames_digest(ds.root())? {
            return Err(Error::Dataset {
                location: ds.root().join(STATS_FILE).display().to_string(),
                msg: ProblemKind::StaleStats.to_string(),
            });
        }
        Ok(s)
    }

    pub fn load(root: &Path) -> Result<Self> {
        let path = root.join(STATS_FILE);
        let s: ActionStats =
            serde_json::from_str(&read_text(&path)?).map_err(|e| Error::Dataset {
                location: path.display().to_string(),
                msg: e.to_string(),
            })?;
        if s.stats_version != STATS_VERSION || s.dims.len() != DIMS {
            return Err(Error::Dataset {
                location: path.display().to_string(),
                msg: format!(
                    "stats_version {} with {} dims; this build reads version {STATS_VERSION} \
                     with {DIMS}",
                    s.stats_version,
                    s.dims.len()
                ),
            });
        }
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_counts_everything() {
        let d = dim_stats(0, vec![0.0, 0.5, 1.0, 1.0]);
        assert_eq!(d.histogram.iter().sum::<u64>(), 4);
        assert_eq!(d.histogram[HIST_BINS - 1], 2);
        let flat = dim_stats(1, vec![0.2; 3]);
        assert_eq!(flat.histogram[0], 3);
        assert_eq!(flat.std, 0.0);
    }
}
