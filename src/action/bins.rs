//! The bins codec (OpenVLA style): normalize each dimension to [-1, 1] by its q01/q99 range,
//! clip, cut into N equal bins, one token per bin; decode to the bin centre.
//!
//! One deliberate difference from OpenVLA: the range stored in the contract is the q01/q99 range
//! widened (by at most one bin, and to include 0) so that 0 is the centre of a bin. A stop
//! command then decodes to exactly 0 instead of creeping at half a bin.

use super::codec::{answer_body, ActionCodec, Grammar, TokenConstraint};
use super::contract::ActionContract;
use super::refusal::Refusal;
use super::spec::{BinSpec, BinTokens, CodecRequest, CodecSpec, Interval};
use super::vocab::Vocab;
use super::{Action, DIMS};
use crate::{Error, Result};
use std::collections::HashMap;

/// Builds the bins part of a contract.
pub(super) fn spec(
    vocab: &dyn Vocab,
    request: &CodecRequest,
    limits: &[Interval; DIMS],
    quantiles: &[Interval; DIMS],
) -> Result<BinSpec> {
    let n = request.n_bins;
    if n < 2 {
        return Err(Error::Contract(format!("n_bins {n} must be at least 2")));
    }
    let token_ids = match &request.bin_tokens {
        BinTokens::Ids(ids) => ids.clone(),
        BinTokens::Below(tok) => {
            let top = vocab.token_to_id(tok).ok_or_else(|| {
                Error::Contract(format!("bin block anchor {tok:?} is not in the vocabulary"))
            })?;
            let first = top.checked_sub(n).ok_or_else(|| {
                Error::Contract(format!(
                    "{tok:?} has id {top}: no room for {n} ids below it"
                ))
            })?;
            (first..top).collect()
        }
    };
    if let Some(id) = token_ids
        .iter()
        .find(|&&id| vocab.id_to_token(id).is_none())
    {
        return Err(Error::Contract(format!(
            "bin token id {id} is not in the vocabulary"
        )));
    }
    let ranges = quantiles
        .iter()
        .zip(limits)
        .map(|(q, lim)| {
            // A dimension that never moves (q01 == q99) still needs a usable grid: use its limits.
            let q = if q.is_valid() { *q } else { *lim };
            zero_centred(q, n)
        })
        .collect();
    // The order is checked with the rest of the contract (`validate`).
    Ok(BinSpec {
        n_bins: n,
        ranges,
        token_ids,
        order: request.order.clone(),
    })
}

/// The smallest widening of `r` (to include 0) for which 0 is the centre of one of `n` equal bins.
fn zero_centred(r: Interval, n: u32) -> Interval {
    let (lo, hi) = ((r.min as f64).min(0.0), (r.max as f64).max(0.0));
    let n = n as f64;
    // k bins lie wholly below zero; pick the k that keeps the grid closest to the data's.
    let k = ((-lo / (hi - lo)) * n - 0.5).round().clamp(0.0, n - 1.0);
    let w = (-lo / (k + 0.5)).max(hi / (n - k - 0.5));
    Interval::new((-(k + 0.5) * w) as f32, ((n - k - 0.5) * w) as f32)
}

/// The bins codec, built from a validated contract.
#[derive(Debug, Clone)]
pub struct BinCodec {
    contract: ActionContract,
    n: usize,
    ranges: [Interval; DIMS],
    /// Answer position -> dimension.
    order: [usize; DIMS],
    token_ids: Vec<u32>,
    bin_of: HashMap<u32, usize>,
    /// Per dimension, the bin whose centre is 0 (up to rounding), which decodes to exactly 0.
    zero_bin: [Option<usize>; DIMS],
    grammar: Grammar,
}

impl BinCodec {
    pub fn new(contract: ActionContract) -> Result<Self> {
        contract.validate()?;
        let CodecSpec::Bins(spec) = &contract.codec else {
            return Err(Error::Contract("not a bins contract".into()));
        };
        let ranges: [Interval; DIMS] = spec
            .ranges
            .clone()
            .try_into()
            .map_err(|_| Error::Contract("bins codec: wrong number of ranges".into()))?;
        let order = spec.positions().map_err(Error::Contract)?;
        let token_ids = spec.token_ids.clone();
        let bin_of = token_ids.iter().enumerate().map(|(i, &t)| (t, i)).collect();
        let mut slots = vec![token_ids.clone(); DIMS];
        slots.push(vec![contract.end_token_id]);
        let mut codec = BinCodec {
            n: token_ids.len(),
            ranges,
            order,
            token_ids,
            bin_of,
            zero_bin: [None; DIMS],
            grammar: Grammar::new(slots),
            contract,
        };
        for d in 0..DIMS {
            let b = codec.bin_of_value(d, 0.0);
            let centre = codec.raw_centre(d, b);
            if centre.abs() <= 1e-3 * codec.bin_width(d) {
                codec.zero_bin[d] = Some(b);
            }
        }
        Ok(codec)
    }

    /// Width of one bin of dimension `dim`, in its unit.
    pub fn bin_width(&self, dim: usize) -> f32 {
        self.ranges[dim].span() / self.n as f32
    }

    /// The bin `value` falls in (values outside the range go to the edge bins).
    pub fn bin_of_value(&self, dim: usize, value: f32) -> usize {
        let r = self.ranges[dim];
        let normalized = (2.0 * (value - r.min) / r.span() - 1.0).clamp(-1.0, 1.0);
        let i = ((normalized + 1.0) * 0.5 * self.n as f32).floor() as usize;
        i.min(self.n - 1)
    }

    fn raw_centre(&self, dim: usize, bin: usize) -> f32 {
        let r = self.ranges[dim];
        r.min + (bin as f32 + 0.5) * r.span() / self.n as f32
    }

    /// The value bin `bin` of dimension `dim` decodes to.
    pub fn bin_centre(&self, dim: usize, bin: usize) -> f32 {
        if self.zero_bin[dim] == Some(bin) {
            0.0
        } else {
            self.raw_centre(dim, bin)
        }
    }
}

impl TokenConstraint for BinCodec {
    fn allowed_next(&self, generated: &[u32]) -> Vec<u32> {
        self.grammar.allowed_next(generated)
    }
}

impl ActionCodec for BinCodec {
    fn contract(&self) -> &ActionContract {
        &self.contract
    }

    fn encode(&self, action: Action) -> Vec<u32> {
        let values = action.to_array();
        let mut out: Vec<u32> = self
            .order
            .iter()
            .map(|&d| {
                let lim = self.contract.limits[d];
                self.token_ids[self.bin_of_value(d, values[d].clamp(lim.min, lim.max))]
            })
            .collect();
        out.push(self.contract.end_token_id);
        out
    }

    fn parse(&self, tokens: &[u32]) -> Result<Action, Refusal> {
        let body = answer_body(tokens, DIMS, self.contract.end_token_id, |t| {
            self.bin_of.contains_key(&t)
        })?;
        let mut values = [0.0; DIMS];
        for (&d, t) in self.order.iter().zip(body) {
            values[d] = self.bin_centre(d, self.bin_of[t]);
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
    use crate::action::vocab::fake::FakeVocab;
    use proptest::prelude::*;

    fn codec_with(q: [Interval; DIMS], n_bins: u32) -> BinCodec {
        let req = CodecRequest {
            n_bins,
            ..Default::default()
        };
        let c = ActionContract::build(&FakeVocab::smolvlm_like(), &req, limits(), Some(q)).unwrap();
        BinCodec::new(c).unwrap()
    }

    /// Built once: proptest calls it for every case.
    fn codec() -> &'static BinCodec {
        static C: std::sync::OnceLock<BinCodec> = std::sync::OnceLock::new();
        C.get_or_init(|| codec_with([Interval::new(-0.2, 0.45), Interval::new(-1.0, 1.2)], 256))
    }

    #[test]
    fn ranges_are_widened_by_at_most_a_bin_and_centre_zero() {
        for (q, n) in [
            (Interval::new(-0.2, 0.45), 256),
            (Interval::new(0.0, 0.5), 256),
            (Interval::new(0.1, 0.4), 7),
            (Interval::new(-0.3, -0.05), 256),
            (Interval::new(-1.0, 1.0), 256),
        ] {
            let r = zero_centred(q, n);
            let w = r.span() / n as f32;
            let (lo, hi) = (q.min.min(0.0), q.max.max(0.0));
            assert!(r.min <= lo && r.max >= hi, "{q:?} -> {r:?}");
            let slack = w * 1.0001;
            assert!(
                lo - r.min <= slack && r.max - hi <= slack,
                "{q:?} -> {r:?} widened > a bin"
            );
            let k = (-r.min / w - 0.5).round();
            assert!(
                (-r.min / w - 0.5 - k).abs() < 1e-3,
                "0 not centred: {q:?} -> {r:?}"
            );
        }
    }

    #[test]
    fn zero_decodes_to_exact_zero() {
        let c = codec();
        assert_eq!(c.parse(&c.encode(Action::ZERO)), Ok(Action::ZERO));
    }

    #[test]
    fn answers_are_two_tokens_and_end() {
        let c = codec();
        let t = c.encode(Action::from_array([0.3, -0.7]));
        assert_eq!(t.len(), 3);
        assert_eq!(c.max_tokens(), 3);
        assert!(t[..2].iter().all(|id| (48896..=49151).contains(id)));
        assert_eq!(t[2], 49279);
        // Without the end token the answer parses too (a generator may drop it).
        assert_eq!(c.parse(&t), c.parse(&t[..2]));
    }

    #[test]
    fn an_order_writes_the_dimensions_in_it_and_reads_them_back() {
        let q = [Interval::new(-0.2, 0.45), Interval::new(-1.0, 1.2)];
        let req = |order: &[&str]| CodecRequest {
            n_bins: 64,
            order: order.iter().map(|s| s.to_string()).collect(),
            ..Default::default()
        };
        let build = |order: &[&str]| {
            ActionContract::build(&FakeVocab::smolvlm_like(), &req(order), limits(), Some(q))
        };
        let natural = BinCodec::new(build(&["linear_x", "angular_z"]).unwrap()).unwrap();
        let swapped = build(&["angular_z", "linear_x"]).unwrap();
        assert!(swapped.to_json().contains("\"order\""));
        // The natural order is left out of the JSON: older contracts compare equal.
        assert!(!natural.contract().to_json().contains("\"order\""));
        let swapped = BinCodec::new(swapped).unwrap();
        let a = Action::from_array([0.3, -0.7]);
        let (n, s) = (natural.encode(a), swapped.encode(a));
        assert_eq!((s[0], s[1], s[2]), (n[1], n[0], n[2]));
        assert_eq!(swapped.parse(&s), natural.parse(&n));
        assert_ne!(swapped.parse(&n), natural.parse(&n));
        for bad in [
            &["angular_z", "angular_z"][..],
            &["linear_x"],
            &["linear_x", "yaw"],
        ] {
            let e = build(bad).unwrap_err().to_string();
            assert!(e.contains("exactly once"), "{e}");
        }
        let text = CodecRequest {
            kind: crate::action::CodecKind::Text,
            ..req(&["angular_z", "linear_x"])
        };
        let e = ActionContract::build(&FakeVocab::smolvlm_like(), &text, limits(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("text codec: order"), "{e}");
    }

    #[test]
    fn degenerate_quantiles_fall_back_to_limits() {
        let c = codec_with([Interval::new(0.0, 0.0), Interval::new(-1.0, 1.2)], 256);
        let r = c.ranges[0];
        assert!(r.min <= -0.5 && r.max >= 0.5, "{r:?}");
    }

    #[test]
    fn refusals_are_typed() {
        let c = codec();
        let end = 49279;
        assert!(matches!(
            c.parse(&[48900, 5, end]),
            Err(Refusal::WrongToken { position: 1, id: 5 })
        ));
        assert!(matches!(
            c.parse(&[48900, end]),
            Err(Refusal::WrongCount {
                expected: 2,
                got: 1
            })
        ));
        assert!(matches!(
            c.parse(&[48900, 48901, 48902, end]),
            Err(Refusal::WrongCount {
                expected: 2,
                got: 3
            })
        ));
        assert_eq!(c.decide(&[1, 2]).0, Action::ZERO);
        assert!(c.decide(&[1, 2]).1.is_some());
    }

    #[test]
    fn monotone_in_value_and_bin() {
        let c = codec();
        for d in 0..DIMS {
            let r = c.ranges[d];
            let mut prev_bin = 0;
            for k in 0..=4000 {
                let x = r.min - 0.1 + (r.span() + 0.2) * k as f32 / 4000.0;
                let b = c.bin_of_value(d, x);
                assert!(b >= prev_bin, "bin of {x} went down");
                prev_bin = b;
            }
            let centres: Vec<f32> = (0..c.n).map(|i| c.bin_centre(d, i)).collect();
            assert!(
                centres.windows(2).all(|w| w[0] < w[1]),
                "centres not increasing"
            );
        }
    }

    #[test]
    fn every_masked_answer_parses() {
        let c = codec_with([Interval::new(-0.2, 0.45), Interval::new(-1.0, 1.2)], 16);
        let mut count = 0;
        let first = c.allowed_next(&[]);
        for &a in &first {
            for &b in &c.allowed_next(&[a]) {
                let ends = c.allowed_next(&[a, b]);
                assert_eq!(ends, vec![49279]);
                let t = [a, b, ends[0]];
                assert!(c.allowed_next(&t).is_empty());
                c.parse(&t).unwrap();
                count += 1;
            }
        }
        assert_eq!(count, 16 * 16);
    }

    #[test]
    fn explicit_token_ids_are_honoured() {
        let req = CodecRequest {
            n_bins: 3,
            bin_tokens: BinTokens::Ids(vec![48500, 48400, 48300]),
            ..Default::default()
        };
        let q = [Interval::new(-0.3, 0.3), Interval::new(-1.0, 1.0)];
        let c = ActionContract::build(&FakeVocab::smolvlm_like(), &req, limits(), Some(q))
            .unwrap()
            .codec()
            .unwrap();
        assert_eq!(
            c.encode(Action::from_array([-0.3, 1.0])),
            vec![48500, 48300, 49279]
        );
        assert_eq!(c.allowed_next(&[]), vec![48300, 48400, 48500]);
    }

    #[test]
    fn invalid_contracts_are_refused_not_panicked() {
        let mut c = codec().contract().clone();
        if let CodecSpec::Bins(b) = &mut c.codec {
            b.token_ids.clear();
        }
        let e = BinCodec::new(c).unwrap_err().to_string();
        assert!(e.contains("0 token ids for 256 bins"), "{e}");
    }

    #[test]
    fn ranges_beyond_limits_are_rejected() {
        let req = CodecRequest::default();
        let q = [Interval::new(-0.2, 2.0), Interval::new(-1.0, 1.0)];
        let e = ActionContract::build(&FakeVocab::smolvlm_like(), &req, limits(), Some(q))
            .unwrap_err()
            .to_string();
        assert!(e.contains("linear_x range"), "{e}");
    }

    proptest! {
        #[test]
        fn round_trip_within_half_a_bin(v in -0.2f32..0.45, w in -1.0f32..1.2) {
            let c = codec();
            let a = c.parse(&c.encode(Action::from_array([v, w]))).unwrap();
            for (d, (x, y)) in [v, w].iter().zip(a.to_array()).enumerate() {
                let half = c.bin_width(d) * 0.5;
                prop_assert!((x - y).abs() <= half * 1.001 + 1e-6,
                    "dim {d}: {x} -> {y}, half bin {half}");
            }
        }

        #[test]
        fn parser_never_panics_and_only_accepts_grammar(
            tokens in proptest::collection::vec(
                prop_oneof![48890u32..49160, Just(49279u32), any::<u32>()], 0..6)
        ) {
            let c = codec();
            let masked_ok = tokens.iter().enumerate()
                .all(|(i, _)| c.allowed_next(&tokens[..i]).contains(&tokens[i]));
            let complete = tokens.len() == 3 || (tokens.len() == 2 && masked_ok);
            match c.parse(&tokens) {
                Ok(a) => {
                    prop_assert!(masked_ok && complete, "accepted {tokens:?}");
                    let lim = &c.contract().limits;
                    prop_assert!(a.linear_x >= lim[0].min && a.linear_x <= lim[0].max);
                    prop_assert!(a.angular_z >= lim[1].min && a.angular_z <= lim[1].max);
                }
                Err(_) => prop_assert!(!(masked_ok && complete), "refused {tokens:?}"),
            }
        }
    }
}
