//! Running a helper program (a stock llama.cpp tool, a Python peer) and reading what it
//! printed: one error for a failed run (with the tail of its output), one rule for the
//! JSON result line the Python peers end with.

use crate::{Error, Result};
use std::path::Path;
use std::process::Command;

/// What a finished run printed.
pub struct Printed {
    pub stdout: String,
    pub stderr: String,
}

impl Printed {
    /// stdout then stderr, as one log.
    pub fn log(&self) -> String {
        format!("{}{}", self.stdout, self.stderr)
    }
}

/// Runs `cmd` to the end; a program that does not start is an error naming it, a non-zero
/// exit one naming `what` (the script it ran, say) with the last lines of its output.
pub fn run_logged(mut cmd: Command, what: &Path) -> Result<Printed> {
    let out = cmd
        .output()
        .map_err(|e| Error::io(Path::new(cmd.get_program()), e))?;
    let printed = Printed {
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    };
    if !out.status.success() {
        let log = printed.log();
        let lines: Vec<&str> = log.lines().collect();
        let tail = lines[lines.len().saturating_sub(8)..].join("\n");
        return Err(Error::Invalid(format!(
            "{} failed ({}):\n{tail}",
            what.display(),
            out.status
        )));
    }
    Ok(printed)
}

/// Runs `cmd` and parses the last line of its stdout that starts with `{` (libraries may log
/// before it).
pub fn run_json(cmd: Command, what: &Path) -> Result<serde_json::Value> {
    let printed = run_logged(cmd, what)?;
    let last = printed
        .stdout
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or("");
    serde_json::from_str(last)
        .map_err(|e| Error::Invalid(format!("{}: no JSON result line: {e}", what.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(script: &str) -> Command {
        let mut c = Command::new("sh");
        c.args(["-c", script]);
        c
    }

    #[test]
    fn takes_the_last_json_line_of_stdout() {
        let v = run_json(
            sh(r#"echo '{"a": 1}'; echo log >&2; echo '{"a": 2}'; echo done"#),
            Path::new("sh"),
        )
        .unwrap();
        assert_eq!(v["a"], 2);
    }

    #[test]
    fn a_failed_run_names_the_program_and_shows_its_tail() {
        let e = run_logged(sh("echo boom >&2; exit 3"), Path::new("peer.py"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("peer.py failed") && e.contains("boom"), "{e}");
        let e = run_json(sh("echo not json"), Path::new("peer.py"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no JSON result line"), "{e}");
    }
}
