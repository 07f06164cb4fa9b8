//! Progress off a terminal: with stderr piped, a long command prints a plain line at a steady
//! interval (count out of total, rate, ETA); `--quiet` prints none.

mod common;

use litevla::model::scaffold::{write_scaffold_with, InitScheme, Preset, WeightDtype};
use std::path::Path;

const STEPS: u64 = 4;

/// `litevla [--quiet] pretrain` of `STEPS` one-frame steps on the tiny scaffold, stderr piped,
/// a line every 50 ms: (stdout, stderr).
fn pretrain(root: &Path, out: &str, quiet: bool) -> (String, String) {
    let base = root.join("tiny");
    let mut args: Vec<String> = quiet.then(|| "--quiet".to_string()).into_iter().collect();
    args.push("pretrain".into());
    for set in [
        format!("base_model={:?}", base.display().to_string()),
        format!("output={:?}", root.join(out).display().to_string()),
        format!("train.max_steps={STEPS}"),
        "train.batch_size=1".into(),
        "qa.questions_per_frame=1".into(),
        "qa.eval_scenes=1".into(),
        "train.eval_every=0".into(),
        format!("train.checkpoint_every={STEPS}"),
    ] {
        args.extend(["--set".to_string(), set]);
    }
    let o = common::bin()
        .args(&args)
        .env(litevla::progress::INTERVAL_VAR, "0.05")
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    );
    assert!(o.status.success(), "litevla {args:?}:\n{stdout}{stderr}");
    (stdout, stderr)
}

#[test]
fn off_a_terminal_long_commands_print_plain_lines_and_quiet_prints_none() {
    let tmp = tempfile::tempdir().unwrap();
    write_scaffold_with(
        Preset::Tiny,
        &tmp.path().join("tiny"),
        0,
        WeightDtype::F32,
        InitScheme::FanIn,
        &indicatif::ProgressBar::hidden(),
        false,
    )
    .unwrap();

    let (stdout, stderr) = pretrain(tmp.path(), "plain", false);
    let lines: Vec<&str> = stderr
        .lines()
        .filter(|l| l.starts_with("pretrain: "))
        .collect();
    assert!(lines.len() >= 2, "a line every 50 ms:\n{stderr}");
    let total = format!("/{STEPS} steps (");
    for l in &lines {
        assert!(
            l.contains(&total) && l.contains(", elapsed ") && l.contains(", ETA "),
            "{l}"
        );
        assert!(!l.contains('\u{1b}'), "no terminal escapes: {l:?}");
    }
    // Once a step is done the line has its rate.
    assert!(
        lines
            .iter()
            .any(|l| !l.starts_with("pretrain: 0/")
                && (l.contains(" steps/s") || l.contains(" s each"))),
        "{stderr}"
    );
    assert!(stdout.contains(&format!("{STEPS} steps")), "{stdout}");

    let (stdout, stderr) = pretrain(tmp.path(), "quiet", true);
    assert!(!stderr.contains("pretrain: "), "--quiet:\n{stderr}");
    assert!(!stderr.contains(" ETA "), "--quiet:\n{stderr}");
    assert!(
        stdout.contains(&format!("{STEPS} steps")),
        "the result still prints: {stdout}"
    );
}
