//! Arbitrary bytes as an importance-matrix file (`export --imatrix`, `validate --sensitivity
//! --imatrix`): GGUF or llama.cpp's legacy `.dat`. A file that loads gives the quantizer one
//! weight per column of every matrix, and a GGUF one reads back as it is written out.
#![no_main]

#[path = "../common/guarded.rs"]
mod guarded;

use libfuzzer_sys::fuzz_target;
use litevla::calibrate::Imatrix;

fuzz_target!(init: guarded::abort_unless_guarded(), |data: &[u8]| {
    let Ok(m) = Imatrix::from_bytes(data, "fuzz.imatrix") else {
        return;
    };
    for ((name, w), e) in m.quantizer_weights().iter().zip(m.entries.values()) {
        assert_eq!(w.len(), e.sums.len(), "{name}");
    }
    if !m.legacy {
        let bytes = m.to_gguf("round trip").expect("a loaded imatrix writes");
        assert_eq!(Imatrix::from_bytes(&bytes, "round trip").unwrap(), m);
    }
});
