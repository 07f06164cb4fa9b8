//! Arbitrary bytes as a GGUF file through the reader `export::tensor_table` / `tensor_types`
//! use (candle's `gguf_file::Content::read`), then what we take from it: each tensor's type and
//! shape, and the action contract in `litevla.contract.json`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use litevla::action::ActionContract;
use litevla::export::{read_gguf, tensor_rows};
use litevla::runtime::llama::CONTRACT_KEY;

fuzz_target!(|data: &[u8]| {
    let Ok(c) = read_gguf(&mut std::io::Cursor::new(data), "fuzz.gguf") else {
        return;
    };
    let rows = tensor_rows(&c);
    assert_eq!(rows.len(), c.tensor_infos.len());
    if let Some(Ok(json)) = c.metadata.get(CONTRACT_KEY).map(|v| v.to_string()) {
        let _ = ActionContract::from_json(json, "fuzz.gguf");
    }
});
