//! Making a contract and its codec: the one place that knows every codec kind, above the
//! contract and the codecs, so neither reaches back to the other.

use super::bins::{self, BinCodec};
use super::codec::ActionCodec;
use super::contract::{ActionContract, CONTRACT_VERSION};
use super::spec::{CodecKind, CodecRequest, CodecSpec, Interval};
use super::text::{self, TextCodec};
use super::vocab::Vocab;
use super::{Action, DIMS};
use crate::{Error, Result};

impl ActionContract {
    /// Builds a contract for `vocab`. `quantiles` are the per-dimension q01/q99 of the training
    /// actions; the bins codec needs them, the text codec ignores them.
    pub fn build(
        vocab: &dyn Vocab,
        request: &CodecRequest,
        limits: [Interval; DIMS],
        quantiles: Option<[Interval; DIMS]>,
    ) -> Result<Self> {
        let end_token_id = vocab.token_to_id(&request.end_token).ok_or_else(|| {
            Error::Contract(format!(
                "end token {:?} is not in the vocabulary",
                request.end_token
            ))
        })?;
        let codec = match request.kind {
            CodecKind::Bins => {
                let q = quantiles.ok_or_else(|| {
                    Error::Contract(
                        "the bins codec needs the q01/q99 action ranges (run `litevla data stats`)"
                            .into(),
                    )
                })?;
                CodecSpec::Bins(bins::spec(vocab, request, &limits, &q)?)
            }
            CodecKind::Text => CodecSpec::Text(text::spec(vocab, request)?),
        };
        let mut contract = ActionContract {
            contract_version: CONTRACT_VERSION,
            action_names: Action::NAMES.iter().map(|s| s.to_string()).collect(),
            units: Action::UNITS.iter().map(|s| s.to_string()).collect(),
            limits: limits.to_vec(),
            clamp_margin: request.clamp_margin,
            end_token: request.end_token.clone(),
            end_token_id,
            token_fingerprint: String::new(),
            codec,
        };
        contract.token_fingerprint = contract.fingerprint(vocab);
        contract.validate()?;
        Ok(contract)
    }

    /// The codec this contract describes.
    pub fn codec(&self) -> Result<Box<dyn ActionCodec + Send + Sync>> {
        Ok(match &self.codec {
            CodecSpec::Bins(_) => Box::new(BinCodec::new(self.clone())?),
            CodecSpec::Text(_) => Box::new(TextCodec::new(self.clone())?),
        })
    }
}
