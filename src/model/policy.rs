//! The candle FP32 reference as a [`Policy`]: the same processor, prompt and codec as every
//! other engine, with constrained greedy decoding.

use super::generate::{generate, GenerateOptions};
use super::{LoadedModel, Mode};
use crate::action::{ActionCodec, ActionContract};
use crate::policy::{Decision, Policy, Timings};
use crate::Result;
use std::time::Instant;

pub struct CandlePolicy {
    lm: LoadedModel,
    codec: Box<dyn ActionCodec + Send + Sync>,
    max_new_tokens: usize,
    /// Position budget per frame (prompt + answer), as llama.cpp's n_ctx; `None`: unchecked.
    n_ctx: Option<usize>,
}

impl CandlePolicy {
    /// Refuses a contract whose token ids do not match this checkpoint's vocabulary.
    pub fn new(lm: LoadedModel, contract: &ActionContract) -> Result<Self> {
        contract.verify_vocab(lm.processor.tokenizer())?;
        let codec = contract.codec()?;
        Ok(Self {
            lm,
            max_new_tokens: codec.max_tokens(),
            codec,
            n_ctx: None,
        })
    }

    /// The same limits the llama.cpp engine applies: at most `max_new_tokens` (default the
    /// codec's length) and prompt + answer within `n_ctx`, checked now on a probe frame.
    pub fn with_limits(mut self, n_ctx: usize, max_new_tokens: Option<usize>) -> Result<Self> {
        self.max_new_tokens =
            crate::policy::max_new_tokens(self.codec.max_tokens(), max_new_tokens)?;
        let probe = crate::policy::probe_frame(self.lm.processor.tile_size() as u32);
        let ids = self.lm.processor.encode(&probe, "")?.input_ids;
        crate::policy::ensure_fits_context(ids.len(), self.max_new_tokens, n_ctx)?;
        self.n_ctx = Some(n_ctx);
        Ok(self)
    }

    pub fn model(&self) -> &LoadedModel {
        &self.lm
    }

    pub fn codec(&self) -> &dyn ActionCodec {
        self.codec.as_ref()
    }
}

impl Policy for CandlePolicy {
    fn act(&mut self, frame: &image::RgbImage, instruction: &str) -> Result<Decision> {
        let t0 = Instant::now();
        let enc = self.lm.processor.encode(frame, instruction)?;
        if let Some(n_ctx) = self.n_ctx {
            crate::policy::ensure_fits_context(enc.input_ids.len(), self.max_new_tokens, n_ctx)?;
        }
        let preprocess = t0.elapsed();
        let t1 = Instant::now();
        let feats = self.lm.model.frame_features(&enc.pixels, Mode::Infer)?;
        let encode = t1.elapsed();
        let opts = GenerateOptions {
            max_new_tokens: self.max_new_tokens,
            eos: vec![self.codec.contract().end_token_id],
            keep_logits: false,
            constraint: Some(self.codec.as_ref()),
        };
        let g = generate(&self.lm.model, &enc.input_ids, Some(&feats), &opts)?;
        let t2 = Instant::now();
        let (action, refusal) = self.codec.decide(&g.tokens);
        Ok(Decision {
            action,
            tokens: g.tokens,
            refused: refusal.map(|r| r.to_string()),
            timings: Timings {
                preprocess,
                encode,
                prefill: g.prefill,
                decode: g.decode,
                parse: t2.elapsed(),
            },
        })
    }

    fn contract(&self) -> Option<&crate::action::ActionContract> {
        Some(self.codec().contract())
    }
}
