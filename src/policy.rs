//! The seam between models and everything downstream: frame + instruction -> action.

use crate::action::Action;
use std::time::Duration;

/// Wall time spent in each stage of one decision.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    pub preprocess: Duration,
    pub encode: Duration,
    pub prefill: Duration,
    pub decode: Duration,
    pub parse: Duration,
}

impl Timings {
    pub fn total(&self) -> Duration {
        self.preprocess + self.encode + self.prefill + self.decode + self.parse
    }
}

/// One answer of a policy.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The command to execute. `Action::ZERO` when the output was refused.
    pub action: Action,
    /// The raw generated token ids (empty for policies that do not generate tokens).
    pub tokens: Vec<u32>,
    /// Why the parser refused the output, if it did. A refusal never becomes motion.
    pub refused: Option<String>,
    pub timings: Timings,
}

/// Anything that drives: the candle reference, the llama.cpp engine, the simulator's expert.
pub trait Policy {
    fn act(&mut self, frame: &image::RgbImage, instruction: &str) -> crate::Result<Decision>;

    /// The action contract the policy decodes with (`None` for policies without tokens).
    fn contract(&self) -> Option<&crate::action::ActionContract> {
        None
    }
}

/// No engine decodes more than this per frame: the longest codec answer (text) is 12 tokens.
pub const MAX_NEW_TOKENS_CAP: usize = 12;

/// The per-frame token budget: the codec's answer length unless `requested`, never above
/// [`MAX_NEW_TOKENS_CAP`].
pub fn max_new_tokens(codec_len: usize, requested: Option<usize>) -> crate::Result<usize> {
    let n = requested.unwrap_or(codec_len);
    if n == 0 || n > MAX_NEW_TOKENS_CAP {
        return Err(crate::Error::Invalid(format!(
            "max new tokens {n} must be 1..={MAX_NEW_TOKENS_CAP} (the codec's answer is {codec_len})"
        )));
    }
    Ok(n)
}

/// Errors unless a prompt of `positions` plus `max_new` generated tokens fits `n_ctx`.
pub fn ensure_fits_context(positions: usize, max_new: usize, n_ctx: usize) -> crate::Result<()> {
    if positions + max_new > n_ctx {
        return Err(crate::Error::Invalid(format!(
            "context too small: the prompt takes {positions} positions (image included) + \
             {max_new} new tokens = {} > n_ctx {n_ctx}; raise n_ctx",
            positions + max_new
        )));
    }
    Ok(())
}

/// The frame a policy lays out before its first real one, to check its context budget: any
/// frame gives the canonical 1x1 grid, so its positions are those of every frame.
pub fn probe_frame(size: u32) -> image::RgbImage {
    image::RgbImage::from_pixel(size, size, image::Rgb([128, 128, 128]))
}
