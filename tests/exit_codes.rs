//! The exit-code contract (README "Exit codes"): 0 done or PASS, 1 a judged FAIL, 2 could not
//! run or judge. Bad flags, bad config files, missing and malformed inputs exit 2 with a message
//! naming the flag, file, row or key, never 1 (a pipeline would read "the model drifts") and
//! never a panic (101). The judged FAILs (1) are tested where a verdict exists: tests/release.rs
//! (validate, verify), tests/data_check.rs, tests/demo.rs.

mod common;

use common::expect;
use std::path::Path;

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// `validate` on paths that do not exist: the thresholds are read before anything else.
fn validate(dir: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "validate",
        "--reference",
        "no-such-checkpoint",
        "--candidate",
        "no-such.gguf",
        "--data",
        "no-such-data",
        "--out",
    ];
    let out = dir.join("report");
    args.push(p(&out));
    args.extend(extra);
    let msg = expect(&args, 2);
    assert!(!msg.contains("panicked"), "{msg}");
    msg
}

#[test]
fn a_mistyped_dimension_flag_exits_2_naming_the_flag_and_the_dimensions() {
    let t = tempfile::tempdir().unwrap();
    let msg = validate(t.path(), &["--max-abs-error", "linear_y=0.1"]);
    assert!(
        msg.contains("--max-abs-error") && msg.contains("linear_y") && msg.contains("angular_z"),
        "{msg}"
    );
    let msg = validate(t.path(), &["--max-abs-error", "linear_x"]);
    assert!(msg.contains("expected DIM=VALUE"), "{msg}");
    let msg = validate(t.path(), &["--max-disagreement", "1.5"]);
    assert!(msg.contains("max_disagreement"), "{msg}");
}

#[test]
fn bad_thresholds_files_exit_2_naming_the_file() {
    let t = tempfile::tempdir().unwrap();
    let cases = [
        (
            "unknown-key.toml",
            "max_disagrement = 0.1\n",
            "max_disagrement",
        ),
        (
            "unknown-dim.toml",
            "[max_abs_error]\nlinear_y = 0.1\n",
            "linear_y",
        ),
        ("not-toml.toml", "max_disagreement = \n", "invalid config"),
        ("validate-int.toml", "validate = 1\n", "validate"),
        (
            "recipe-validate-int.toml",
            "base_model = \"x\"\nvalidate = 1\n",
            "must be a table",
        ),
        (
            "recipe-bad-table.toml",
            "base_model = \"x\"\n[validate]\nmax_disagreement = \"high\"\n",
            "[validate]",
        ),
    ];
    for (name, body, want) in cases {
        let f = t.path().join(name);
        std::fs::write(&f, body).unwrap();
        let msg = validate(t.path(), &["--thresholds", p(&f)]);
        assert!(msg.contains(p(&f)) && msg.contains(want), "{name}: {msg}");
    }
    let missing = t.path().join("missing.toml");
    let msg = validate(t.path(), &["--thresholds", p(&missing)]);
    assert!(msg.contains(p(&missing)), "{msg}");
}

#[test]
fn missing_inputs_exit_2_naming_the_file() {
    let t = tempfile::tempdir().unwrap();
    let gone = t.path().join("gone.gguf");
    for args in [
        vec!["verify", "--release", p(&gone)],
        vec!["bench", "--model", p(&gone), "--runs", "1", "--warmup", "0"],
        vec!["run", "--model", p(&gone), "--duration", "1"],
        vec!["data", "check", p(&gone)],
        vec![
            "data",
            "synth",
            "--dagger",
            "no-such-policy",
            "--from",
            p(&gone),
            "--out",
            p(&t.path().join("agg")),
        ],
    ] {
        let msg = expect(&args, 2);
        assert!(msg.contains(p(&gone)), "{args:?}: {msg}");
        assert!(!msg.contains("panicked"), "{args:?}: {msg}");
    }
    // A malformed release record is not a verdict: could not judge.
    let rec = t.path().join("release.json");
    std::fs::write(&rec, "{\"verdict\": ").unwrap();
    let msg = expect(&["verify", "--release", p(&rec)], 2);
    assert!(msg.contains(p(&rec)), "{msg}");
}

#[test]
fn usage_errors_exit_2() {
    expect(&["validate", "--no-such-flag"], 2);
    expect(&["no-such-command"], 2);
    // DAgger runs join a dataset, so --dagger needs --from (and the reverse).
    let msg = expect(&["data", "synth", "--out", "x", "--dagger", "m"], 2);
    assert!(msg.contains("--from"), "{msg}");
    expect(&["data", "synth", "--out", "x", "--from", "d"], 2);
}

/// `--device` on every command that runs candle: a value that is no device, and (on a build
/// without candle's CUDA) an explicit CUDA device, exit 2 before any work, naming the flag;
/// nothing is written.
#[test]
fn a_device_that_cannot_be_had_exits_2_naming_it() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("run");
    let set_out = format!("output={}", p(&out));
    let commands: [Vec<&str>; 5] = [
        vec![
            "fine-tune",
            "--set",
            "dataset=no-such-data",
            "--set",
            &set_out,
        ],
        vec!["pretrain", "--set", &set_out],
        vec![
            "infer",
            "--model",
            "no-such",
            "--image",
            "x.png",
            "--instruction",
            "go",
        ],
        vec!["bench-train", "--model", "no-such"],
        vec!["sim", "--policy", "no-such", "--episodes", "1"],
    ];
    for cmd in &commands {
        let msg = expect(&[cmd.as_slice(), &["--device", "gpu"]].concat(), 2);
        assert!(
            msg.contains("--device") && msg.contains("auto, cpu, cuda or cuda:N"),
            "{msg}"
        );
        if !cfg!(feature = "candle-cuda") {
            let msg = expect(&[cmd.as_slice(), &["--device", "cuda:1"]].concat(), 2);
            assert!(
                msg.contains("--device cuda:1") && msg.contains("built without candle's CUDA"),
                "{cmd:?}: {msg}"
            );
        }
    }
    assert!(!out.exists());
}
