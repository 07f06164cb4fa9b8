//! libFuzzer's panic hook aborts on every panic, also those a third-party reader raises inside
//! `litevla::error::catch_panic` (candle's GGUF header, the parquet crate), which come back as
//! errors naming the file: those would stop a run at the first malformed header or footer. This
//! hook prints each such panic site once and aborts on every other panic.

use std::collections::HashSet;
use std::sync::Mutex;

static SEEN: Mutex<Option<HashSet<String>>> = Mutex::new(None);

pub fn abort_unless_guarded() {
    let abort = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !litevla::error::panic_is_guarded() {
            return abort(info);
        }
        let site = info.location().map(|l| l.to_string()).unwrap_or_default();
        if SEEN.lock().unwrap().get_or_insert_default().insert(site) {
            eprintln!("guarded panic in a third-party reader (an error, not a crash): {info}");
        }
    }));
}
