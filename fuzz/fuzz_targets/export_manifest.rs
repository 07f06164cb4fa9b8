//! Arbitrary text as an export manifest (`NAME-<quant>.manifest.json`). One that loads must
//! load again from its own JSON.
#![no_main]

use libfuzzer_sys::fuzz_target;
use litevla::artifact::Manifest;

fuzz_target!(|data: &[u8]| {
    let Ok(m) = Manifest::from_json_slice(data, "fuzz.manifest.json") else {
        return;
    };
    let json = serde_json::to_string(&m).unwrap();
    let back = Manifest::from_json_slice(json.as_bytes(), "round trip").expect("own JSON loads");
    assert_eq!(serde_json::to_string(&back).unwrap(), json);
});
