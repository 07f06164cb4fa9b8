//! LeRobot import against datasets written by HF `datasets` (tests/fixtures/make_lerobot.py).

mod common;
// The lerobot_import fuzz target's input layout, for its seeds' test below.
#[path = "../fuzz/common/lerobot_dir.rs"]
mod lerobot_dir;

use indicatif::ProgressBar;
use litevla::action::Interval;
use litevla::data::lerobot::{import_lerobot, ImportOptions};
use litevla::data::{check, Dataset, Split, WriteSummary, WriterOptions};
use std::path::Path;

const FIXTURES: &str = "tests/fixtures/lerobot";

fn options() -> ImportOptions {
    let mut o = ImportOptions::new("action");
    o.angular_index = 2;
    o.writer = WriterOptions {
        val_fraction: 0.5,
        ..Default::default()
    };
    o
}

fn import(name: &str, opts: &ImportOptions, out: &Path) -> litevla::Result<WriteSummary> {
    import_lerobot(
        &Path::new(FIXTURES).join(name),
        out,
        opts,
        &ProgressBar::hidden(),
    )
}

fn ffmpeg_present() -> bool {
    let ok = std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            !common::ci(),
            "ffmpeg is not installed: .ci/run installs it"
        );
        eprintln!("skipped: ffmpeg is not installed (video features need it)");
    }
    ok
}

/// The fixture's pixel (make_lerobot.py `pixel`): red and green gradients across and down,
/// blue from the episode and frame, an off-centre yellow 4x4 square moving right 2 px a frame.
fn want_pixel(ep: u32, k: u32, x: u32, y: u32) -> [i32; 3] {
    let x0 = 2 + 2 * k;
    if (x0..x0 + 4).contains(&x) && (2..6).contains(&y) {
        return [255, 255, 0];
    }
    [16 * x as i32, 20 * y as i32, (40 + 60 * ep + 30 * k) as i32]
}

/// The fixture's frames and actions (see make_lerobot.py: `pixel`, `action`); returns the
/// largest pixel difference seen.
fn verify(out: &Path, pixel_tolerance: i32) -> i32 {
    let report = check(out, &ProgressBar::hidden());
    assert!(report.is_ok(), "{:#?}", report.problems);
    let ds = Dataset::open(out).unwrap();
    assert_eq!(ds.manifest().camera.width, 16);
    assert_eq!(ds.manifest().camera.height, 12);
    assert_eq!(ds.manifest().fps, Some(10.0));
    let rows: Vec<_> = ds.rows(Split::All).unwrap().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 7);
    let lengths = [3u64, 4];
    let mut worst = 0;
    for row in &rows {
        let r = &row.record;
        let (ep, k) = (r.episode, r.step);
        let sign = if ep == 0 { 1.0 } else { -1.0 };
        assert!(
            (r.action.linear_x - 0.1 * (k + 1) as f32 * sign).abs() < 1e-6,
            "{r:?}"
        );
        assert!((r.action.angular_z - (0.25 * k as f32 - 0.3 * ep as f32)).abs() < 1e-6);
        let task = ["drive to the red cube", "turn left"][ep as usize];
        assert_eq!(r.instruction, task);
        assert_eq!(r.done, Some(k + 1 == lengths[ep as usize]));
        let img = ds.load_image(row).unwrap();
        assert_eq!(img.dimensions(), (16, 12));
        for (x, y, p) in img.enumerate_pixels() {
            let want = want_pixel(ep as u32, k as u32, x, y);
            for c in 0..3 {
                let d = (p[c] as i32 - want[c]).abs();
                worst = worst.max(d);
                assert!(
                    d <= pixel_tolerance,
                    "episode {ep} frame {k} pixel ({x}, {y}): {p:?} vs {want:?}"
                );
            }
        }
    }
    // Default limits: the largest magnitude per mapped dimension.
    let lim = ds.limits();
    assert!(
        (lim[0].max - 0.4).abs() < 1e-6 && (lim[1].max - 0.5).abs() < 1e-6,
        "{lim:?}"
    );
    worst
}

#[test]
fn imports_v21_images() {
    let t = tempfile::tempdir().unwrap();
    let s = import("v21_image", &options(), &t.path().join("out")).unwrap();
    assert_eq!((s.frames, s.episodes), (7, 2));
    assert_eq!(verify(&s.dir, 0), 0);
}

#[test]
fn imports_v30_images() {
    let t = tempfile::tempdir().unwrap();
    let s = import("v30_image", &options(), &t.path().join("out")).unwrap();
    assert_eq!(verify(&s.dir, 0), 0);
}

#[test]
fn imports_v21_video() {
    if !ffmpeg_present() {
        return;
    }
    let t = tempfile::tempdir().unwrap();
    let s = import("v21_video", &options(), &t.path().join("out")).unwrap();
    let worst = verify(&s.dir, 3);
    eprintln!("largest pixel difference after H.264 (qp 0, 4:4:4): {worst}");
}

#[test]
fn imports_v30_video() {
    if !ffmpeg_present() {
        return;
    }
    let t = tempfile::tempdir().unwrap();
    let s = import("v30_video", &options(), &t.path().join("out")).unwrap();
    let worst = verify(&s.dir, 3);
    eprintln!("largest pixel difference after H.264 (qp 0, 4:4:4): {worst}");
}

#[test]
fn video_without_ffmpeg_says_so() {
    let t = tempfile::tempdir().unwrap();
    let mut o = options();
    o.ffmpeg = "/nonexistent/ffmpeg".into();
    let e = import("v30_video", &o, &t.path().join("out"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("needs ffmpeg") && e.contains("not found"), "{e}");
    assert!(!t.path().join("out").exists());
}

#[test]
fn unknown_action_key_lists_the_candidates() {
    let t = tempfile::tempdir().unwrap();
    let mut o = options();
    o.action_key = "observation.velocity".into();
    let e = import("v30_image", &o, &t.path().join("out"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("\"observation.velocity\" does not exist"), "{e}");
    assert!(e.contains("observation.state"), "{e}");
}

#[test]
fn index_beyond_the_feature_is_refused() {
    let t = tempfile::tempdir().unwrap();
    let mut o = options();
    o.angular_index = 3;
    let e = import("v21_image", &o, &t.path().join("out"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("--angular-index 3") && e.contains("3 value(s)"),
        "{e}"
    );
}

/// A copy of fixture `name` whose info.json declares `action` with `len` values.
fn with_declared_action_len(name: &str, len: u64, dir: &Path) -> std::path::PathBuf {
    let src = dir.join(name);
    let from = Path::new(FIXTURES).join(name);
    for e in walk(&from) {
        let to = src.join(e.strip_prefix(&from).unwrap());
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(&e, &to).unwrap();
    }
    let info = src.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    v["features"]["action"]["shape"] = serde_json::json!([len]);
    std::fs::write(&info, v.to_string()).unwrap();
    src
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// Rows shorter than info.json declares (3 values stored, 5 declared, the angular command read
/// from index 4) are an error naming the file, the row and its episode, with or without given
/// limits (the limits pass reads the column first), never an index panic.
#[test]
fn a_row_shorter_than_declared_names_its_file_row_and_episode() {
    let t = tempfile::tempdir().unwrap();
    let src = with_declared_action_len("v21_image", 5, t.path());
    let mut o = options();
    o.angular_index = 4;
    for limits in [
        None,
        Some([Interval::new(-1.0, 1.0), Interval::new(-2.0, 2.0)]),
    ] {
        o.limits = limits;
        let out = t.path().join(format!("out-{}", limits.is_some()));
        let e = import_lerobot(&src, &out, &o, &ProgressBar::hidden())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("episode_000000.parquet")
                && e.contains("row 0 (episode 0)")
                && e.contains("has 3 value(s)")
                && e.contains("--angular-index 4"),
            "{e}"
        );
        assert!(!out.exists(), "{} left behind", out.display());
    }
}

#[test]
fn unknown_image_key_is_refused() {
    let t = tempfile::tempdir().unwrap();
    let mut o = options();
    o.image_key = Some("observation.images.top".into());
    let e = import("v30_image", &o, &t.path().join("out"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("observation.images.top") && e.contains("observation.image"),
        "{e}"
    );
}

#[test]
fn unsupported_version_is_refused() {
    let t = tempfile::tempdir().unwrap();
    let src = t.path().join("src");
    std::fs::create_dir_all(src.join("meta")).unwrap();
    let info = std::fs::read_to_string(Path::new(FIXTURES).join("v30_image/meta/info.json"))
        .unwrap()
        .replace("v3.0", "v1.6");
    std::fs::write(src.join("meta/info.json"), info).unwrap();
    let e = import_lerobot(
        &src,
        &t.path().join("out"),
        &options(),
        &ProgressBar::hidden(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("v1.6") && e.contains("not supported"), "{e}");
}

#[test]
fn explicit_limits_and_instruction() {
    let t = tempfile::tempdir().unwrap();
    let mut o = options();
    o.limits = Some([Interval::new(-1.0, 1.0), Interval::new(-2.0, 2.0)]);
    o.instruction = Some("follow the line".into());
    let s = import("v21_image", &o, &t.path().join("out")).unwrap();
    let ds = Dataset::open(&s.dir).unwrap();
    assert_eq!(ds.limits(), o.limits.unwrap());
    assert!(ds
        .rows(Split::All)
        .unwrap()
        .all(|r| r.unwrap().record.instruction == "follow the line"));
    // Limits tighter than the data: the import fails on the first offending frame.
    o.limits = Some([Interval::new(-0.15, 0.15), Interval::new(-2.0, 2.0)]);
    let e = import("v21_image", &o, &t.path().join("out2"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside the limits"), "{e}");
    assert!(!t.path().join("out2").exists());
}

#[test]
fn cli_import_then_stats() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("out");
    let run = |args: &[&str]| {
        let o = common::litevla(args);
        let text = String::from_utf8_lossy(&o.stdout).to_string();
        assert!(
            o.status.success(),
            "{args:?}: {text} {}",
            String::from_utf8_lossy(&o.stderr)
        );
        text
    };
    let src = format!("{FIXTURES}/v30_image");
    let o = out.to_str().unwrap();
    let text = run(&[
        "data",
        "import-lerobot",
        &src,
        "--out",
        o,
        "--action-key",
        "action",
        "--angular-index",
        "2",
    ]);
    assert!(text.contains("7 frames in 2 episodes"), "{text}");
    let text = run(&["data", "stats", o, "--split", "all"]);
    assert!(text.contains("q99") && text.contains("angular_z"), "{text}");
    assert!(out.join("stats.json").exists() && out.join("stats_linear_x.svg").exists());
    let bad = common::bin()
        .args([
            "data",
            "import-lerobot",
            &src,
            "--out",
            o,
            "--action-key",
            "nope",
        ])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("\"nope\""));
}

/// Imports every fuzz input in `fuzz/<rel>` (laid out as the `lerobot_import` target lays it
/// out) and hands each to `check` with its path, its dataset folder, the output folder and
/// the result; returns how many there were.
fn import_fuzz_inputs(
    rel: &str,
    check: impl Fn(&Path, &Path, &Path, litevla::Result<WriteSummary>),
) -> usize {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz").join(rel);
    let mut n = 0;
    for f in std::fs::read_dir(&dir).unwrap() {
        let path = f.unwrap().path();
        let data = std::fs::read(&path).unwrap();
        let (info, parquet) = lerobot_dir::split(&data).unwrap();
        let t = tempfile::tempdir().unwrap();
        let (src, out) = (t.path().join("src"), t.path().join("out"));
        lerobot_dir::lay_out(&src, info, parquet).unwrap();
        let opts = lerobot_dir::options(&src);
        check(
            &path,
            &src,
            &out,
            import_lerobot(&src, &out, &opts, &ProgressBar::hidden()),
        );
        n += 1;
    }
    n
}

/// The committed `lerobot_import` fuzz seeds (`fuzz/seeds/make_lerobot_seeds.py`) import.
#[test]
fn fuzz_seeds_import() {
    let n = import_fuzz_inputs("seeds/lerobot_import", |path, _, _, r| {
        let s = r.unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(s.frames > 0, "{}", path.display());
    });
    assert!(n >= 2);
}

/// Inputs that crashed the importer under fuzzing (fuzz/regressions/lerobot_import/: a v2.1
/// `chunks_size` of 0, a template field width of 65,536, and five parquet files on which the
/// parquet crate panics in its footer and page decoders) are now errors naming a file of the
/// dataset, with nothing written.
#[test]
fn fuzz_crashes_are_errors_naming_the_file() {
    let n = import_fuzz_inputs("regressions/lerobot_import", |path, src, out, r| {
        let e = r
            .err()
            .unwrap_or_else(|| panic!("{} imported", path.display()))
            .to_string();
        assert!(e.contains(src.to_str().unwrap()), "{}: {e}", path.display());
        assert!(!out.exists(), "{}", path.display());
    });
    assert_eq!(n, 7);
}
