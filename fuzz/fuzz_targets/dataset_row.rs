//! Arbitrary text as one `frames.jsonl` line. A line that parses must have no problems left and
//! survive the writer's JSON shape: written back and parsed again, it is the same row.
#![no_main]

use libfuzzer_sys::fuzz_target;
use litevla::action::Interval;
use litevla::data::record::{parse_line, LineOut};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.5, 1.5)];
    for lim in [None, Some(&limits)] {
        let Ok(row) = parse_line(text, 7, lim) else {
            continue;
        };
        assert!(row.record.problems(lim).is_empty(), "{row:?}");
        let r = &row.record;
        let line = serde_json::to_string(&LineOut {
            episode: r.episode,
            step: r.step,
            image: &row.image,
            instruction: &r.instruction,
            action: r.action.to_array(),
            done: r.done,
        })
        .unwrap();
        let again = parse_line(&line, 7, lim).unwrap_or_else(|e| panic!("{line}: {e:?}"));
        assert_eq!(again, row, "{line}");
    }
});
