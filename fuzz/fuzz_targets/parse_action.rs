//! Arbitrary token sequences into both codecs' parsers and masks.
#![no_main]

use libfuzzer_sys::fuzz_target;
use litevla::action::{ActionCodec, ActionContract, CodecKind, CodecRequest, Interval, Vocab};
use std::sync::LazyLock;

/// SmolVLM-shaped ids: ASCII characters at their byte, `<global-img>` at 49152,
/// `<end_of_utterance>` at 49279, filler tokens in between.
struct SmolLikeVocab;

impl Vocab for SmolLikeVocab {
    fn token_to_id(&self, token: &str) -> Option<u32> {
        match token {
            "<global-img>" => Some(49152),
            "<end_of_utterance>" => Some(49279),
            t if t.len() == 1 && t.as_bytes()[0].is_ascii_graphic() => Some(t.as_bytes()[0] as u32),
            _ => None,
        }
    }
    fn id_to_token(&self, id: u32) -> Option<String> {
        match id {
            33..=126 => Some((id as u8 as char).to_string()),
            49152 => Some("<global-img>".into()),
            49279 => Some("<end_of_utterance>".into()),
            200..=49151 => Some(format!("merge{id}")),
            _ => None,
        }
    }
}

static CODECS: LazyLock<Vec<Box<dyn ActionCodec + Send + Sync>>> = LazyLock::new(|| {
    let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.5, 1.5)];
    let q = [Interval::new(-0.2, 0.45), Interval::new(-1.0, 1.2)];
    [CodecKind::Bins, CodecKind::Text]
        .into_iter()
        .map(|kind| {
            let req = CodecRequest {
                kind,
                ..Default::default()
            };
            ActionContract::build(&SmolLikeVocab, &req, limits, Some(q))
                .and_then(|c| c.codec())
                .expect("codec builds")
        })
        .collect()
});

fuzz_target!(|data: &[u8]| {
    // Two bytes per token: high bit set -> near the bin block and end token, else ASCII.
    let tokens: Vec<u32> = data
        .chunks(2)
        .map(|c| {
            let v = u16::from_le_bytes([c[0], *c.get(1).unwrap_or(&0)]) as u32;
            if v & 0x8000 != 0 {
                48_890 + v % 400
            } else {
                v % 128
            }
        })
        .collect();
    for codec in CODECS.iter() {
        let _ = codec.allowed_next(&tokens);
        if let Ok(a) = codec.parse(&tokens) {
            let lim = &codec.contract().limits;
            assert!((lim[0].min..=lim[0].max).contains(&a.linear_x), "{a:?}");
            assert!((lim[1].min..=lim[1].max).contains(&a.angular_z), "{a:?}");
            codec
                .parse(&codec.encode(a))
                .expect("re-encoded answer parses");
        }
        let (action, refusal) = codec.decide(&tokens);
        if refusal.is_some() {
            assert_eq!(action, litevla::action::Action::ZERO);
        }
    }
});
