//! Arbitrary bytes as the three files `litevla verify` and `run --release` read from outside:
//! a release record (`release.json`), a public key PEM, and a signature (`release.json.sig`).
//! A record that loads must load again from its canonical bytes, cover its own files exactly
//! when its verdict is a pass, and a signature never verifies over bytes it was not made for.
#![no_main]

use ed25519_dalek::{Signer, SigningKey};
use libfuzzer_sys::fuzz_target;
use litevla::release::{sign, ReleaseRecord, Verdict};
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let origin = Path::new("fuzz/release.json");
    if let Ok(r) = ReleaseRecord::from_json_slice(data, "fuzz/release.json") {
        let json = r.to_json();
        let back = ReleaseRecord::from_json_slice(json.as_bytes(), "round trip")
            .expect("canonical bytes load");
        assert_eq!(back.to_json(), json, "canonical bytes are a fixed point");
        let covers = r.ensure_covers(origin, &r.text, &r.mmproj);
        assert_eq!(covers.is_ok(), r.verdict == Verdict::Pass);
    }
    if let Ok(pem) = std::str::from_utf8(data) {
        let _ = sign::parse_verifying_key(pem, Path::new("fuzz/key.pub.pem"));
    }
    // The input as a signature file: it verifies over a record only when it is that record's
    // signature by that key.
    let key = SigningKey::from_bytes(&[7; 32]);
    let record = b"{\"verdict\": \"pass\"}\n";
    let sig_origin = Path::new("fuzz/release.json.sig");
    let ok = sign::check_signature(record, data, &key.verifying_key(), origin, sig_origin).is_ok();
    assert_eq!(ok, data == key.sign(record).to_bytes().as_slice());
    // And the input as a record under a real signature of other bytes.
    let sig = key.sign(record).to_bytes();
    let ok = sign::check_signature(data, &sig, &key.verifying_key(), origin, sig_origin).is_ok();
    assert_eq!(ok, data == record.as_slice());
});
