//! The text codec: the action as fixed-precision decimals, one token per character, so stock
//! llama.cpp tools print something a person can read. Format (defaults `int_digits` 1,
//! `decimals` 2): `+0.25,-1.30` then the end token, 12 tokens, as the paper's structured output.
//!
//! SmolVLM's tokenizer splits digits individually and has every printable ASCII character as a
//! token of its own, so one token per character is also how its vocabulary spells these strings.
//! Trainers must still supervise the codec's ids (`encode`), not a re-tokenization of the text.

use super::codec::{answer_body, ActionCodec, Grammar, TokenConstraint};
use super::contract::ActionContract;
use super::refusal::Refusal;
use super::spec::{CodecRequest, CodecSpec, TextSpec};
use super::vocab::Vocab;
use super::{Action, DIMS};
use crate::{Error, Result};
use std::collections::HashMap;

const SEPARATOR: char = ',';

pub(super) fn spec(vocab: &dyn Vocab, request: &CodecRequest) -> Result<TextSpec> {
    if request.order != Action::NAMES {
        return Err(Error::Contract(format!(
            "text codec: order {:?} is not supported; it writes {:?} in that order",
            request.order,
            Action::NAMES
        )));
    }
    let id = |s: &str| {
        vocab.token_to_id(s).ok_or_else(|| {
            Error::Contract(format!(
                "text codec: the vocabulary has no single token {s:?}"
            ))
        })
    };
    Ok(TextSpec {
        int_digits: request.int_digits,
        decimals: request.decimals,
        plus_id: id("+")?,
        minus_id: id("-")?,
        dot_id: id(".")?,
        separator_id: id(&SEPARATOR.to_string())?,
        digit_ids: (0..10).map(|d| id(&d.to_string())).collect::<Result<_>>()?,
    })
}

/// The text codec, built from a validated contract.
#[derive(Debug, Clone)]
pub struct TextCodec {
    contract: ActionContract,
    int_digits: usize,
    decimals: usize,
    id_of: HashMap<char, u32>,
    char_of: HashMap<u32, char>,
    grammar: Grammar,
    /// Per dimension, the limits in units of the last decimal: the mask keeps values inside.
    bounds: [(i64, i64); DIMS],
}

impl TextCodec {
    pub fn new(contract: ActionContract) -> Result<Self> {
        contract.validate()?;
        let CodecSpec::Text(t) = &contract.codec else {
            return Err(Error::Contract("not a text contract".into()));
        };
        let mut pairs = vec![
            ('+', t.plus_id),
            ('-', t.minus_id),
            ('.', t.dot_id),
            (SEPARATOR, t.separator_id),
        ];
        pairs.extend(
            t.digit_ids
                .iter()
                .enumerate()
                .map(|(d, &id)| (char::from(b'0' + d as u8), id)),
        );
        let digits = t.digit_ids.clone();
        let mut slots = Vec::new();
        for d in 0..DIMS {
            if d > 0 {
                slots.push(vec![t.separator_id]);
            }
            slots.push(vec![t.plus_id, t.minus_id]);
            slots.extend(std::iter::repeat_n(digits.clone(), t.int_digits as usize));
            slots.push(vec![t.dot_id]);
            slots.extend(std::iter::repeat_n(digits.clone(), t.decimals as usize));
        }
        slots.push(vec![contract.end_token_id]);
        let scale = 10f64.powi(t.decimals as i32);
        let mut bounds = [(0, 0); DIMS];
        for (b, lim) in bounds.iter_mut().zip(&contract.limits) {
            // The tolerance absorbs f32 noise in limits such as 0.3.
            *b = (
                (lim.min as f64 * scale - 1e-3).ceil() as i64,
                (lim.max as f64 * scale + 1e-3).floor() as i64,
            );
        }
        Ok(TextCodec {
            bounds,
            int_digits: t.int_digits as usize,
            decimals: t.decimals as usize,
            id_of: pairs.iter().copied().collect(),
            char_of: pairs.iter().map(|&(c, id)| (id, c)).collect(),
            grammar: Grammar::new(slots),
            contract,
        })
    }

    /// The text of `action` (without the end token), e.g. `+0.25,-1.30`.
    pub fn format(&self, action: Action) -> String {
        let unit = 10f32.powi(-(self.decimals as i32));
        let width = self.int_digits + self.decimals + 2;
        let parts: Vec<String> = action
            .to_array()
            .iter()
            .zip(&self.contract.limits)
            .map(|(&v, lim)| {
                let mut r = (v.clamp(lim.min, lim.max) / unit).round() * unit;
                // Rounding may step past a limit; step back so every encoded answer parses.
                if r > lim.max {
                    r -= unit;
                } else if r < lim.min {
                    r += unit;
                }
                if r == 0.0 {
                    r = 0.0; // no "-0.00"
                }
                format!("{r:+0width$.prec$}", prec = self.decimals)
            })
            .collect();
        parts.join(&SEPARATOR.to_string())
    }

    fn body_len(&self) -> usize {
        self.grammar.len() - 1
    }

    fn field_len(&self) -> usize {
        self.int_digits + self.decimals + 2
    }

    /// Whether the field of dimension `dim` that starts with `chars` can still end inside the
    /// limits (fields are sign, digits and a dot; the dot does not matter here).
    fn feasible(&self, dim: usize, chars: &[char]) -> bool {
        let Some((&sign, rest)) = chars.split_first() else {
            return true;
        };
        let digits: Vec<i64> = rest
            .iter()
            .filter_map(|c| c.to_digit(10).map(i64::from))
            .collect();
        let free = (self.int_digits + self.decimals - digits.len()) as u32;
        let fixed = digits.iter().fold(0i64, |acc, d| acc * 10 + d) * 10i64.pow(free);
        let (lo_mag, hi_mag) = (fixed, fixed + 10i64.pow(free) - 1);
        let (lo, hi) = if sign == '-' {
            (-hi_mag, -lo_mag)
        } else {
            (lo_mag, hi_mag)
        };
        let (min, max) = self.bounds[dim];
        lo <= max && hi >= min
    }
}

impl TokenConstraint for TextCodec {
    fn allowed_next(&self, generated: &[u32]) -> Vec<u32> {
        let mut next = self.grammar.allowed_next(generated);
        if next.is_empty() {
            return next;
        }
        let pos = generated.len();
        let (dim, offset) = (pos / (self.field_len() + 1), pos % (self.field_len() + 1));
        if dim < DIMS && offset < self.field_len() {
            // Inside a number: keep only the signs and digits that can still meet the limits.
            let start = pos - offset;
            let mut chars: Vec<char> = generated[start..].iter().map(|t| self.char_of[t]).collect();
            next.retain(|t| {
                chars.push(self.char_of[t]);
                let ok = self.feasible(dim, &chars);
                chars.pop();
                ok
            });
        }
        next
    }
}

impl ActionCodec for TextCodec {
    fn contract(&self) -> &ActionContract {
        &self.contract
    }

    fn encode(&self, action: Action) -> Vec<u32> {
        let mut ids: Vec<u32> = self
            .format(action)
            .chars()
            .map(|c| self.id_of[&c])
            .collect();
        ids.push(self.contract.end_token_id);
        ids
    }

    fn parse(&self, tokens: &[u32]) -> Result<Action, Refusal> {
        let body = answer_body(tokens, self.body_len(), self.contract.end_token_id, |t| {
            self.char_of.contains_key(&t)
        })?;
        let text: String = body.iter().map(|t| self.char_of[t]).collect();
        let field = self.field_len();
        let mut values = [0.0; DIMS];
        for (d, value) in values.iter_mut().enumerate() {
            let start = d * (field + 1);
            let well_formed = (start..start + field)
                .chain(start.checked_sub(1))
                .all(|p| self.grammar.allows(p, body[p]));
            let part = &text[start..start + field];
            *value = part
                .parse::<f32>()
                .ok()
                .filter(|_| well_formed)
                .ok_or_else(|| Refusal::NotANumber {
                    dim: Action::NAMES[d],
                    text: part.to_string(),
                })?;
        }
        self.contract.apply_limits(values)
    }

    fn max_tokens(&self) -> usize {
        self.grammar.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::contract::tests::limits;
    use crate::action::spec::{CodecKind, Interval};
    use crate::action::vocab::fake::FakeVocab;
    use proptest::prelude::*;

    /// Built once: proptest calls it for every case.
    fn codec() -> &'static TextCodec {
        static C: std::sync::OnceLock<TextCodec> = std::sync::OnceLock::new();
        C.get_or_init(|| {
            let req = CodecRequest {
                kind: CodecKind::Text,
                ..Default::default()
            };
            let c = ActionContract::build(&FakeVocab::smolvlm_like(), &req, limits(), None);
            TextCodec::new(c.unwrap()).unwrap()
        })
    }

    fn ids(c: &TextCodec, s: &str) -> Vec<u32> {
        s.chars().map(|ch| c.id_of[&ch]).collect()
    }

    #[test]
    fn format_is_fixed_width_and_twelve_tokens() {
        let c = codec();
        assert_eq!(c.format(Action::from_array([0.25, -1.3])), "+0.25,-1.30");
        assert_eq!(c.format(Action::from_array([-0.001, 0.004])), "+0.00,+0.00");
        assert_eq!(c.format(Action::from_array([7.0, -9.0])), "+0.50,-1.50");
        assert_eq!(c.encode(Action::ZERO).len(), 12);
        assert_eq!(c.max_tokens(), 12);
    }

    #[test]
    fn rounding_never_steps_past_a_limit() {
        let req = CodecRequest {
            kind: CodecKind::Text,
            ..Default::default()
        };
        let lim = [Interval::new(-0.505, 0.505), Interval::new(-1.0, 1.0)];
        let c = TextCodec::new(
            ActionContract::build(&FakeVocab::smolvlm_like(), &req, lim, None).unwrap(),
        )
        .unwrap();
        assert_eq!(c.format(Action::from_array([0.505, 0.0])), "+0.50,+0.00");
        c.parse(&c.encode(Action::from_array([0.505, -1.0])))
            .unwrap();
    }

    #[test]
    fn refusals_are_typed() {
        let c = codec();
        let end = 49279;
        let mut t = ids(c, "+0.2");
        t.push(7); // not a character of the format
        assert!(matches!(
            c.parse(&t),
            Err(Refusal::WrongToken { position: 4, id: 7 })
        ));
        let mut t = ids(c, "+0.25");
        t.push(end);
        assert!(matches!(
            c.parse(&t),
            Err(Refusal::WrongCount {
                expected: 11,
                got: 5
            })
        ));
        let t = ids(c, "+0..5,-1.30");
        assert!(matches!(
            c.parse(&t),
            Err(Refusal::NotANumber {
                dim: "linear_x",
                ..
            })
        ));
        let t = ids(c, "+0.25+-1.30");
        assert!(matches!(
            c.parse(&t),
            Err(Refusal::NotANumber {
                dim: "angular_z",
                ..
            })
        ));
        let t = ids(c, "+0.25,-9.30");
        assert!(matches!(
            c.parse(&t),
            Err(Refusal::OutOfRange {
                dim: "angular_z",
                ..
            })
        ));
        // Slightly past the limit: clamped, not refused.
        let a = c.parse(&ids(c, "+0.55,-1.30")).unwrap();
        assert_eq!(a.linear_x, 0.5);
    }

    #[test]
    fn negative_zero_parses_as_zero() {
        let c = codec();
        assert_eq!(c.parse(&ids(c, "-0.00,+0.00")), Ok(Action::ZERO));
    }

    #[test]
    fn mask_keeps_numbers_inside_the_limits() {
        let c = codec();
        let (plus, minus) = (c.id_of[&'+'], c.id_of[&'-']);
        assert_eq!(c.allowed_next(&[]), {
            let mut v = vec![plus, minus];
            v.sort();
            v
        });
        // linear_x limit 0.5: integer digit must be 0, first decimal at most 5, then only 0.
        assert_eq!(c.allowed_next(&[plus]), vec![c.id_of[&'0']]);
        let t = ids(c, "+0.");
        assert_eq!(c.allowed_next(&t).len(), 6);
        let t = ids(c, "+0.5");
        assert_eq!(c.allowed_next(&t), vec![c.id_of[&'0']]);
        // angular_z limit 1.5: after "-1." only 0..=5.
        let t = ids(c, "+0.00,-1.");
        assert_eq!(c.allowed_next(&t).len(), 6);
    }

    /// Walks the mask with a seeded choice at each step: every completed answer must parse.
    #[test]
    fn every_masked_answer_parses() {
        use rand::{Rng, SeedableRng};
        let c = codec();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..2000 {
            let mut t = Vec::new();
            loop {
                let next = c.allowed_next(&t);
                if next.is_empty() {
                    break;
                }
                t.push(next[rng.random_range(0..next.len())]);
            }
            assert_eq!(t.len(), 12);
            let a = c.parse(&t).unwrap_or_else(|r| panic!("{t:?}: {r}"));
            let again = c.parse(&c.encode(a)).unwrap();
            assert!((again.linear_x - a.linear_x).abs() < 1e-6);
        }
    }

    proptest! {
        #[test]
        fn round_trip_within_half_a_unit(v in -0.5f32..0.5, w in -1.5f32..1.5) {
            let c = codec();
            let a = c.parse(&c.encode(Action::from_array([v, w]))).unwrap();
            prop_assert!((a.linear_x - v).abs() <= 0.005 + 1e-5);
            prop_assert!((a.angular_z - w).abs() <= 0.005 + 1e-5);
        }

        #[test]
        fn parser_accepts_exactly_the_grammar(
            tokens in proptest::collection::vec(
                prop_oneof![
                    Just(43u32), Just(45), Just(46), Just(44), 48u32..58, Just(49279), any::<u32>()
                ], 0..14)
        ) {
            let c = codec();
            let follows = |mask: &dyn Fn(&[u32]) -> Vec<u32>| {
                (0..tokens.len()).all(|i| mask(&tokens[..i]).contains(&tokens[i]))
                    && (tokens.len() == 12 || tokens.len() == 11)
            };
            let masked = follows(&|g| c.allowed_next(g));
            let grammatical = follows(&|g| c.grammar.allowed_next(g));
            match c.parse(&tokens) {
                // Past the limits but within the clamp margin is grammatical yet unmasked.
                Ok(_) => prop_assert!(grammatical, "accepted {tokens:?}"),
                Err(Refusal::OutOfRange { .. }) => prop_assert!(grammatical && !masked),
                Err(r) => prop_assert!(!grammatical, "refused {tokens:?}: {r}"),
            }
        }
    }
}
