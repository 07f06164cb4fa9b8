//! Arbitrary bytes as the three files `litevla verify` and `run --release` read from outside:
//! a release record (`release.json`), a public key PEM, and a signature (`release.json.sig`).
//! A record that loads must load again from its canonical bytes, cover its own files (and its
//! adapter, when it names one) exactly when its verdict is a pass, and a signature never
//! verifies over bytes it was not made for.
#![no_main]

use ed25519_dalek::{Signer, SigningKey, VerifyingKey};
use libfuzzer_sys::fuzz_target;
use litevla::release::{sign, ReleaseRecord, Verdict};
use std::path::Path;
use std::sync::OnceLock;

const RECORD: &[u8] = b"{\"verdict\": \"pass\"}\n";

fuzz_target!(|data: &[u8]| {
    let origin = Path::new("fuzz/release.json");
    if let Ok(r) = ReleaseRecord::from_json_slice(data, "fuzz/release.json") {
        let json = r.to_json();
        let back = ReleaseRecord::from_json_slice(json.as_bytes(), "round trip")
            .expect("canonical bytes load");
        assert_eq!(back.to_json(), json, "canonical bytes are a fixed point");
        let covers = r.ensure_covers(origin, &r.text, &r.mmproj, r.lora.as_ref());
        assert_eq!(covers.is_ok(), r.verdict == Verdict::Pass);
    }
    if let Ok(pem) = std::str::from_utf8(data) {
        let _ = sign::parse_verifying_key(pem, Path::new("fuzz/key.pub.pem"));
    }
    // The input as a signature file: it verifies over a record only when it is that record's
    // signature by that key. Key and signature are made once, not per input.
    static SIGNED: OnceLock<(VerifyingKey, [u8; 64])> = OnceLock::new();
    let (key, sig) = SIGNED.get_or_init(|| {
        let k = SigningKey::from_bytes(&[7; 32]);
        (k.verifying_key(), k.sign(RECORD).to_bytes())
    });
    let sig_origin = Path::new("fuzz/release.json.sig");
    let ok = sign::check_signature(RECORD, data, key, origin, sig_origin).is_ok();
    assert_eq!(ok, data == sig.as_slice());
    // And the input as a record under a real signature of other bytes.
    let ok = sign::check_signature(data, sig, key, origin, sig_origin).is_ok();
    assert_eq!(ok, data == RECORD);
});
