//! Arbitrary text as an export manifest (`NAME-<quant>.manifest.json`). One that loads must
//! load again from its own JSON.
#![no_main]

use libfuzzer_sys::fuzz_target;
use litevla::export::Manifest;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(m) = Manifest::from_json(text, "fuzz.manifest.json") else {
        return;
    };
    let json = serde_json::to_string(&m).unwrap();
    let back = Manifest::from_json(&json, "round trip").expect("own JSON loads");
    assert_eq!(serde_json::to_string(&back).unwrap(), json);
});
