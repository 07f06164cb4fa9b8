//! The candle reference behind the Policy seam: constrained decoding always yields a parsable
//! action, and a contract made for another vocabulary is refused.

mod common;

use candle_core::Device;
use litevla::action::{ActionContract, CodecKind, CodecRequest, Interval};
use litevla::model::policy::CandlePolicy;
use litevla::model::scaffold::WeightDtype;
use litevla::model::LoadedModel;
use litevla::policy::Policy;
use std::path::Path;

fn tiny(dir: &Path, seed: u64) -> LoadedModel {
    common::model::scaffold_tiny(dir, seed, WeightDtype::F32);
    common::model::load_model(dir)
}

fn limits() -> [Interval; 2] {
    [Interval::new(-0.5, 0.5), Interval::new(-1.5, 1.5)]
}

fn contract(lm: &LoadedModel, kind: CodecKind) -> ActionContract {
    let req = CodecRequest {
        kind,
        ..CodecRequest::default()
    };
    let q = [Interval::new(0.0, 0.5), Interval::new(-1.2, 1.2)];
    ActionContract::build(lm.processor.tokenizer(), &req, limits(), Some(q)).unwrap()
}

fn frame() -> image::RgbImage {
    litevla::model::image::load_frame(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/model/frame_square.png"),
    )
    .unwrap()
}

#[test]
fn random_weights_still_produce_valid_actions_with_both_codecs() {
    let tmp = tempfile::tempdir().unwrap();
    let lm = tiny(&tmp.path().join("m"), 0);
    for kind in [CodecKind::Bins, CodecKind::Text] {
        let c = contract(&lm, kind);
        let lm = LoadedModel::load(tmp.path().join("m").to_str().unwrap(), &Device::Cpu).unwrap();
        let mut p = CandlePolicy::new(lm, &c).unwrap();
        let max = p.codec().max_tokens();
        for instruction in ["drive to the red cube", "stop"] {
            let d = p.act(&frame(), instruction).unwrap();
            assert_eq!(d.refused, None, "{kind:?}: {:?}", d.tokens);
            assert_eq!(
                d.tokens.len(),
                max,
                "{kind:?}: the whole answer incl. end token"
            );
            assert_eq!(*d.tokens.last().unwrap(), c.end_token_id);
            assert_eq!(p.codec().parse(&d.tokens).unwrap(), d.action);
            assert!(d.action.linear_x.abs() <= 0.5 && d.action.angular_z.abs() <= 1.5);
            assert!(d.timings.encode > std::time::Duration::ZERO);
        }
    }
}

#[test]
fn a_contract_for_another_vocabulary_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let tiny_lm = tiny(&tmp.path().join("tiny"), 0);
    // The 256M preset's tokenizer puts the bin block at other ids.
    let tok = litevla::model::scaffold::tokenizer::build_tokenizer(49152).unwrap();
    let q = [Interval::new(0.0, 0.5), Interval::new(-1.2, 1.2)];
    let other = ActionContract::build(&tok, &CodecRequest::default(), limits(), Some(q)).unwrap();
    let err = CandlePolicy::new(tiny_lm, &other)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("contract"), "{err}");
}
