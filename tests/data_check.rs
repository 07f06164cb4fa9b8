//! `data check`: one test per kind of bad input, each naming file and line.

mod common;

use common::*;
use indicatif::ProgressBar;
use litevla::data::{check, ActionStats, Dataset, Problem, ProblemKind, Split};
use std::path::{Path, PathBuf};

fn dataset() -> (tempfile::TempDir, PathBuf) {
    let t = tempfile::tempdir().unwrap();
    let d = write_dataset(&t.path().join("ds"), 2, 3);
    (t, d)
}

fn problems(dir: &Path) -> Vec<Problem> {
    check(dir, &ProgressBar::hidden()).problems
}

/// Asserts the report is exactly one problem at `file`:`line` matching `pred`.
fn expect_one(dir: &Path, file: &str, line: Option<usize>, pred: impl Fn(&ProblemKind) -> bool) {
    let p = problems(dir);
    assert_eq!(p.len(), 1, "{p:#?}");
    assert_eq!(p[0].file, Path::new(file), "{}", p[0]);
    assert_eq!(p[0].line, line, "{}", p[0]);
    assert!(pred(&p[0].kind), "unexpected {}", p[0]);
}

#[test]
fn good_dataset_has_no_problems_and_a_summary() {
    let (_t, d) = dataset();
    let r = check(&d, &ProgressBar::hidden());
    assert!(r.is_ok(), "{:#?}", r.problems);
    let s = &r.summary;
    assert_eq!((s.episodes, s.frames, s.instructions), (2, 6, 2));
    assert_eq!(s.train_episodes + s.val_episodes, 2);
    assert_eq!(s.train_frames + s.val_frames, 6);
    assert_eq!(s.action_max[0], 0.2);
    assert_eq!(s.action_min[1], -0.2);
    let table = s.to_string();
    assert!(
        table.contains("episodes") && table.contains("angular_z"),
        "{table}"
    );
}

#[test]
fn missing_image() {
    let (_t, d) = dataset();
    std::fs::remove_file(d.join("images/000000/000001.png")).unwrap();
    expect_one(&d, "frames.jsonl", Some(2), |k| {
        matches!(k, ProblemKind::MissingImage(_))
    });
}

#[test]
fn unreadable_image() {
    let (_t, d) = dataset();
    std::fs::write(
        d.join("images/000001/000002.png"),
        b"\x89PNG\r\n\x1a\nbroken",
    )
    .unwrap();
    expect_one(&d, "frames.jsonl", Some(6), |k| {
        matches!(k, ProblemKind::UnreadableImage { .. })
    });
}

#[test]
fn truncated_image() {
    let (_t, d) = dataset();
    let p = d.join("images/000000/000000.png");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    expect_one(&d, "frames.jsonl", Some(1), |k| {
        matches!(k, ProblemKind::UnreadableImage { .. })
    });
}

#[test]
fn wrong_image_mode() {
    let (_t, d) = dataset();
    image::RgbaImage::new(W, H)
        .save(d.join("images/000000/000002.png"))
        .unwrap();
    expect_one(
        &d,
        "frames.jsonl",
        Some(3),
        |k| matches!(k, ProblemKind::WrongImageMode { mode, .. } if mode == "Rgba8"),
    );
}

#[test]
fn wrong_image_size() {
    let (_t, d) = dataset();
    image::RgbImage::new(W + 1, H)
        .save(d.join("images/000001/000000.png"))
        .unwrap();
    expect_one(&d, "frames.jsonl", Some(4), |k| {
        matches!(k, ProblemKind::WrongImageSize { width: 9, .. })
    });
}

#[test]
fn nan_action() {
    let (_t, d) = dataset();
    set_line(
        &d,
        2,
        &line(&d, 2).replace("\"action\":[0.1,", "\"action\":[NaN,"),
    );
    expect_one(&d, "frames.jsonl", Some(2), |k| {
        *k == ProblemKind::NonFiniteLiteral
    });
}

#[test]
fn infinite_action() {
    let (_t, d) = dataset();
    set_line(
        &d,
        2,
        &line(&d, 2).replace("\"action\":[0.1,", "\"action\":[1e39,"),
    );
    expect_one(&d, "frames.jsonl", Some(2), |k| {
        matches!(
            k,
            ProblemKind::NonFinite {
                dim: "linear_x",
                ..
            }
        )
    });
}

#[test]
fn out_of_range_action() {
    let (_t, d) = dataset();
    set_line(&d, 5, &line(&d, 5).replace(",-0.2]", ",-1.2]"));
    expect_one(&d, "frames.jsonl", Some(5), |k| {
        matches!(
            k,
            ProblemKind::OutOfRange {
                dim: "angular_z",
                ..
            }
        )
    });
}

#[test]
fn missing_field() {
    let (_t, d) = dataset();
    let l = line(&d, 1);
    let start = l.find("\"instruction\"").unwrap();
    let end = l[start..].find(",\"action\"").unwrap() + start + 1;
    set_line(&d, 1, &format!("{}{}", &l[..start], &l[end..]));
    expect_one(&d, "frames.jsonl", Some(1), |k| {
        *k == ProblemKind::MissingField("instruction")
    });
}

#[test]
fn wrong_field_type() {
    let (_t, d) = dataset();
    set_line(&d, 3, &line(&d, 3).replace("\"step\":2", "\"step\":\"2\""));
    expect_one(&d, "frames.jsonl", Some(3), |k| {
        matches!(k, ProblemKind::WrongType { field: "step", .. })
    });
}

#[test]
fn unknown_field() {
    let (_t, d) = dataset();
    set_line(&d, 3, &line(&d, 3).replace("{", "{\"reward\":1,"));
    expect_one(&d, "frames.jsonl", Some(3), |k| {
        *k == ProblemKind::UnknownField("reward".into())
    });
}

#[test]
fn wrong_action_length() {
    let (_t, d) = dataset();
    set_line(
        &d,
        1,
        &line(&d, 1).replace("\"action\":[0.0,", "\"action\":[0.0,0.0,"),
    );
    expect_one(&d, "frames.jsonl", Some(1), |k| {
        *k == ProblemKind::ActionLength {
            expected: 2,
            got: 3,
        }
    });
}

#[test]
fn invalid_json_line() {
    let (_t, d) = dataset();
    set_line(&d, 4, "{\"episode\":1,");
    let p = problems(&d);
    assert_eq!(p.len(), 1, "{p:#?}");
    assert_eq!(p[0].line, Some(4));
    assert!(matches!(p[0].kind, ProblemKind::InvalidJson(_)));
}

#[test]
fn empty_instruction() {
    let (_t, d) = dataset();
    set_line(&d, 6, &line(&d, 6).replace("drive to target 1", "  "));
    expect_one(&d, "frames.jsonl", Some(6), |k| {
        *k == ProblemKind::EmptyInstruction
    });
}

#[test]
fn image_path_outside_dataset() {
    let (_t, d) = dataset();
    set_line(
        &d,
        2,
        &line(&d, 2).replace("images/000000/000001.png", "../x.png"),
    );
    expect_one(&d, "frames.jsonl", Some(2), |k| {
        matches!(k, ProblemKind::BadImagePath(_))
    });
}

#[test]
fn duplicate_step() {
    let (_t, d) = dataset();
    set_line(&d, 3, &line(&d, 2).replace("\"done\":true", ""));
    expect_one(&d, "frames.jsonl", Some(3), |k| {
        *k == ProblemKind::DuplicateStep {
            episode: 0,
            step: 1,
            first_line: 2,
        }
    });
}

#[test]
fn step_gap() {
    let (_t, d) = dataset();
    set_line(
        &d,
        5,
        &line(&d, 5)
            .replace("\"step\":1", "\"step\":4")
            .replace("000001.png", "000004.png"),
    );
    std::fs::copy(
        d.join("images/000001/000001.png"),
        d.join("images/000001/000004.png"),
    )
    .unwrap();
    let p = problems(&d);
    // The gap, and then step 2 arriving after step 4.
    assert!(
        p.iter().any(|p| p.line == Some(5)
            && p.kind
                == ProblemKind::StepOrder {
                    episode: 1,
                    step: 4,
                    expected: 1
                }),
        "{p:#?}"
    );
}

#[test]
fn episode_not_contiguous() {
    let t = tempfile::tempdir().unwrap();
    let d = write_dataset(&t.path().join("ds"), 2, 2);
    // Swap the last row of episode 0 behind episode 1.
    let (l2, l3, l4) = (line(&d, 2), line(&d, 3), line(&d, 4));
    set_line(&d, 2, &l3);
    set_line(&d, 3, &l4);
    set_line(&d, 4, &l2);
    let p = problems(&d);
    assert!(
        p.iter()
            .any(|p| p.line == Some(4) && p.kind == ProblemKind::EpisodeNotContiguous(0)),
        "{p:#?}"
    );
}

#[test]
fn step_after_done() {
    let (_t, d) = dataset();
    set_line(&d, 2, &line(&d, 2).replace("}", ",\"done\":true}"));
    expect_one(&d, "frames.jsonl", Some(3), |k| {
        *k == ProblemKind::AfterDone {
            episode: 0,
            step: 2,
        }
    });
}

#[test]
fn unknown_schema_version() {
    let (_t, d) = dataset();
    let p = d.join("dataset.json");
    let m = std::fs::read_to_string(&p).unwrap();
    std::fs::write(
        &p,
        m.replace("\"schema_version\": 1", "\"schema_version\": 2"),
    )
    .unwrap();
    expect_one(
        &d,
        "dataset.json",
        None,
        |k| matches!(k, ProblemKind::Manifest(m) if m.contains("unknown schema_version 2")),
    );
}

#[test]
fn missing_manifest() {
    let (_t, d) = dataset();
    std::fs::remove_file(d.join("dataset.json")).unwrap();
    expect_one(&d, "dataset.json", None, |k| *k == ProblemKind::MissingFile);
}

#[test]
fn missing_frames() {
    let (_t, d) = dataset();
    std::fs::remove_file(d.join("frames.jsonl")).unwrap();
    let p = problems(&d);
    assert!(p
        .iter()
        .any(|p| p.file == Path::new("frames.jsonl") && p.kind == ProblemKind::MissingFile));
}

#[test]
fn empty_dataset() {
    let (_t, d) = dataset();
    std::fs::write(d.join("frames.jsonl"), "").unwrap();
    std::fs::write(
        d.join("splits.json"),
        r#"{"seed":0,"val_fraction":0.5,"train":[],"val":[]}"#,
    )
    .unwrap();
    expect_one(&d, "frames.jsonl", None, |k| *k == ProblemKind::Empty);
}

#[test]
fn split_overlap_missing_and_unknown() {
    let (_t, d) = dataset();
    std::fs::write(
        d.join("splits.json"),
        r#"{"seed":0,"val_fraction":0.5,"train":[0,9],"val":[0]}"#,
    )
    .unwrap();
    let kinds: Vec<ProblemKind> = problems(&d).into_iter().map(|p| p.kind).collect();
    assert!(kinds.contains(&ProblemKind::SplitOverlap(0)), "{kinds:?}");
    assert!(kinds.contains(&ProblemKind::SplitUnknown(9)), "{kinds:?}");
    assert!(kinds.contains(&ProblemKind::SplitMissing(1)), "{kinds:?}");
}

#[test]
fn stale_stats() {
    let (_t, d) = dataset();
    let ds = Dataset::open(&d).unwrap();
    ActionStats::compute(&ds, Split::All)
        .unwrap()
        .save(&d)
        .unwrap();
    assert!(problems(&d).is_empty());
    assert!(ActionStats::load_current(&ds).is_ok());
    set_line(&d, 1, &line(&d, 1).replace("0.0,", "0.01,"));
    expect_one(&d, "stats.json", None, |k| *k == ProblemKind::StaleStats);
    assert!(ActionStats::load_current(&ds)
        .unwrap_err()
        .to_string()
        .contains("rerun"));
}

#[test]
fn every_problem_is_reported_at_once() {
    let (_t, d) = dataset();
    std::fs::remove_file(d.join("images/000000/000000.png")).unwrap();
    set_line(&d, 5, &line(&d, 5).replace(",-0.2]", ",-7.0]"));
    set_line(&d, 6, &line(&d, 6).replace("drive to target 1", ""));
    let lines: Vec<Option<usize>> = problems(&d).iter().map(|p| p.line).collect();
    assert_eq!(lines, vec![Some(1), Some(5), Some(6)]);
}

#[test]
fn cli_exit_codes_and_output() {
    let (_t, d) = dataset();
    let ds = d.to_str().unwrap();
    let ok = common::litevla(&["data", "check", ds]);
    let out = String::from_utf8_lossy(&ok.stdout);
    assert!(ok.status.success(), "{out}");
    assert!(out.contains("frames") && out.contains(": ok"), "{out}");
    std::fs::remove_file(d.join("images/000001/000001.png")).unwrap();
    let bad = common::litevla(&["data", "check", ds]);
    let out = String::from_utf8_lossy(&bad.stdout);
    assert_eq!(bad.status.code(), Some(1), "{out}");
    assert!(
        out.contains("frames.jsonl:5: image images/000001/000001.png: missing"),
        "{out}"
    );
}
