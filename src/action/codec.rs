//! The codec abstraction shared by the bins and text codecs.

use super::contract::ActionContract;
use super::refusal::Refusal;
use super::Action;
use std::collections::BTreeMap;

/// Constrained decoding: which token ids may come next after `generated` (the tokens produced
/// so far for this answer, prompt excluded). Empty means the answer is complete (or already
/// invalid) and generation must stop; the end token is included exactly when ending is allowed.
pub trait TokenConstraint {
    fn allowed_next(&self, generated: &[u32]) -> Vec<u32>;
}

/// Continuous actions <-> token ids, as fixed by an [`ActionContract`].
pub trait ActionCodec: TokenConstraint {
    fn contract(&self) -> &ActionContract;

    /// The answer for `action`: its tokens followed by the end token. Values are clamped to the
    /// contract's limits first.
    fn encode(&self, action: Action) -> Vec<u32>;

    /// Strict parse of an answer: exactly the action tokens, optionally followed by the end
    /// token. The result respects the contract's limits.
    fn parse(&self, tokens: &[u32]) -> Result<Action, Refusal>;

    /// The longest valid answer in tokens, end token included (a `max_new_tokens` bound).
    fn max_tokens(&self) -> usize;

    /// What a robot executes: the parsed action, or `Action::ZERO` and the refusal.
    fn decide(&self, tokens: &[u32]) -> (Action, Option<Refusal>) {
        match self.parse(tokens) {
            Ok(a) => (a, None),
            Err(r) => (Action::ZERO, Some(r)),
        }
    }
}

/// The answers a codec accepts, as the set of allowed ids at each position (last: the end
/// token). Both codecs are such fixed-length grammars, which is what makes masking exact.
#[derive(Debug, Clone)]
pub(super) struct Grammar {
    slots: Vec<Vec<u32>>,
}

impl Grammar {
    /// `slots` in answer order; each is sorted here.
    pub(super) fn new(mut slots: Vec<Vec<u32>>) -> Self {
        for s in &mut slots {
            s.sort_unstable();
            s.dedup();
        }
        Grammar { slots }
    }

    pub(super) fn len(&self) -> usize {
        self.slots.len()
    }

    pub(super) fn allows(&self, position: usize, id: u32) -> bool {
        self.slots
            .get(position)
            .is_some_and(|s| s.binary_search(&id).is_ok())
    }

    pub(super) fn allowed_next(&self, generated: &[u32]) -> Vec<u32> {
        let prefix_ok = generated
            .iter()
            .enumerate()
            .all(|(p, &t)| self.allows(p, t));
        match self.slots.get(generated.len()) {
            Some(next) if prefix_ok => next.clone(),
            _ => Vec::new(),
        }
    }
}

/// Checks the framing both codecs share and returns the body: `body_len` tokens, each in the
/// codec's alphabet, then optionally the end token and nothing after it.
pub(super) fn answer_body(
    tokens: &[u32],
    body_len: usize,
    end: u32,
    in_alphabet: impl Fn(u32) -> bool,
) -> Result<&[u32], Refusal> {
    for (position, &id) in tokens.iter().enumerate() {
        if id == end {
            if position != body_len {
                return Err(Refusal::WrongCount {
                    expected: body_len,
                    got: position,
                });
            }
            if let Some(&after) = tokens.get(position + 1) {
                return Err(Refusal::WrongToken {
                    position: position + 1,
                    id: after,
                });
            }
            return Ok(&tokens[..body_len]);
        }
        if !in_alphabet(id) {
            return Err(Refusal::WrongToken { position, id });
        }
    }
    if tokens.len() != body_len {
        return Err(Refusal::WrongCount {
            expected: body_len,
            got: tokens.len(),
        });
    }
    Ok(tokens)
}

/// Counts refusals by kind, for nodes and reports that must say how often output was unusable.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RefusalCounter {
    pub decisions: u64,
    pub by_kind: BTreeMap<&'static str, u64>,
}

impl RefusalCounter {
    /// Records one decision's outcome.
    pub fn record(&mut self, refusal: Option<&Refusal>) {
        self.decisions += 1;
        if let Some(r) = refusal {
            *self.by_kind.entry(r.kind()).or_default() += 1;
        }
    }

    pub fn refused(&self) -> u64 {
        self.by_kind.values().sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn framing_refusals() {
        let alpha = |t: u32| t < 10;
        assert_eq!(answer_body(&[1, 2, 99], 2, 99, alpha), Ok(&[1u32, 2][..]));
        assert_eq!(answer_body(&[1, 2], 2, 99, alpha), Ok(&[1u32, 2][..]));
        assert_eq!(
            answer_body(&[1, 99], 2, 99, alpha),
            Err(Refusal::WrongCount {
                expected: 2,
                got: 1
            })
        );
        assert_eq!(
            answer_body(&[1, 2, 3], 2, 99, alpha),
            Err(Refusal::WrongCount {
                expected: 2,
                got: 3
            })
        );
        assert_eq!(
            answer_body(&[1, 50], 2, 99, alpha),
            Err(Refusal::WrongToken {
                position: 1,
                id: 50
            })
        );
        assert_eq!(
            answer_body(&[1, 2, 99, 4], 2, 99, alpha),
            Err(Refusal::WrongToken { position: 3, id: 4 })
        );
        assert_eq!(
            answer_body(&[], 2, 99, alpha),
            Err(Refusal::WrongCount {
                expected: 2,
                got: 0
            })
        );
    }

    #[test]
    fn grammar_masks_by_position() {
        let g = Grammar::new(vec![vec![3, 1], vec![2], vec![9]]);
        assert_eq!(g.allowed_next(&[]), vec![1, 3]);
        assert_eq!(g.allowed_next(&[3]), vec![2]);
        assert_eq!(g.allowed_next(&[3, 2]), vec![9]);
        assert!(g.allowed_next(&[3, 2, 9]).is_empty());
        assert!(g.allowed_next(&[2]).is_empty(), "invalid prefix must stop");
    }

    #[test]
    fn counter_counts_by_kind() {
        let mut c = RefusalCounter::default();
        c.record(None);
        c.record(Some(&Refusal::WrongCount {
            expected: 2,
            got: 1,
        }));
        c.record(Some(&Refusal::WrongCount {
            expected: 2,
            got: 0,
        }));
        assert_eq!(c.decisions, 3);
        assert_eq!(c.refused(), 2);
        assert_eq!(c.by_kind["wrong_count"], 2);
    }
}
