//! Arbitrary bytes as a GGUF file through the reader `export::tensor_table` / `tensor_types`
//! use (`export::read_gguf`: candle's `gguf_file::Content::read`), then what we take from it:
//! the tensor table, and the action contract in `litevla.contract.json`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use litevla::action::ActionContract;
use litevla::export::{read_gguf, tensor_rows};
use litevla::runtime::llama::CONTRACT_KEY;
use std::cell::Cell;
use std::collections::HashSet;
use std::sync::{Mutex, Once};

thread_local!(static IN_READER: Cell<bool> = const { Cell::new(false) });
static HOOK: Once = Once::new();
static SEEN: Mutex<Option<HashSet<String>>> = Mutex::new(None);

fuzz_target!(|data: &[u8]| {
    // `read_gguf` turns a panic inside candle's reader into an error (candle 0.11.1 divides by
    // a zero `general.alignment`). libFuzzer's hook would abort before that catch, so inside
    // the reader each distinct panic site is only printed once; anywhere else it is a crash.
    HOOK.call_once(|| {
        let libfuzzer_hook = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !IN_READER.get() {
                return libfuzzer_hook(info);
            }
            let site = info.location().map(|l| l.to_string()).unwrap_or_default();
            if SEEN.lock().unwrap().get_or_insert_default().insert(site) {
                eprintln!("gguf_metadata: guarded panic in the reader: {info}");
            }
        }));
    });
    IN_READER.set(true);
    let read = read_gguf(&mut std::io::Cursor::new(data), "fuzz.gguf");
    IN_READER.set(false);
    let Ok(c) = read else {
        return;
    };
    let rows = tensor_rows(&c);
    assert_eq!(rows.len(), c.tensor_infos.len());
    if let Some(Ok(json)) = c.metadata.get(CONTRACT_KEY).map(|v| v.to_string()) {
        let _ = ActionContract::from_json(json, "fuzz.gguf");
    }
});
