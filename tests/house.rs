//! The shape of `src/` (docs/architecture.md), kept true: each top-level module (a room) names
//! only rooms on lower floors, so a stage never reaches up into one that uses it (the trainer
//! into the gate's runtime, the data layer into the charts), read from the source text (every
//! `crate::room` path outside comments and strings, `use crate::{..}` groups included); and a
//! file over 800 lines says why on its first line.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Floor of each room, lowest first; a room may import only rooms on lower floors.
const FLOORS: &[(&str, u32)] = &[
    ("error", 0),
    ("fsutil", 1),
    ("progress", 1),
    ("stats", 1),
    ("subprocess", 1),
    ("llama_backend", 1),
    ("action", 2),
    ("artifact", 3),
    ("policy", 3),
    ("thresholds", 3),
    ("data", 4),
    ("release", 4),
    ("model", 5),
    ("report", 5),
    ("export", 6),
    ("ros", 6),
    ("sim", 6),
    ("import", 7),
    ("runtime", 7),
    ("train", 7),
    ("calibrate", 8),
    ("pretrain", 8),
    ("torch", 8),
    ("validate", 8),
    ("demo", 9),
    ("cli", 10),
    ("main", 11),
    ("lib", 11),
];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The code of `text` without comments or string literals (so a doc comment that mentions
/// `crate::x` is no arrow).
fn code_only(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let b = text.as_bytes();
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            b'/' if b.get(i + 1) == Some(&b'/') => {
                while i < b.len() && b[i] != b'\n' {
                    i += 1;
                }
            }
            b'/' if b.get(i + 1) == Some(&b'*') => {
                i += 2;
                while i + 1 < b.len() && !(b[i] == b'*' && b[i + 1] == b'/') {
                    i += 1;
                }
                i += 2;
            }
            b'"' => {
                // Raw strings (r"..", r#".."#) hold no escapes; the scan below only needs to
                // find the closing quote, which a `\"` in a raw string cannot be.
                let raw = i > 0 && (b[i - 1] == b'r' || b[i - 1] == b'#');
                i += 1;
                while i < b.len() && b[i] != b'"' {
                    if b[i] == b'\\' && !raw {
                        i += 1;
                    }
                    i += 1;
                }
                i += 1;
                out.push_str("\"\"");
            }
            b'\'' if b.get(i + 2) == Some(&b'\'') || b.get(i + 1) == Some(&b'\\') => {
                // A char literal ('"', '\n'); a lifetime ('a) has no closing quote here.
                i += 1;
                while i < b.len() && b[i] != b'\'' {
                    if b[i] == b'\\' {
                        i += 1;
                    }
                    i += 1;
                }
                i += 1;
            }
            c => {
                out.push(c as char);
                i += 1;
            }
        }
    }
    out
}

/// The rooms `code` names through `crate::`.
fn named_rooms(code: &str) -> BTreeSet<String> {
    let mut rooms = BTreeSet::new();
    let mut rest = code;
    while let Some(at) = rest.find("crate::") {
        let before = rest[..at].chars().last();
        rest = &rest[at + "crate::".len()..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue; // `mycrate::`, not `crate::`
        }
        if let Some(group) = rest.strip_prefix('{') {
            // `crate::{a, b::c, Error}`: the first name of every top-level item.
            let mut depth = 0;
            let mut item = String::new();
            for c in group.chars() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        rooms.insert(first_name(&item));
                        item.clear();
                        continue;
                    }
                    _ => {}
                }
                if depth == 0 {
                    item.push(c);
                }
            }
            rooms.insert(first_name(&item));
        } else {
            rooms.insert(first_name(rest));
        }
    }
    rooms.remove("");
    rooms
        .into_iter()
        // `crate::Error` / `crate::Result` are the error room's, re-exported at the root.
        .map(|r| match r.as_str() {
            "Error" | "Result" => "error".to_string(),
            _ => r,
        })
        .collect()
}

fn first_name(s: &str) -> String {
    s.trim_start()
        .chars()
        .take_while(|c| c.is_alphanumeric() || *c == '_')
        .collect()
}

#[test]
fn no_room_imports_a_room_on_its_floor_or_above() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let floors: BTreeMap<&str, u32> = FLOORS.iter().copied().collect();
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut wrong = Vec::new();
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let room = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        let Some(&floor) = floors.get(room.as_str()) else {
            wrong.push(format!(
                "{}: room `{room}` has no floor in tests/layering.rs (and docs/architecture.md)",
                rel.display()
            ));
            continue;
        };
        let text = std::fs::read_to_string(f).unwrap();
        for other in named_rooms(&code_only(&text)) {
            if other == room {
                continue;
            }
            match floors.get(other.as_str()) {
                Some(&o) if o < floor => {}
                Some(&o) => wrong.push(format!(
                    "{}: `{room}` (floor {floor}) imports `{other}` (floor {o})",
                    rel.display()
                )),
                None => wrong.push(format!(
                    "{}: names `crate::{other}`, which has no floor",
                    rel.display()
                )),
            }
        }
    }
    assert!(wrong.is_empty(), "arrows up:\n{}", wrong.join("\n"));
}

#[test]
fn the_reader_sees_through_comments_strings_and_groups() {
    let code = code_only(
        "use crate::{action::Action, data::{Dataset, Split}, Error};\n\
         /// see `crate::demo`\n// crate::cli\nlet s = \"crate::ros\"; let c = '\"';\n\
         fn f<'a>() { crate::model::x(); mycrate::train::y(); }",
    );
    let got: Vec<String> = named_rooms(&code).into_iter().collect();
    assert_eq!(got, ["action", "data", "error", "model"]);
}

/// Files longer than this say why on their first line (`// Long file: REASON`).
const LONG: usize = 800;

#[test]
fn a_long_file_says_why_on_its_first_line() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let unexplained: Vec<String> = files
        .iter()
        .filter_map(|f| {
            let text = std::fs::read_to_string(f).unwrap();
            let n = text.lines().count();
            let first = text.lines().next().unwrap_or("");
            let why = first
                .strip_prefix("// Long file: ")
                .is_some_and(|r| r.trim().len() >= 20);
            (n > LONG && !why).then(|| {
                let rel = f.strip_prefix(&src).unwrap();
                format!("src/{} ({n} lines)", rel.display())
            })
        })
        .collect();
    assert!(
        unexplained.is_empty(),
        "over {LONG} lines without `// Long file: REASON` on the first line:\n{}",
        unexplained.join("\n")
    );
}
