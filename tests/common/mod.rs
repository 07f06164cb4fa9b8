//! Helpers shared by the integration tests (datasets here, models in [`model`]).
#![allow(dead_code)] // each test crate uses a different subset

pub mod browser;
pub mod model;
pub mod real_text;

use image::{Rgb, RgbImage};
use litevla::action::{Action, Interval};
use litevla::data::{Camera, DatasetWriter, Manifest, Record, WriterOptions};
use std::path::{Path, PathBuf};

/// Under CI (`CI=true`, as .ci/run runs): a missing tool or venv fails a test, never skips it.
pub fn ci() -> bool {
    std::env::var("CI").as_deref() == Ok("true")
}

pub const W: u32 = 8;
pub const H: u32 = 6;

pub fn manifest() -> Manifest {
    Manifest::twist(
        Camera {
            width: W,
            height: H,
        },
        [Interval::new(-0.5, 0.5), Interval::new(-1.0, 1.0)],
        "test",
    )
}

pub fn frame(episode: u64, step: u64) -> RgbImage {
    RgbImage::from_fn(W, H, |x, y| {
        Rgb([(episode * 50) as u8, (step * 30) as u8, (x * 10 + y) as u8])
    })
}

pub fn record(episode: u64, step: u64, steps: u64) -> Record {
    Record {
        episode,
        step,
        instruction: format!("drive to target {episode}"),
        action: Action::from_array([0.1 * step as f32, -0.2 * episode as f32]),
        done: (step + 1 == steps).then_some(true),
    }
}

/// A valid dataset: `episodes` episodes of `steps` steps, split with `val_fraction` 0.5.
pub fn write_dataset(dir: &Path, episodes: u64, steps: u64) -> PathBuf {
    let opts = WriterOptions {
        val_fraction: 0.5,
        ..Default::default()
    };
    let mut w = DatasetWriter::with_options(dir, manifest(), opts).unwrap();
    for e in 0..episodes {
        for s in 0..steps {
            w.push(&record(e, s, steps), &frame(e, s)).unwrap();
        }
    }
    w.finish().unwrap().dir
}

/// Replaces line `n` (1-based) of `frames.jsonl`.
pub fn set_line(dir: &Path, n: usize, text: &str) {
    let p = dir.join("frames.jsonl");
    let body = std::fs::read_to_string(&p).unwrap();
    let mut lines: Vec<String> = body.lines().map(str::to_string).collect();
    lines[n - 1] = text.to_string();
    std::fs::write(&p, lines.join("\n") + "\n").unwrap();
}

pub fn line(dir: &Path, n: usize) -> String {
    let body = std::fs::read_to_string(dir.join("frames.jsonl")).unwrap();
    body.lines().nth(n - 1).unwrap().to_string()
}

/// The `litevla` binary, on two rayon threads as CI has: the one way tests start it.
pub fn bin() -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_litevla"));
    c.env("RAYON_NUM_THREADS", "2");
    c
}

/// [`bin`] with `args`.
pub fn command<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> std::process::Command {
    let mut c = bin();
    c.args(args);
    c
}

/// Runs `litevla ARGS` to the end.
pub fn litevla<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> std::process::Output {
    command(args).output().expect("run litevla")
}

/// Runs `args`, expects exit `code`, returns stdout then stderr.
pub fn expect<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S], code: i32) -> String {
    checked(command(args), args, code)
}

/// [`expect`] run in `dir` (for paths given relative to it).
pub fn expect_in<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(
    dir: &Path,
    args: &[S],
    code: i32,
) -> String {
    let mut c = command(args);
    c.current_dir(dir);
    checked(c, args, code)
}

fn checked<S: std::fmt::Debug>(mut c: std::process::Command, args: &[S], code: i32) -> String {
    let o = c.output().expect("run litevla");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(o.status.code(), Some(code), "litevla {args:?}:\n{text}");
    text
}

/// Spawns `litevla ARGS`, SIGKILLs it as soon as `ready(dir)` holds (polling; no cleanup runs
/// in the child), and returns whether the kill landed while it was still running (the exit
/// status says so, not the poll). After 300 s it kills anyway, and the caller's checks of what
/// was left then fail.
pub fn kill_when<S: AsRef<std::ffi::OsStr>>(
    args: &[S],
    dir: &Path,
    ready: impl Fn(&Path) -> bool,
) -> bool {
    use std::time::{Duration, Instant};
    let mut child = command(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return false;
        }
        if ready(dir) || t0.elapsed() > Duration::from_secs(300) {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    child.kill().unwrap(); // SIGKILL on Unix
                           // A child that exited between the last poll and the signal is reaped with its own exit code:
                           // that run finished, so the kill did not land.
    use std::os::unix::process::ExitStatusExt;
    child.wait().unwrap().signal().is_some()
}
