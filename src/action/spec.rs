//! The codec choices and their specs as a contract stores them: plain data with the checks
//! each spec needs on its own, below both the contract and the codecs that read them.

use super::{Action, DIMS};
use serde::{Deserialize, Serialize};

/// SmolVLM's end-of-turn token, which ends every action.
pub const DEFAULT_END_TOKEN: &str = "<end_of_utterance>";
/// The bins codec by default takes the ordinary BPE tokens just below this one (for
/// SmolVLM-256M: ids 48896..=49151). They are rare merges, so overwriting their meaning costs
/// little, as OpenVLA does with the last 256 Llama ids.
pub const DEFAULT_BLOCK_BELOW: &str = "<global-img>";

/// A closed interval in a dimension's unit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Interval {
    pub min: f32,
    pub max: f32,
}

impl Interval {
    pub fn new(min: f32, max: f32) -> Self {
        Interval { min, max }
    }

    pub fn span(&self) -> f32 {
        self.max - self.min
    }

    pub fn is_valid(&self) -> bool {
        self.min.is_finite() && self.max.is_finite() && self.min < self.max
    }
}

/// Which codec a contract describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CodecKind {
    #[default]
    Bins,
    Text,
}

/// Where the bins codec's tokens come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BinTokens {
    /// The `n_bins` ids just below this token, ascending.
    Below(String),
    /// Exactly these ids, bin 0 first.
    Ids(Vec<u32>),
}

/// What to build: the codec choice and its knobs (recipes deserialize this).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CodecRequest {
    pub kind: CodecKind,
    pub n_bins: u32,
    pub bin_tokens: BinTokens,
    pub int_digits: u32,
    pub decimals: u32,
    pub end_token: String,
    pub clamp_margin: f32,
    /// The dimensions in the order the answer writes them (bins codec only). Putting
    /// `angular_z` first lets the turn rate be read where a pretrained base states where
    /// things are: at the first answer position (docs/recipes.md).
    pub order: Vec<String>,
}

impl Default for CodecRequest {
    fn default() -> Self {
        CodecRequest {
            kind: CodecKind::Bins,
            n_bins: 256,
            bin_tokens: BinTokens::Below(DEFAULT_BLOCK_BELOW.into()),
            int_digits: 1,
            decimals: 2,
            end_token: DEFAULT_END_TOKEN.into(),
            clamp_margin: 0.1,
            order: natural_order(),
        }
    }
}

/// The bins codec: dimension `d` is normalized from `ranges[d]` to [-1, 1], clipped, and cut into
/// `n_bins` equal bins; bin `i` is token `token_ids[i]` (the same block for every dimension).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BinSpec {
    pub n_bins: u32,
    pub ranges: Vec<Interval>,
    pub token_ids: Vec<u32>,
    /// Answer position -> dimension name. Left out of the JSON when it is the natural order,
    /// so contracts written before it existed still read, and still compare equal.
    #[serde(default = "natural_order", skip_serializing_if = "is_natural_order")]
    pub order: Vec<String>,
}

/// `Action::NAMES`: the order of the contract's own lists.
fn natural_order() -> Vec<String> {
    Action::NAMES.iter().map(|s| s.to_string()).collect()
}

fn is_natural_order(order: &[String]) -> bool {
    order == Action::NAMES
}

/// The text codec: each dimension as `sign, int_digits digits, '.', decimals digits`, dimensions
/// separated by `,`, then the end token; one token per character.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextSpec {
    pub int_digits: u32,
    pub decimals: u32,
    pub plus_id: u32,
    pub minus_id: u32,
    pub dot_id: u32,
    pub separator_id: u32,
    /// Ids of "0".."9".
    pub digit_ids: Vec<u32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CodecSpec {
    Bins(BinSpec),
    Text(TextSpec),
}

impl BinSpec {
    /// Answer position -> dimension index, for an order that names every dimension once.
    pub(super) fn positions(&self) -> Result<[usize; DIMS], String> {
        let order = &self.order;
        let mut dims = [0; DIMS];
        let mut seen = [false; DIMS];
        let bad = || {
            format!(
                "bins codec: order {order:?} must name each of {:?} exactly once",
                Action::NAMES
            )
        };
        if order.len() != DIMS {
            return Err(bad());
        }
        for (p, name) in order.iter().enumerate() {
            let d = Action::NAMES
                .iter()
                .position(|n| n == name)
                .filter(|&d| !seen[d])
                .ok_or_else(bad)?;
            seen[d] = true;
            dims[p] = d;
        }
        Ok(dims)
    }

    /// What a bins contract must hold beyond the common fields: every bin decodes to an
    /// acceptable command within `limits` widened by `clamp_margin`.
    pub(super) fn check(&self, limits: &[Interval], clamp_margin: f32) -> Result<(), String> {
        if self.n_bins < 2 || self.token_ids.len() != self.n_bins as usize {
            return Err(format!(
                "bins codec: {} token ids for {} bins",
                self.token_ids.len(),
                self.n_bins
            ));
        }
        if self.ranges.len() != DIMS || !self.ranges.iter().all(Interval::is_valid) {
            return Err(format!(
                "bins codec: ranges {:?} must be {DIMS} intervals with min < max",
                self.ranges
            ));
        }
        self.positions()?;
        // Every bin must decode to an acceptable command, or a masked answer could be refused.
        for (d, (r, lim)) in self.ranges.iter().zip(limits).enumerate() {
            let m = clamp_margin * lim.span();
            if r.min < lim.min - m || r.max > lim.max + m {
                return Err(format!(
                    "bins codec: {} range [{}, {}] reaches beyond the limits [{}, {}] by more than the \
                     clamp margin",
                    Action::NAMES[d], r.min, r.max, lim.min, lim.max
                ));
            }
        }
        Ok(())
    }
}

impl TextSpec {
    /// What a text contract must hold: digit counts it can write, and limits that fit them.
    pub(super) fn check(&self, limits: &[Interval]) -> Result<(), String> {
        if !(1..=3).contains(&self.int_digits) || !(1..=6).contains(&self.decimals) {
            return Err(format!(
                "text codec: int_digits {} must be 1..=3 and decimals {} 1..=6",
                self.int_digits, self.decimals
            ));
        }
        if self.digit_ids.len() != 10 {
            return Err(format!(
                "text codec: {} digit ids, need 10",
                self.digit_ids.len()
            ));
        }
        let largest = 10f32.powi(self.int_digits as i32) - 10f32.powi(-(self.decimals as i32));
        if let Some(lim) = limits.iter().find(|l| l.min < -largest || l.max > largest) {
            return Err(format!(
                "text codec: limits [{}, {}] do not fit {} integer digit(s)",
                lim.min, lim.max, self.int_digits
            ));
        }
        Ok(())
    }
}
