//! Greedy decoding with a KV cache.

use super::ops::Mode;
use super::smolvlm::SmolVlm;
use crate::action::TokenConstraint;
use candle_core::{Result, Tensor, D};
use std::time::{Duration, Instant};

#[derive(Clone, Default)]
pub struct GenerateOptions<'a> {
    pub max_new_tokens: usize,
    /// Generation stops after emitting any of these.
    pub eos: Vec<u32>,
    /// Keep the logits of every prompt position and every step (for `--dump` and tests).
    pub keep_logits: bool,
    /// Constrained decoding: only tokens the constraint allows can be chosen, and generation
    /// stops when it allows none.
    pub constraint: Option<&'a dyn TokenConstraint>,
}

#[derive(Debug)]
pub struct Generation {
    pub tokens: Vec<u32>,
    /// (prompt_len, vocab), when `keep_logits`.
    pub prompt_logits: Option<Tensor>,
    /// One (vocab,) row per generated token: the distribution it was chosen from.
    pub step_logits: Vec<Tensor>,
    pub prefill: Duration,
    pub decode: Duration,
}

/// Greedy: the highest logit wins; ties go to the lowest id (as torch.argmax does).
pub fn greedy(logits: &Tensor) -> Result<u32> {
    let v = logits.to_vec1::<f32>()?;
    let mut best = 0usize;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    Ok(best as u32)
}

/// Greedy among `allowed` ids only (ties to the lowest id); `None` when `allowed` is empty
/// or names no id of the vocabulary.
pub fn greedy_among(logits: &Tensor, allowed: &[u32]) -> Result<Option<u32>> {
    Ok(argmax_among(&logits.to_vec1::<f32>()?, allowed))
}

/// [`greedy_among`] on a logits row: the selection rule every engine's constrained decoding uses.
pub fn argmax_among(v: &[f32], allowed: &[u32]) -> Option<u32> {
    let mut best: Option<u32> = None;
    for &id in allowed {
        let Some(&x) = v.get(id as usize) else {
            continue;
        };
        match best {
            Some(b) if x < v[b as usize] || (x == v[b as usize] && id > b) => {}
            _ => best = Some(id),
        }
    }
    best
}

/// Prefill the prompt (with image features merged into its `<image>` slots), then decode
/// one token at a time from the cache.
pub fn generate(
    model: &SmolVlm,
    input_ids: &[u32],
    image_features: Option<&Tensor>,
    opts: &GenerateOptions<'_>,
) -> Result<Generation> {
    let device = model.text.device().clone();
    let t0 = Instant::now();
    let mut cache = model.text.new_cache();
    let ids = Tensor::new(input_ids, &device)?.unsqueeze(0)?;
    let hidden = model.forward(&ids, image_features, &mut cache, Mode::Infer)?;
    let prompt_logits = if opts.keep_logits {
        Some(model.text.logits(&hidden.squeeze(0)?)?)
    } else {
        None
    };
    let last = hidden.narrow(1, input_ids.len() - 1, 1)?.flatten_all()?;
    let mut logits = model.text.logits(&last.unsqueeze(0)?)?.squeeze(0)?;
    let prefill = t0.elapsed();
    let t1 = Instant::now();
    let mut tokens = Vec::new();
    let mut step_logits = Vec::new();
    while tokens.len() < opts.max_new_tokens {
        let next = match opts.constraint {
            None => greedy(&logits)?,
            Some(c) => match greedy_among(&logits, &c.allowed_next(&tokens))? {
                Some(id) => id,
                None => break,
            },
        };
        if opts.keep_logits {
            step_logits.push(logits.clone());
        }
        tokens.push(next);
        if opts.eos.contains(&next) || tokens.len() == opts.max_new_tokens {
            break;
        }
        let ids = Tensor::new(&[next], &device)?.unsqueeze(0)?;
        let h = model.forward(&ids, None, &mut cache, Mode::Infer)?;
        logits = model.text.logits(&h.flatten_to(D::Minus2)?)?.squeeze(0)?;
    }
    Ok(Generation {
        tokens,
        prompt_logits,
        step_logits,
        prefill,
        decode: t1.elapsed(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn constrained_greedy_picks_the_best_allowed_id() {
        let l = Tensor::new(&[0.0f32, 5.0, 1.0, 3.0, 3.0], &Device::Cpu).unwrap();
        assert_eq!(greedy(&l).unwrap(), 1);
        assert_eq!(greedy_among(&l, &[0, 2, 4, 3]).unwrap(), Some(3));
        assert_eq!(greedy_among(&l, &[]).unwrap(), None);
        assert_eq!(greedy_among(&l, &[99]).unwrap(), None);
    }
}
