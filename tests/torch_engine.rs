//! `litevla fine-tune --engine torch` (python/litevla_torch_train.py on PyTorch DDP, gloo, CPU
//! processes): its first step's loss is candle's; 2 processes x batch B train what 1 process x
//! batch 2B trains (and a copy of the script with the gradient sync cut out does not, so the
//! comparison can fail); its adapter goes through merge, export and validate like a candle
//! adapter, and PEFT loads it; a run under Accelerate's launcher killed with -9 leaves no process
//! behind and resumes from its checkpoint to the losses of the uninterrupted torchrun run.
//! Needs the torch venv (LITEVLA_PYTHON_TESTS=1, as .ci/run sets); skips with one line without.

mod common;

use common::{expect, litevla};
use litevla::sim::synth::{synthesize, SynthOptions};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const STEPS: u64 = 8;

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// The tiny scaffold (seed 0: the one the PEFT fixtures use) and a synthesized dataset.
struct World {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    python: String,
}

fn world() -> Option<&'static World> {
    static W: OnceLock<Option<World>> = OnceLock::new();
    W.get_or_init(|| {
        let python = common::model::python()?;
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        common::model::scaffold_tiny(
            &root.join("tiny"),
            0,
            litevla::model::scaffold::WeightDtype::F32,
        );
        let opts = SynthOptions {
            episodes: 4,
            seed: 1,
            sim: litevla::sim::SimConfig::default(),
            writer: litevla::data::WriterOptions {
                split_seed: 1,
                val_fraction: 0.3,
                ..Default::default()
            },
        };
        synthesize(&root.join("data"), &opts, &indicatif::ProgressBar::hidden()).unwrap();
        Some(World {
            _tmp: tmp,
            root,
            python,
        })
    })
    .as_ref()
}

impl World {
    fn path(&self, rel: &str) -> PathBuf {
        self.root.join(rel)
    }

    /// `fine-tune` args for run `out` at `batch` frames per process, with `extra` after them.
    fn args(&self, out: &str, batch: usize, extra: &[&str]) -> Vec<String> {
        let mut v: Vec<String> = vec!["fine-tune".into(), "-q".into()];
        if extra.contains(&"torch") {
            v.extend(["--python".into(), self.python.clone()]);
        }
        for set in [
            format!("base_model={}", p(&self.path("tiny"))),
            format!("dataset={}", p(&self.path("data"))),
            format!("output={}", p(&self.path(out))),
            format!("train.max_steps={STEPS}"),
            format!("train.batch_size={batch}"),
            "train.log_every=1".into(),
            "train.eval_every=0".into(),
            "train.checkpoint_every=4".into(),
            "train.max_eval_frames=16".into(),
        ] {
            v.extend(["--set".into(), set]);
        }
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    }

    /// Runs a fine-tune once per test process (several tests read the same runs).
    fn run(&self, out: &str, batch: usize, extra: &[&str]) -> Vec<(f64, f64)> {
        static DONE: OnceLock<std::sync::Mutex<Vec<String>>> = OnceLock::new();
        let done = DONE.get_or_init(Default::default);
        let mut d = done.lock().unwrap();
        if !d.contains(&out.to_string()) {
            expect(&self.args(out, batch, extra), 0);
            d.push(out.to_string());
        }
        steps(&self.path(out))
    }
}

/// (loss, lr) of every step `metrics.jsonl` logged.
fn steps(run: &Path) -> Vec<(f64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: Value = serde_json::from_str(l).unwrap();
            (v["loss"].as_f64().unwrap(), v["lr"].as_f64().unwrap())
        })
        .collect()
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-12)
}

/// The candle run, the torch run on 1 process x 4 frames and on 2 processes x 2 frames.
fn three_runs(w: &World) -> [Vec<(f64, f64)>; 3] {
    [
        w.run("candle", 4, &[]),
        w.run("torch1", 4, &["--engine", "torch"]),
        w.run(
            "torch2",
            2,
            &["--engine", "torch", "--nproc", "2", "--threads", "1"],
        ),
    ]
}

#[test]
fn the_first_step_is_candles_and_two_ranks_train_what_one_rank_does() {
    let Some(w) = world() else { return };
    let [candle, one, two] = three_runs(w);
    assert_eq!(candle.len(), STEPS as usize);
    let r0 = rel(one[0].0, candle[0].0);
    eprintln!(
        "first-step loss: candle {} torch {} (relative {r0:.1e})",
        candle[0].0, one[0].0
    );
    assert!(
        r0 <= 1e-4,
        "first-step loss differs from candle's by {r0:e}"
    );
    let worst = (0..STEPS as usize)
        .map(|s| rel(two[s].0, one[s].0))
        .fold(0.0, f64::max);
    eprintln!(
        "2 x B against 1 x 2B: largest relative loss difference over {STEPS} steps {worst:.1e}"
    );
    for s in 0..5 {
        let r = rel(two[s].0, one[s].0);
        assert!(
            r <= 1e-5,
            "step {}: 2 x B loss {} vs 1 x 2B {} ({r:e})",
            s + 1,
            two[s].0,
            one[s].0
        );
    }
    // One learning rate per step, the recipe's schedule, on every rank count.
    for s in 0..STEPS as usize {
        assert_eq!(two[s].1, candle[s].1, "step {} lr", s + 1);
        assert_eq!(one[s].1, candle[s].1, "step {} lr", s + 1);
    }
    // The run folder is litevla's: its page, its evaluation in the last row, the contract.
    let run = w.path("torch2");
    for f in [
        "report.html",
        "loss.svg",
        "contract.json",
        "adapter/adapter_model.safetensors",
    ] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let last: Value = serde_json::from_str(
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .last()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(last["eval"]["frames"].as_u64(), Some(16), "{last}");
    assert_eq!(last["world"].as_u64(), Some(2), "{last}");
}

#[test]
fn without_the_gradient_sync_two_ranks_diverge_and_without_cpu_true_they_are_refused() {
    let Some(w) = world() else { return };
    let [_, one, _] = three_runs(w);
    // The launch line, run with a copy of the script whose every micro-batch skips the
    // all-reduce: the comparison above must see that.
    let args = w.args(
        "nosync",
        2,
        &["--engine", "torch", "--nproc", "2", "--threads", "1"],
    );
    let mut print = args.clone();
    print.push("--print-command".into());
    let line = expect(&print, 0);
    let line = line.lines().next().unwrap().to_string();
    let script = w.path("nosync/torch/litevla_torch_train.py");
    let text = std::fs::read_to_string(&script).unwrap();
    let synced = "contextlib.nullcontext() if micro == plan.accum - 1 else acc.no_sync(model)";
    assert!(text.contains(synced), "the script's sync line moved");
    std::fs::write(&script, text.replace(synced, "acc.no_sync(model)")).unwrap();
    let sh = |line: &str| {
        std::process::Command::new("sh")
            .args(["-c", line])
            .output()
            .unwrap()
    };
    let o = sh(&line);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut finish = args.clone();
    finish.push("--finish".into());
    expect(&finish, 0);
    let cut = steps(&w.path("nosync"));
    let worst = (1..5).map(|s| rel(cut[s].0, one[s].0)).fold(0.0, f64::max);
    assert!(
        worst > 1e-4,
        "without the all-reduce the losses still agree ({worst:e}): the test cannot fail"
    );
    // Accelerate without cpu=True on a machine with no GPU would train each rank alone; the
    // script refuses the launch instead (its world is not the plan's).
    std::fs::write(
        &script,
        text.replace("cpu=not torch.cuda.is_available()", "cpu=False"),
    )
    .unwrap();
    let o = sh(&line);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("was prepared for 2 processes and this launch has 1"),
        "{err}"
    );
}

#[test]
fn its_adapter_merges_exports_validates_and_peft_loads_it() {
    let Some(w) = world() else { return };
    let [_, _, _] = three_runs(w);
    let adapter = w.path("torch2/adapter");
    let merged = w.path("merged");
    expect(
        &[
            "merge",
            "--base",
            p(&w.path("tiny")),
            "--adapter",
            p(&adapter),
            "--out",
            p(&merged),
        ],
        0,
    );
    let exp = w.path("exp");
    for quant in ["f32", "q4_k_m"] {
        expect(
            &[
                "export",
                "--model",
                p(&merged),
                "--quant",
                quant,
                "--out",
                p(&exp),
                "--name",
                "t",
            ],
            0,
        );
    }
    let judge = |quant: &str| -> (Option<i32>, Value) {
        let out = w.path(&format!("val-{quant}"));
        let o = litevla(&[
            "validate",
            "--reference",
            p(&merged),
            "--candidate",
            p(&exp.join(format!("t-{quant}.gguf"))),
            "--data",
            p(&w.path("data")),
            "--out",
            p(&out),
            "--threads",
            "2",
        ]);
        let report = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap())
            .unwrap_or_else(|e| panic!("{quant}: {e}: {}", String::from_utf8_lossy(&o.stderr)));
        (o.status.code(), report)
    };
    let (code, f32) = judge("f32");
    assert_eq!(code, Some(0), "{f32}");
    assert_eq!(f32["drift"]["token_agreement"].as_f64(), Some(1.0), "{f32}");
    // Q4_K_M is judged (pass or fail), not refused.
    let (code, q4) = judge("q4_k_m");
    assert!(matches!(code, Some(0 | 1)), "{q4}");
    eprintln!(
        "torch adapter: F32 agreement 1.0, Q4_K_M {}",
        q4["drift"]["token_agreement"]
    );

    // PEFT loads the adapter and computes litevla's logits from it.
    let mut lm = common::model::load_model(&w.path("tiny"));
    litevla::model::lora::LoraAdapter::load(&mut lm.model, &adapter).unwrap();
    let peft_dir = w.path("peft-check");
    std::fs::create_dir_all(&peft_dir).unwrap();
    for f in ["adapter_config.json", "adapter_model.safetensors"] {
        std::fs::copy(adapter.join(f), peft_dir.join(f)).unwrap();
    }
    let logits = common::model::tail_logits(&lm, 16);
    candle_core::safetensors::save(
        &std::collections::HashMap::from([("logits".to_string(), logits)]),
        peft_dir.join("logits.safetensors"),
    )
    .unwrap();
    let status = std::process::Command::new(&w.python)
        .arg(common::model::fixtures().join("check_peft_load.py"))
        .args([
            "--checkpoint",
            p(&w.path("tiny")),
            "--adapter",
            p(&peft_dir),
        ])
        .arg("--inputs")
        .arg(common::model::fixtures().join("model/square.safetensors"))
        .status()
        .unwrap();
    assert!(status.success(), "PEFT's logits differ from litevla's");
}

/// Processes whose command line names `needle`.
fn processes_naming(needle: &str) -> Vec<String> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline")) {
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            if cmd.contains(needle) {
                found.push(cmd);
            }
        }
    }
    found
}

/// Through Accelerate's launcher, so the same run shows that `accelerate launch` trains what
/// torchrun trains.
#[test]
fn an_accelerate_run_killed_with_9_leaves_no_rank_and_resumes_to_torchruns_losses() {
    let Some(w) = world() else { return };
    let [_, _, two] = three_runs(w);
    let run = w.path("killed");
    let args = w.args(
        "killed",
        2,
        &[
            "--engine",
            "torch",
            "--nproc",
            "2",
            "--threads",
            "1",
            "--launcher",
            "accelerate",
        ],
    );
    let killed = common::kill_when(&args, &run, |d| {
        d.join("checkpoint-000004/state.json").exists()
    });
    assert!(killed, "the run ended before the kill");
    // The launcher and both ranks die with litevla (PR_SET_PDEATHSIG down the chain).
    let t0 = std::time::Instant::now();
    let needle = format!("--output {}", p(&run));
    while !processes_naming(&needle).is_empty() && t0.elapsed().as_secs() < 20 {
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    assert_eq!(
        processes_naming(&needle),
        Vec::<String>::new(),
        "ranks outlived the kill"
    );
    let mut resume = args.clone();
    resume.push("--resume".into());
    let out = expect(&resume, 0);
    let resumed = steps(&run);
    assert_eq!(resumed.len(), STEPS as usize, "{out}");
    for s in 0..STEPS as usize {
        assert_eq!(resumed[s].1, two[s].1, "step {} lr", s + 1);
        assert!(
            rel(resumed[s].0, two[s].0) <= 1e-5,
            "step {}: resumed {} vs uninterrupted (torchrun) {}",
            s + 1,
            resumed[s].0,
            two[s].0
        );
    }
}

/// What is wrong before any launch is said plainly, with no venv needed.
#[test]
fn a_vision_target_a_missing_python_and_no_processes_are_refused_before_a_launch() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    common::model::scaffold_tiny(
        &root.join("tiny"),
        0,
        litevla::model::scaffold::WeightDtype::F32,
    );
    let data = common::write_dataset(&root.join("data"), 4, 3);
    let run = |out: &str, extra: &[&str]| {
        let mut args = vec![
            "fine-tune".to_string(),
            "-q".into(),
            "--engine".into(),
            "torch".into(),
        ];
        for set in [
            format!("base_model={}", p(&root.join("tiny"))),
            format!("dataset={}", p(&data)),
            format!("output={}", p(&root.join(out))),
        ] {
            args.extend(["--set".into(), set]);
        }
        args.extend(extra.iter().map(|s| s.to_string()));
        litevla(&args)
    };
    // Every refusal exits 2 and says why.
    let refused = |o: std::process::Output, why: &str| {
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains(why), "{err}");
    };
    refused(
        run(
            "v",
            &["--set", r#"lora.targets=["vision"]"#, "--print-command"],
        ),
        "the torch engine trains adapters of the text model",
    );
    // The interpreter is tried first: nothing is prepared for a run that cannot start.
    refused(
        run("m", &["--python", "/no/such/python"]),
        "--python /no/such/python cannot be run",
    );
    assert!(!root.join("m").exists());
    refused(run("n", &["--nproc", "0"]), "--nproc");
    // A torch-only flag without the engine is refused, not ignored.
    let out = format!("output={}", p(&root.join("c")));
    refused(
        litevla(&["fine-tune", "--nproc", "2", "--set", &out]),
        "--nproc is an option of the torch engine",
    );
    refused(run("f", &["--print-command", "--finish"]), "--finish");
    // `--finish` before the printed line ran says what is missing.
    refused(run("g", &["--finish"]), "the torch run has not finished");
}
