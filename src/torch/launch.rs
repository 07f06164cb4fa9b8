//! The launcher line for the PyTorch trainer (torchrun or `accelerate launch`), run here with
//! the run's lifetime tied to ours, or printed for a cluster scheduler.

use crate::{Error, Result};
use std::path::{Path, PathBuf};
use std::process::Command;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Launcher {
    /// `torch.distributed.run` (torchrun), the field's default.
    #[default]
    Torchrun,
    /// Hugging Face Accelerate's `accelerate launch` (it starts torchrun itself).
    Accelerate,
}

/// How the processes are started.
#[derive(Debug, Clone)]
pub struct TorchOptions {
    /// The interpreter with torch, transformers, peft and accelerate (python/requirements.txt).
    pub python: PathBuf,
    pub launcher: Launcher,
    /// Processes per node.
    pub nproc: usize,
    pub nnodes: usize,
    /// Passed to the launcher before the script (rendezvous endpoint, node rank, ...).
    pub launcher_args: Vec<String>,
    /// torch threads per process; 0 leaves torch's choice (torchrun sets 1 with several
    /// processes).
    pub threads: usize,
}

impl TorchOptions {
    pub fn world(&self) -> usize {
        self.nproc * self.nnodes
    }

    /// The full launch: the launcher, its arguments, the script and the script's own.
    pub fn argv(
        &self,
        script: &Path,
        inputs: &Path,
        out: &Path,
        resume: bool,
        quiet: bool,
    ) -> Vec<String> {
        let mut v = vec![self.python.display().to_string(), "-m".to_string()];
        match self.launcher {
            Launcher::Torchrun => {
                v.push("torch.distributed.run".into());
                if self.nnodes == 1 {
                    // One node: a rendezvous on a free local port, no endpoint to agree on.
                    v.push("--standalone".into());
                }
                v.extend([
                    format!("--nnodes={}", self.nnodes),
                    format!("--nproc_per_node={}", self.nproc),
                ]);
            }
            Launcher::Accelerate => {
                v.push("accelerate.commands.launch".into());
                // `--multi_gpu` is Accelerate's torchrun path, the only one that starts several
                // processes without MPI; on a machine without GPUs the script asks for cpu=True
                // and the ranks join over gloo.
                if self.world() > 1 {
                    v.push("--multi_gpu".into());
                }
                v.extend([
                    format!("--num_processes={}", self.world()),
                    format!("--num_machines={}", self.nnodes),
                    "--mixed_precision=no".into(),
                    "--dynamo_backend=no".into(),
                ]);
            }
        }
        v.extend(self.launcher_args.iter().cloned());
        v.push(script.display().to_string());
        v.extend([
            "--inputs".to_string(),
            inputs.display().to_string(),
            "--output".to_string(),
            out.display().to_string(),
        ]);
        if resume {
            v.push("--resume".into());
        }
        if quiet {
            v.push("--quiet".into());
        }
        if self.threads > 0 {
            v.push(format!("--threads={}", self.threads));
        }
        v
    }
}

/// `argv` as one line a shell (or a scheduler's script) runs as is.
pub fn shell_line(argv: &[String]) -> String {
    argv.iter()
        .map(|a| {
            let plain = !a.is_empty()
                && a.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"_-./=:,@+%".contains(&b));
            if plain {
                a.clone()
            } else {
                format!("'{}'", a.replace('\'', r"'\''"))
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Fails with the install line when `python` cannot import what the trainer needs.
pub fn check_python(python: &Path) -> Result<()> {
    let out = Command::new(python)
        .args(["-c", "import torch, transformers, peft, accelerate"])
        .output()
        .map_err(|e| Error::Usage {
            flag: format!("--python {}", python.display()),
            msg: format!(
                "cannot be run ({e}): give the interpreter of a venv made with \
                 `pip install -r python/requirements.txt` (or set LITEVLA_PYTHON)"
            ),
        })?;
    if out.status.success() {
        return Ok(());
    }
    let err = String::from_utf8_lossy(&out.stderr);
    let last = err.lines().last().unwrap_or("").to_string();
    Err(Error::Usage {
        flag: format!("--python {}", python.display()),
        msg: format!(
            "cannot import torch, transformers, peft and accelerate ({last}); install them with \
             `{} -m pip install -r python/requirements.txt`",
            python.display()
        ),
    })
}

/// Runs the launch to its end with our stdout and stderr (its progress lines show as they
/// come). Linux: the launcher is SIGKILLed when this process dies, and the script gives its
/// workers the same rule, so `kill -9` of `litevla fine-tune` leaves no rank writing into the
/// run folder.
pub fn run(argv: &[String]) -> Result<()> {
    let mut cmd = Command::new(&argv[0]);
    cmd.args(&argv[1..]);
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: prctl is async-signal-safe and touches no memory of ours.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    let status = cmd.status().map_err(|e| Error::io(&argv[0], e))?;
    if !status.success() {
        return Err(Error::Invalid(format!(
            "the PyTorch trainer exited with {status} (its output is above); \
             `--resume` continues from its newest checkpoint"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(launcher: Launcher, nproc: usize, nnodes: usize) -> TorchOptions {
        TorchOptions {
            python: "py".into(),
            launcher,
            nproc,
            nnodes,
            launcher_args: vec!["--rdzv_endpoint=head:29500".into()],
            threads: 1,
        }
    }

    #[test]
    fn launch_lines_name_the_world_and_pass_launcher_args_before_the_script() {
        let p = Path::new;
        let t = opts(Launcher::Torchrun, 4, 2).argv(p("s.py"), p("o/torch"), p("o"), true, false);
        let line = shell_line(&t);
        assert_eq!(
            line,
            "py -m torch.distributed.run --nnodes=2 --nproc_per_node=4 --rdzv_endpoint=head:29500 \
             s.py --inputs o/torch --output o --resume --threads=1"
        );
        let one = opts(Launcher::Torchrun, 2, 1).argv(p("s.py"), p("o/torch"), p("o"), false, true);
        assert!(one.contains(&"--standalone".to_string()) && one.contains(&"--quiet".to_string()));
        let a = opts(Launcher::Accelerate, 2, 1).argv(p("s.py"), p("o"), p("o"), false, false);
        let a = shell_line(&a);
        assert!(
            a.contains("accelerate.commands.launch --multi_gpu --num_processes=2 --num_machines=1"),
            "{a}"
        );
        let single = opts(Launcher::Accelerate, 1, 1).argv(p("s.py"), p("o"), p("o"), false, false);
        assert!(!single.contains(&"--multi_gpu".to_string()));
    }

    #[test]
    fn shell_line_quotes_what_a_shell_would_split() {
        let argv = [
            "a b".to_string(),
            "it's".to_string(),
            String::new(),
            "x=1".to_string(),
        ];
        assert_eq!(shell_line(&argv), r"'a b' 'it'\''s' '' x=1");
    }
}
