//! The action contract: everything needed to turn tokens into motion, as one JSON document that
//! travels with checkpoints and GGUF files. Two artifacts agree on actions iff their contracts
//! are equal.

use super::refusal::Refusal;
use super::spec::{CodecSpec, Interval};
use super::vocab::Vocab;
use super::{Action, DIMS};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

/// Version of the contract's JSON layout.
pub const CONTRACT_VERSION: u32 = 1;
/// File name of the contract beside a checkpoint.
pub const CONTRACT_FILE: &str = "action_contract.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionContract {
    pub contract_version: u32,
    pub action_names: Vec<String>,
    pub units: Vec<String>,
    /// Velocity limits; every decoded command is clamped into them.
    pub limits: Vec<Interval>,
    /// A decoded value up to this fraction of the limit's span beyond a limit is clamped;
    /// further out the output is refused as out of range.
    pub clamp_margin: f32,
    pub end_token: String,
    pub end_token_id: u32,
    /// sha256 over `"{id}\t{token}\n"` for every id the codec uses, ascending: tells whether a
    /// tokenizer still maps those ids to the same tokens.
    pub token_fingerprint: String,
    pub codec: CodecSpec,
}

impl ActionContract {
    /// Every token id the codec can emit, ascending, end token included.
    pub fn used_token_ids(&self) -> Vec<u32> {
        let mut ids = vec![self.end_token_id];
        match &self.codec {
            CodecSpec::Bins(b) => ids.extend(&b.token_ids),
            CodecSpec::Text(t) => {
                ids.extend([t.plus_id, t.minus_id, t.dot_id, t.separator_id]);
                ids.extend(&t.digit_ids);
            }
        }
        ids.sort_unstable();
        ids
    }

    pub(super) fn fingerprint(&self, vocab: &dyn Vocab) -> String {
        let mut h = Sha256::new();
        for id in self.used_token_ids() {
            let tok = vocab.id_to_token(id).unwrap_or_default();
            h.update(format!("{id}\t{tok}\n").as_bytes());
        }
        format!("{:x}", h.finalize())
    }

    /// Checks that `vocab` maps the codec's ids to the tokens the contract was built with.
    pub fn verify_vocab(&self, vocab: &dyn Vocab) -> Result<()> {
        let got = self.fingerprint(vocab);
        if got != self.token_fingerprint {
            return Err(Error::Contract(format!(
                "the tokenizer maps the action token ids differently than the one the contract \
                 was built with (fingerprint {} vs {})",
                &got[..12],
                &self.token_fingerprint[..self.token_fingerprint.len().min(12)]
            )));
        }
        Ok(())
    }

    /// Internal consistency: everything a codec relies on.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Contract(m));
        if self.contract_version != CONTRACT_VERSION {
            return bad(format!(
                "contract version {} is not supported (this build reads {CONTRACT_VERSION})",
                self.contract_version
            ));
        }
        if self.action_names != Action::NAMES || self.units != Action::UNITS {
            return bad(format!(
                "action dimensions {:?} in {:?} do not match this build's {:?} in {:?}",
                self.action_names,
                self.units,
                Action::NAMES,
                Action::UNITS
            ));
        }
        if self.limits.len() != DIMS || !self.limits.iter().all(Interval::is_valid) {
            return bad(format!(
                "limits {:?} must be {DIMS} intervals with min < max",
                self.limits
            ));
        }
        if !(self.clamp_margin.is_finite() && self.clamp_margin >= 0.0) {
            return bad(format!("clamp_margin {} must be >= 0", self.clamp_margin));
        }
        let ids = self.used_token_ids();
        if ids.windows(2).any(|w| w[0] == w[1]) {
            return bad("the codec's token ids (end token included) must be distinct".into());
        }
        match &self.codec {
            CodecSpec::Bins(b) => b.check(&self.limits, self.clamp_margin),
            CodecSpec::Text(t) => t.check(&self.limits),
        }
        .map_err(Error::Contract)
    }

    /// The smallest step the codec can express per dimension, in physical units (a bin's width,
    /// or the text codec's last decimal): the unit of "errors in bins".
    pub fn resolution(&self) -> [f32; DIMS] {
        match &self.codec {
            CodecSpec::Bins(b) => std::array::from_fn(|d| b.ranges[d].span() / b.n_bins as f32),
            CodecSpec::Text(t) => [10f32.powi(-(t.decimals as i32)); DIMS],
        }
    }

    /// Turns decoded values into a command: within the limits as is, within the clamp margin
    /// clamped, further out refused.
    pub fn apply_limits(&self, values: [f32; DIMS]) -> Result<Action, Refusal> {
        let mut out = [0.0; DIMS];
        for (d, (&v, lim)) in values.iter().zip(&self.limits).enumerate() {
            let margin = self.clamp_margin * lim.span();
            let (lo, hi) = (lim.min - margin, lim.max + margin);
            if !(lo..=hi).contains(&v) {
                return Err(Refusal::OutOfRange {
                    dim: Action::NAMES[d],
                    value: v,
                    min: lo,
                    max: hi,
                });
            }
            out[d] = v.clamp(lim.min, lim.max);
        }
        Ok(Action::from_array(out))
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("contract serializes")
    }

    pub fn from_json(text: &str, origin: &str) -> Result<Self> {
        let c: ActionContract = serde_json::from_str(text)
            .map_err(|e| Error::Contract(format!("{origin}: not a valid action contract: {e}")))?;
        c.validate()
            .map_err(|e| Error::Contract(format!("{origin}: {e}")))?;
        Ok(c)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_text(path)?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// Loads `path` and checks its token ids against the checkpoint tokenizer at `tokenizer`.
    pub fn load_for_tokenizer(path: &Path, tokenizer: &Path) -> Result<Self> {
        let c = Self::load(path)?;
        let tok = tokenizers::Tokenizer::from_file(tokenizer).map_err(|e| Error::Tokenizer {
            path: tokenizer.display().to_string(),
            msg: e.to_string(),
        })?;
        c.verify_vocab(&tok)?;
        Ok(c)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        crate::fsutil::write_atomic(path, self.to_json().as_bytes())
    }

    /// Field-by-field differences, as `path: ours != theirs` lines; empty when equal.
    pub fn diff(&self, other: &ActionContract) -> Vec<String> {
        let a = serde_json::to_value(self).expect("contract serializes");
        let b = serde_json::to_value(other).expect("contract serializes");
        let mut out = Vec::new();
        json_diff("", &a, &b, &mut out);
        out
    }

    /// Errors unless `other` (read from `what`) is the same contract, listing what differs.
    pub fn ensure_same(&self, other: &ActionContract, what: &str) -> Result<()> {
        let diff = self.diff(other);
        if diff.is_empty() {
            return Ok(());
        }
        Err(Error::Contract(format!(
            "action contract of {what} differs:\n  {}",
            diff.join("\n  ")
        )))
    }
}

/// Lists differing leaves of two JSON values. Arrays of equal length are compared element by
/// element so a changed bin range names its index.
fn json_diff(path: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    let child = |k: &str| {
        if path.is_empty() {
            k.to_string()
        } else {
            format!("{path}.{k}")
        }
    };
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                let null = Value::Null;
                json_diff(
                    &child(k),
                    x.get(k).unwrap_or(&null),
                    y.get(k).unwrap_or(&null),
                    out,
                );
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                json_diff(&format!("{path}[{i}]"), p, q, out);
            }
        }
        _ if a != b => {
            let show = |v: &Value| {
                let s = v.to_string();
                if s.len() > 80 {
                    format!("{}…", &s[..80])
                } else {
                    s
                }
            };
            out.push(format!("{path}: {} != {}", show(a), show(b)));
        }
        _ => {}
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::action::spec::{CodecKind, CodecRequest};
    use crate::action::vocab::fake::FakeVocab;

    pub(crate) fn limits() -> [Interval; DIMS] {
        [Interval::new(-0.5, 0.5), Interval::new(-1.5, 1.5)]
    }

    fn bins_contract() -> ActionContract {
        let q = [Interval::new(-0.2, 0.45), Interval::new(-1.0, 1.2)];
        ActionContract::build(
            &FakeVocab::smolvlm_like(),
            &CodecRequest::default(),
            limits(),
            Some(q),
        )
        .unwrap()
    }

    #[test]
    fn default_bins_block_is_the_256_ids_below_global_img() {
        let c = bins_contract();
        let CodecSpec::Bins(b) = &c.codec else {
            panic!("bins expected")
        };
        assert_eq!(b.token_ids, (48896..=49151).collect::<Vec<u32>>());
        assert_eq!(c.end_token_id, 49279);
    }

    #[test]
    fn json_round_trip_is_lossless() {
        let c = bins_contract();
        let back = ActionContract::from_json(&c.to_json(), "test").unwrap();
        assert_eq!(back, c);
        assert!(c.diff(&back).is_empty());
        c.ensure_same(&back, "copy").unwrap();
    }

    #[test]
    fn diff_names_the_changed_field() {
        let c = bins_contract();
        let mut other = c.clone();
        if let CodecSpec::Bins(b) = &mut other.codec {
            b.ranges[1].max = 9.0;
        }
        other.end_token_id = 2;
        let e = c.ensure_same(&other, "model.gguf").unwrap_err().to_string();
        assert!(e.contains("model.gguf"), "{e}");
        assert!(e.contains("codec.ranges[1].max"), "{e}");
        assert!(e.contains("end_token_id: 49279 != 2"), "{e}");
    }

    #[test]
    fn kinds_differ_in_diff() {
        let v = FakeVocab::smolvlm_like();
        let text = ActionContract::build(
            &v,
            &CodecRequest {
                kind: CodecKind::Text,
                ..Default::default()
            },
            limits(),
            None,
        )
        .unwrap();
        let d = bins_contract().diff(&text);
        assert!(d.iter().any(|l| l.starts_with("codec.kind")), "{d:?}");
    }

    #[test]
    fn unknown_version_and_fields_are_rejected() {
        let c = bins_contract();
        let mut v: serde_json::Value = serde_json::from_str(&c.to_json()).unwrap();
        v["contract_version"] = 7.into();
        let e = ActionContract::from_json(&v.to_string(), "x.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("contract version 7"), "{e}");
        let mut v: serde_json::Value = serde_json::from_str(&c.to_json()).unwrap();
        v["surprise"] = 1.into();
        let e = ActionContract::from_json(&v.to_string(), "x.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("surprise"), "{e}");
    }

    #[test]
    fn bins_need_quantiles_and_known_tokens() {
        let v = FakeVocab::smolvlm_like();
        let e = ActionContract::build(&v, &CodecRequest::default(), limits(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("data stats"), "{e}");
        let req = CodecRequest {
            end_token: "<nope>".into(),
            ..Default::default()
        };
        let e = ActionContract::build(&v, &req, limits(), Some(limits()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("<nope>"), "{e}");
    }

    #[test]
    fn verify_vocab_detects_another_tokenizer() {
        let c = bins_contract();
        c.verify_vocab(&FakeVocab::smolvlm_like()).unwrap();
        let mut pairs: Vec<(String, u32)> = (48896..49152).map(|i| (format!("m{i}"), i)).collect();
        pairs.push(("<end_of_utterance>".into(), 49279));
        let e = c
            .verify_vocab(&FakeVocab::from_pairs(pairs))
            .unwrap_err()
            .to_string();
        assert!(e.contains("differently"), "{e}");
    }

    #[test]
    fn apply_limits_clamps_within_margin_and_refuses_beyond() {
        let c = bins_contract();
        // margin = 0.1 * span: 0.1 m/s for linear, 0.3 rad/s for angular.
        let a = c.apply_limits([0.55, -1.7]).unwrap();
        assert_eq!(a, Action::from_array([0.5, -1.5]));
        let r = c.apply_limits([0.61, 0.0]).unwrap_err();
        assert!(
            matches!(
                r,
                Refusal::OutOfRange {
                    dim: "linear_x",
                    ..
                }
            ),
            "{r}"
        );
    }

    /// The committed fuzz seeds (`fuzz/seeds/action_contract`) stay valid contracts.
    #[test]
    fn fuzz_seeds_load() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/action_contract");
        let files: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert!(files.len() >= 3, "{}", dir.display());
        for f in files {
            let c = ActionContract::load(&f.unwrap().path()).unwrap();
            c.codec().unwrap();
        }
    }
}
