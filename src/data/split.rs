//! Train/validation split by episode, recorded in `splits.json` so it is reproducible.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

/// Which part of a dataset to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    #[default]
    Train,
    Val,
    All,
}

/// The episodes of each split. The seed and fraction say how it was made; the lists are the
/// record, so a reader never depends on the shuffling algorithm staying the same.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Splits {
    pub seed: u64,
    pub val_fraction: f32,
    pub train: Vec<u64>,
    pub val: Vec<u64>,
}

impl Splits {
    /// Shuffles `episodes` with `seed` and puts `val_fraction` of them (rounded, at least one
    /// when there are two or more episodes and the fraction is positive, never all) in val.
    pub fn make(episodes: &[u64], seed: u64, val_fraction: f32) -> Self {
        let mut eps = episodes.to_vec();
        eps.sort_unstable();
        eps.dedup();
        let n = eps.len();
        let mut n_val = (n as f64 * val_fraction.clamp(0.0, 1.0) as f64).round() as usize;
        if val_fraction > 0.0 && n >= 2 {
            n_val = n_val.clamp(1, n - 1);
        } else {
            n_val = n_val.min(n.saturating_sub(1));
        }
        eps.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
        let mut val = eps[..n_val].to_vec();
        let mut train = eps[n_val..].to_vec();
        val.sort_unstable();
        train.sort_unstable();
        Splits {
            seed,
            val_fraction,
            train,
            val,
        }
    }

    /// `val` (those of them present) held out and every other episode in train: an aggregate
    /// keeps its source's validation episodes. `seed` is the source's; the fraction is the one
    /// that results.
    pub fn with_val(episodes: &[u64], val: &[u64], seed: u64) -> Self {
        let mut train = episodes.to_vec();
        train.sort_unstable();
        train.dedup();
        let (val, train): (Vec<u64>, Vec<u64>) = train.into_iter().partition(|e| val.contains(e));
        Splits {
            seed,
            val_fraction: val.len() as f32 / (val.len() + train.len()).max(1) as f32,
            train,
            val,
        }
    }

    /// Whether `episode` belongs to `split`.
    pub fn contains(&self, split: Split, episode: u64) -> bool {
        match split {
            Split::All => true,
            Split::Train => self.train.binary_search(&episode).is_ok(),
            Split::Val => self.val.binary_search(&episode).is_ok(),
        }
    }

    /// Parses `splits.json`; lists are sorted so membership tests can bisect.
    pub fn from_json(text: &str) -> Result<Self, String> {
        let mut s: Splits = serde_json::from_str(text).map_err(|e| e.to_string())?;
        s.train.sort_unstable();
        s.val.sort_unstable();
        Ok(s)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("splits serialize")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_split_and_disjoint() {
        let eps: Vec<u64> = (0..50).collect();
        let a = Splits::make(&eps, 7, 0.2);
        assert_eq!(a, Splits::make(&eps, 7, 0.2));
        assert_ne!(a.val, Splits::make(&eps, 8, 0.2).val);
        assert_eq!(a.val.len(), 10);
        assert_eq!(a.train.len(), 40);
        assert!(a.val.iter().all(|e| !a.contains(Split::Train, *e)));
    }

    #[test]
    fn small_datasets_keep_a_train_episode() {
        assert_eq!(Splits::make(&[4], 0, 0.5).train, vec![4]);
        let s = Splits::make(&[1, 2], 0, 0.01);
        assert_eq!((s.train.len(), s.val.len()), (1, 1));
        let s = Splits::make(&[1, 2, 3], 0, 0.0);
        assert!(s.val.is_empty());
    }
}
