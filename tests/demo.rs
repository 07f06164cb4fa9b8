//! `litevla demo --quick` end to end (the CI size), its run manifest and stage skipping, and
//! the drift gate refusing damaged candidates made from the demo's own model.

mod common;

use common::{expect, litevla};
use litevla::export::quantize::type_name;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Every element of every LoRA A and B of the demo's adapter differs from the recipe's seeded
/// initialization (B starts at zero, A at PEFT's kaiming-uniform draw).
fn every_lora_parameter_moved(out: &Path) {
    use candle_core::{DType, Device};
    let recipe = litevla::train::Recipe::parse(litevla::train::recipe::DEMO, "demo", &[]).unwrap();
    let base = out.join("checkpoints/tiny-base");
    let base = base.to_str().unwrap();
    let mut lm = litevla::model::LoadedModel::load(base, &Device::Cpu).unwrap();
    let cfg = recipe.lora.config(base).unwrap();
    let init = litevla::model::lora::LoraAdapter::init(&mut lm.model, cfg, recipe.seed)
        .unwrap()
        .tensors();
    let file = out.join("checkpoints/demo/adapter/adapter_model.safetensors");
    let trained = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
    let mut names: Vec<_> = trained.keys().collect();
    names.sort();
    let mut want: Vec<_> = init.keys().collect();
    want.sort();
    assert_eq!(names, want);
    for (name, t0) in &init {
        let same = t0
            .eq(&trained[name])
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(
            same, 0.0,
            "{name}: {same} elements still at their initial value"
        );
    }
}

/// `litevla demo --quick --scaffold --out OUT EXTRA...`: the shared run's command.
fn quick_scaffold(out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "demo",
        "--quick",
        "--scaffold",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend(extra);
    litevla(&args)
}

/// The quick demo on the scaffold route, run once for this test binary: what it printed and
/// its first `demo.json`. It runs in `$CARGO_TARGET_TMPDIR/demo-scaffold` (`home`) and is kept
/// as `demo-scaffold.pristine` (`out`), which tests read and copy and nothing changes.
struct Demo {
    out: PathBuf,
    home: PathBuf,
    stdout: String,
    stderr: String,
    manifest: serde_json::Value,
}

/// The shared run. Tests that only read it use `out` itself; a test that changes the folder
/// works on a [`copy`], or [`in_place`] when it reruns the demo. A failed run fails every test
/// that asks for it, without running again.
fn scaffold_demo() -> &'static Demo {
    static DEMO: OnceLock<Result<Demo, String>> = OnceLock::new();
    let demo = DEMO.get_or_init(|| {
        let home = Path::new(env!("CARGO_TARGET_TMPDIR")).join("demo-scaffold");
        let out = home.with_extension("pristine");
        for d in [&home, &out] {
            if d.exists() {
                std::fs::remove_dir_all(d).unwrap();
            }
        }
        let run = quick_scaffold(&home, &[]);
        let (stdout, stderr) = (
            String::from_utf8_lossy(&run.stdout).into_owned(),
            String::from_utf8_lossy(&run.stderr).into_owned(),
        );
        if !run.status.success() {
            return Err(format!("the quick demo failed:\n{stdout}\n{stderr}"));
        }
        cp_a(&home, &out);
        let manifest = json(&out.join("demo.json"));
        Ok(Demo {
            out,
            home,
            stdout,
            stderr,
            manifest,
        })
    });
    demo.as_ref().unwrap_or_else(|e| panic!("{e}"))
}

fn cp_a(from: &Path, to: &Path) {
    let st = std::process::Command::new("cp")
        .arg("-a")
        .arg(from)
        .arg(to)
        .status()
        .unwrap();
    assert!(st.success(), "cp -a {} {}", from.display(), to.display());
}

/// A copy of the shared run in `tmp/demo`, for a test that changes it without rerunning the
/// demo's stages (`demo.json` names files relative to the folder).
fn copy(tmp: &Path) -> PathBuf {
    let to = tmp.join("demo");
    cp_a(&scaffold_demo().out, &to);
    to
}

/// Runs `f` on the shared run in the folder it ran in, first restored from the pristine copy,
/// one test at a time: stage keys hash the recipe, which names the run's absolute paths, so a
/// rerun skips stages only there.
fn in_place<T>(f: impl FnOnce(&Path) -> T) -> T {
    static HOME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let demo = scaffold_demo();
    // A test that failed while holding the lock left the folder changed; it is restored anyway.
    let _turn = HOME.lock().unwrap_or_else(|e| e.into_inner());
    if demo.home.exists() {
        std::fs::remove_dir_all(&demo.home).unwrap();
    }
    cp_a(&demo.out, &demo.home);
    f(&demo.home)
}

#[test]
fn quick_demo_runs_every_stage_and_reports_the_table() {
    let Demo {
        out,
        stdout,
        stderr,
        manifest: m,
        ..
    } = scaffold_demo();
    assert_eq!(
        stage_names(m),
        [
            "scaffold",
            "synthesize",
            "fine-tune",
            "merge",
            "export f32",
            "export q8_0",
            "export q4_k_m",
            "validate f32",
            "validate q8_0",
            "validate q4_k_m",
            "sim",
            "bench"
        ]
    );
    // stderr is piped, not a terminal: each stage says when it starts and ends, out of all.
    let names = stage_names(m);
    for (i, name) in names.iter().enumerate() {
        let which = format!("demo: stage {}/{} {name}", i + 1, names.len());
        assert!(
            stderr.contains(&format!("{which} started\n"))
                && stderr.contains(&format!("{which} done in ")),
            "{which}:\n{stderr}"
        );
    }
    for s in m["stages"].as_array().unwrap() {
        assert_eq!(s["skipped"], false);
        for (_, h) in s["outputs"].as_object().unwrap() {
            assert_eq!(h.as_str().unwrap().len(), 64, "{s}");
        }
    }
    // Each stage names the hashes of what it consumed: the exports consumed the merge's output.
    let merged = &stage(m, "merge")["outputs"]["checkpoints/demo-merged"];
    assert_eq!(
        &stage(m, "export q4_k_m")["inputs"]["checkpoints/demo-merged"],
        merged
    );
    // The table: expert, the constant baseline, FP32, and the three exports, with sizes, gate
    // verdicts and figures.
    let table = m["table"].as_array().unwrap();
    let names: Vec<&str> = table
        .iter()
        .map(|r| r["policy"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "expert",
            "constant (train median)",
            "fp32 (candle, merged)",
            "f32 (llama.cpp)",
            "q8_0 (llama.cpp)",
            "q4_k_m (llama.cpp)"
        ]
    );
    assert!(table[0]["sim_success"].as_f64().unwrap() > 0.9);
    // The constant row has its closed loop (its episodes are checked against the CLI's below).
    assert!(table[1]["sim_success"].is_number());
    let fp32 = &table[2];
    for k in ["token_accuracy", "baseline_token_accuracy"] {
        let v = fp32[k].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{k} {v}");
    }
    // The learning proof of the embedded recipe on held-out episodes: at least half the gain
    // measured on this machine (token accuracy 0.81 vs the constant's 0.61, linear MAE 0.034
    // vs 0.206 m/s, seeds 0 and 1 alike; docs/recipes.md). Angular velocity is not learned at
    // this size and is not asserted.
    let f = |v: &serde_json::Value| v.as_f64().unwrap();
    let (acc, acc0) = (
        f(&fp32["token_accuracy"]),
        f(&fp32["baseline_token_accuracy"]),
    );
    assert!(
        acc >= acc0 + 0.10,
        "token accuracy {acc} vs constant {acc0}"
    );
    let (mae, mae0) = (f(&fp32["mae"][0]), f(&fp32["baseline_mae"][0]));
    assert!(mae <= 0.5 * mae0, "linear_x MAE {mae} vs constant {mae0}");
    every_lora_parameter_moved(out);
    // The F32 GGUF drives exactly like candle; the gate passes F32 and Q8_0.
    assert_eq!(table[3]["agreement_with_fp32"].as_f64(), Some(1.0));
    assert_eq!(table[3]["gate"], true);
    assert_eq!(table[4]["gate"], true);
    assert!(table[5]["latency_ms"].as_f64().unwrap() > 0.0);
    let sizes: Vec<u64> = table[3..]
        .iter()
        .map(|r| r["bytes"].as_u64().unwrap())
        .collect();
    assert!(sizes[0] > sizes[1] && sizes[1] > sizes[2], "{sizes:?}");
    assert!(stdout.contains("| q4_k_m (llama.cpp) |") && stdout.contains("Drift gate"));
    for f in [
        "demo.md",
        "reports/sim/success_vs_latency.svg",
        "reports/sim/success_vs_latency.png",
        "reports/validate-q4_k_m/report.md",
        "reports/validate-q4_k_m/heatmap_angular_z.png",
        "checkpoints/demo/loss.png",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    pages_open_in_a_browser(out);
}

/// `--dagger-rounds 1` on the shared run: round 0 is the fine-tune the run made (the same
/// adapter, under its round's name), its merged policy drives two new worlds, and the last
/// fine-tune trains on the demonstrations plus those runs, which everything after it reads.
#[test]
fn a_dagger_round_fine_tunes_again_on_the_policys_runs_labelled_by_the_expert() {
    in_place(|out| {
        let first = json(&out.join("demo.json"));
        let run = quick_scaffold(out, &["--dagger-rounds", "1", "--dagger-runs", "2"]);
        let stderr = String::from_utf8_lossy(&run.stderr);
        // The gate judges the new policy: a verdict either way, never a failure to run.
        assert!(matches!(run.status.code(), Some(0 | 1)), "{stderr}");
        let m = json(&out.join("demo.json"));
        assert_eq!(
            stage_names(&m)[..7],
            [
                "scaffold",
                "synthesize",
                "fine-tune round 0",
                "merge round 0",
                "dagger round 1",
                "fine-tune",
                "merge"
            ]
        );
        assert_eq!(stage(&m, "synthesize")["skipped"], true);
        assert_eq!(
            stage(&m, "fine-tune round 0")["outputs"]["checkpoints/demo-round0/adapter"],
            stage(&first, "fine-tune")["outputs"]["checkpoints/demo/adapter"]
        );
        let dagger = stage(&m, "dagger round 1");
        assert!(dagger["inputs"]
            .get("checkpoints/demo-round0-merged")
            .is_some());
        let agg = &dagger["outputs"]["data/demo-dagger1"];
        assert_eq!(&stage(&m, "fine-tune")["inputs"]["data/demo-dagger1"], agg);
        assert_eq!(m["seeds"]["DAgger round 1 runs"]["master"], 4001);
        assert_eq!(m["seeds"]["DAgger round 1 runs"]["count"], 2);
        // The aggregate: the 16 demonstrations with their split, then the 2 runs in train.
        let demos = litevla::data::Dataset::open(out.join("data/demo")).unwrap();
        let ds = litevla::data::Dataset::open(out.join("data/demo-dagger1")).unwrap();
        assert_eq!(ds.splits().val, demos.splits().val);
        assert_eq!(ds.splits().train.len(), demos.splits().train.len() + 2);
        assert!(ds.splits().train.contains(&16) && ds.splits().train.contains(&17));
        assert!(
            ds.manifest().source.contains("DAgger"),
            "{}",
            ds.manifest().source
        );
    });
}

/// Nothing changed: every stage is skipped and the outputs keep their hashes.
#[test]
fn an_unchanged_rerun_skips_every_stage() {
    in_place(|out| {
        let again = quick_scaffold(out, &[]);
        assert!(again.status.success());
        let stderr = String::from_utf8_lossy(&again.stderr);
        assert!(
            stderr.contains("demo: stage 12/12 bench skipped: unchanged"),
            "{stderr}"
        );
        let m2 = json(&out.join("demo.json"));
        for (a, b) in scaffold_demo().manifest["stages"]
            .as_array()
            .unwrap()
            .iter()
            .zip(m2["stages"].as_array().unwrap())
        {
            assert_eq!(b["skipped"], true, "{}", b["name"]);
            assert_eq!(a["outputs"], b["outputs"]);
        }
    });
}

/// The gate on damaged candidates of the demo's merged model.
#[test]
fn the_gate_fails_wrong_weights_and_refuses_a_wrong_contract() {
    let tmp = tempfile::tempdir().unwrap();
    let out = &scaffold_demo().out;
    let merged = out.join("checkpoints/demo-merged");
    let data = out.join("data/demo");
    let bad = tmp.path().join("bad");
    // 1. Wrong weights under the right contract: the untrained base exported with the
    // trained model's action contract. The gate must see it act differently: exit 1.
    let untrained = untrained_candidate(out, &bad);
    let report = tmp.path().join("report-untrained");
    expect(
        &[
            "validate",
            "--reference",
            merged.to_str().unwrap(),
            "--candidate",
            untrained.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--max-frames",
            "40",
            "--out",
            report.to_str().unwrap(),
        ],
        1,
    );
    let r = json(&report.join("report.json"));
    assert!(r["drift"]["token_agreement"].as_f64().unwrap() < 0.95);
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(
        md.contains("FAIL") && md.contains("act differently from the reference"),
        "{md}"
    );
    assert!(report.join("error_histogram.svg").is_file());
    assert!(report.join("worst").read_dir().unwrap().next().is_some());
    let html = std::fs::read_to_string(report.join("report.html")).unwrap();
    let verdict = html
        .find("class=\"verdict fail\"")
        .expect("a failing verdict");
    assert!(
        verdict < html.find("<h2>").unwrap(),
        "the verdict comes first"
    );
    assert!(html.contains("act differently from the reference"));
    // Each worst frame drawn with the three actions, beside its copy, and inline on the page.
    let drawn = std::fs::read_dir(report.join("worst"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with("-actions.png")
        })
        .count();
    assert!(drawn > 0);
    assert_eq!(html.matches("<div class=\"card\"><img").count(), drawn);
    // The only page of the run with images: each must decode in the browser.
    if let Some(browser) = common::browser::chromium_or_skip() {
        let page = report.join("report.html");
        let images =
            common::browser::render_and_check(&browser, &page, &report.join("report.png"), 3600);
        assert_eq!(
            images, drawn,
            "every drawn worst frame is an image on the page"
        );
    }

    // 2. A wrong action contract (another clamp margin): refused before any frame, exit 2.
    let mut wrong = json(&merged.join("action_contract.json"));
    wrong["clamp_margin"] = serde_json::json!(0.25);
    let wrong_path = tmp.path().join("wrong_contract.json");
    std::fs::write(&wrong_path, serde_json::to_string(&wrong).unwrap()).unwrap();
    let e = litevla(&[
        "export",
        "--model",
        merged.to_str().unwrap(),
        "--out",
        bad.to_str().unwrap(),
        "--name",
        "wrong",
        "--quant",
        "q8_0",
        "--contract",
        wrong_path.to_str().unwrap(),
    ]);
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let report = tmp.path().join("report-contract");
    let v = litevla(&[
        "validate",
        "--reference",
        merged.to_str().unwrap(),
        "--candidate",
        bad.join("wrong-q8_0.gguf").to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--out",
        report.to_str().unwrap(),
    ]);
    assert_eq!(v.status.code(), Some(2));
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(
        md.contains("Could not run") && md.contains("clamp_margin"),
        "{md}"
    );
    assert_eq!(json(&report.join("report.json"))["verdict"]["pass"], false);
}

#[test]
fn validate_flags_reach_the_gate() {
    let tmp = tempfile::tempdir().unwrap();
    check_validate_flags(tmp.path(), &scaffold_demo().out);
}

#[test]
fn sim_cli_reproduces_the_demo_rows() {
    let tmp = tempfile::tempdir().unwrap();
    check_sim_cli_rows(tmp.path(), &scaffold_demo().out);
}

#[test]
fn sensitivity_promotes_tensors_until_the_gate_passes() {
    let tmp = tempfile::tempdir().unwrap();
    check_sensitivity(tmp.path(), &scaffold_demo().out);
}

#[test]
fn recorded_hashes_are_the_files() {
    check_recorded_hashes(&scaffold_demo().out);
}

#[test]
fn a_missing_output_reruns_only_its_stage() {
    in_place(check_missing_output);
}

#[test]
fn a_changed_val_frame_reruns_its_consumers_only() {
    in_place(check_changed_val_frame);
}

#[test]
fn force_reruns_every_stage_to_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    check_force(&copy(tmp.path()), &scaffold_demo().manifest);
}

#[test]
fn a_failing_gate_makes_the_demo_exit_1() {
    in_place(check_failing_gate);
}

/// sha256 of a file, or of a folder as the run manifest defines it (the sha256 of its
/// `sha256sum` listing: "<hex>  <path relative to the folder>" per file, sorted by path):
/// computed here with sha2 directly.
fn sha256(path: &Path) -> String {
    use sha2::{Digest, Sha256};
    fn files(p: &Path, out: &mut Vec<std::path::PathBuf>) {
        if p.is_file() {
            out.push(p.to_path_buf());
            return;
        }
        for e in std::fs::read_dir(p).unwrap() {
            files(&e.unwrap().path(), out);
        }
    }
    let hex = |bytes: &[u8]| format!("{:x}", Sha256::digest(bytes));
    if path.is_file() {
        return hex(&std::fs::read(path).unwrap());
    }
    let mut all = Vec::new();
    files(path, &mut all);
    let mut rows: Vec<(String, String)> = all
        .iter()
        .map(|f| {
            let rel = f.strip_prefix(path).unwrap().to_string_lossy().into_owned();
            (rel, hex(&std::fs::read(f).unwrap()))
        })
        .collect();
    rows.sort();
    let listing: String = rows
        .iter()
        .map(|(rel, h)| format!("{h}  {rel}\n"))
        .collect();
    hex(listing.as_bytes())
}

/// Every hash in demo.json (each stage's inputs and outputs) and in each export manifest
/// (its inputs, text GGUF and mmproj) is the sha256 of the file it names, as it is now.
fn check_recorded_hashes(out: &Path) {
    let m = json(&out.join("demo.json"));
    let mut checked = 0;
    for s in m["stages"].as_array().unwrap() {
        for side in ["inputs", "outputs"] {
            for (rel, h) in s[side].as_object().unwrap() {
                assert_eq!(
                    h.as_str().unwrap(),
                    sha256(&out.join(rel)),
                    "{} {side} {rel}",
                    s["name"]
                );
                checked += 1;
            }
        }
    }
    assert!(
        checked >= 2 * m["stages"].as_array().unwrap().len(),
        "{checked} hashes"
    );
    let manifests: Vec<_> = std::fs::read_dir(out.join("export"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".manifest.json"))
        .collect();
    assert_eq!(manifests.len(), 3, "one manifest per export: {manifests:?}");
    for p in manifests {
        let x = json(&p);
        let mut digests: Vec<&serde_json::Value> = x["inputs"].as_array().unwrap().iter().collect();
        digests.extend([&x["text"], &x["mmproj"]]);
        assert!(
            digests.len() >= 5,
            "{}: config, weights, tokenizer, ...",
            p.display()
        );
        for d in digests {
            let file = Path::new(d["path"].as_str().unwrap());
            assert_eq!(
                d["sha256"].as_str().unwrap(),
                sha256(file),
                "{} in {}",
                file.display(),
                p.display()
            );
            assert_eq!(
                d["bytes"].as_u64().unwrap(),
                std::fs::metadata(file).unwrap().len()
            );
        }
    }
}

/// Sets stage `name`'s recorded hash of output `rel` in demo.json to the file's current hash:
/// as if that stage had produced the file as it is now.
fn record_output(out: &Path, name: &str, rel: &str) {
    let path = out.join("demo.json");
    let mut m = json(&path);
    let stage = m["stages"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .find(|s| s["name"] == name)
        .unwrap_or_else(|| panic!("no stage {name}"));
    assert!(
        stage["outputs"].get(rel).is_some(),
        "{name} has no output {rel}"
    );
    stage["outputs"][rel] = sha256(&out.join(rel)).into();
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

/// The names of a run manifest's stages, in order.
fn stage_names(m: &serde_json::Value) -> Vec<&str> {
    m["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect()
}

/// Stage `name`'s record in a run manifest.
fn stage<'a>(m: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    m["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == name)
        .unwrap_or_else(|| panic!("no stage {name}"))
}

/// The episodes of `split` in the dataset at `data` (its splits.json).
fn split_episodes(data: &Path, split: &str) -> Vec<u64> {
    json(&data.join("splits.json"))[split]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_u64().unwrap())
        .collect()
}

/// Names of the stages a `demo --quick` re-run ran (not skipped), in order.
fn rerun(out: &Path, extra: &[&str]) -> (Vec<String>, serde_json::Value) {
    let run = quick_scaffold(out, extra);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let m = json(&out.join("demo.json"));
    let ran = m["stages"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["skipped"] == false)
        .map(|s| s["name"].as_str().unwrap().to_string())
        .collect();
    (ran, m)
}

/// A stage's own output gone: that stage alone reruns and writes it again; every other stage
/// is skipped.
fn check_missing_output(out: &Path) {
    std::fs::remove_file(out.join("reports/bench.json")).unwrap();
    let (ran, m) = rerun(out, &[]);
    assert_eq!(ran, ["bench"]);
    assert!(out.join("reports/bench.json").is_file());
    assert_eq!(
        stage(&m, "bench")["outputs"]["reports/bench.json"]
            .as_str()
            .unwrap(),
        sha256(&out.join("reports/bench.json"))
    );
}

/// The dataset changed under a stage that considers it current (two different held-out
/// frames swapped, recorded as synthesize's output, as when a user brings their own data):
/// every stage that reads the dataset reruns (fine-tune, the three validates, bench). The
/// fine-tune trains on the train split only, so its adapter and contract come out byte-equal
/// and nothing downstream of them (merge, the exports, sim) reruns.
fn check_changed_val_frame(out: &Path) {
    let data = out.join("data/demo");
    let val = split_episodes(&data, "val");
    let frames = std::fs::read_to_string(data.join("frames.jsonl")).unwrap();
    let images: Vec<std::path::PathBuf> = frames
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|r| val.contains(&r["episode"].as_u64().unwrap()))
        .map(|r| data.join(r["image"].as_str().unwrap()))
        .collect();
    // The first held-out frame and the first one that differs from it (a robot that has not
    // moved yet, or a stop task, sees the same picture for many steps).
    let a = &images[0];
    let bytes_a = std::fs::read(a).unwrap();
    let (b, bytes_b) = images[1..]
        .iter()
        .map(|p| (p, std::fs::read(p).unwrap()))
        .find(|(_, bytes)| *bytes != bytes_a)
        .expect("two different held-out frames");
    std::fs::write(a, &bytes_b).unwrap();
    std::fs::write(b, &bytes_a).unwrap();
    record_output(out, "synthesize", "data/demo");
    let before = json(&out.join("demo.json"));
    let (ran, m) = rerun(out, &[]);
    assert_eq!(
        ran,
        [
            "fine-tune",
            "validate f32",
            "validate q8_0",
            "validate q4_k_m",
            "bench"
        ]
    );
    for rel in ["checkpoints/demo/adapter", "checkpoints/demo/contract.json"] {
        assert_eq!(
            stage(&m, "fine-tune")["outputs"][rel],
            stage(&before, "fine-tune")["outputs"][rel],
            "{rel}: training read a held-out frame"
        );
    }
}

/// `--force` reruns every stage, even with nothing changed; the deterministic ones (all but
/// the timed reports) write the same bytes as the first run.
fn check_force(out: &Path, first: &serde_json::Value) {
    let (ran, m) = rerun(out, &["--force"]);
    assert_eq!(ran, stage_names(first));
    for (a, b) in first["stages"]
        .as_array()
        .unwrap()
        .iter()
        .zip(m["stages"].as_array().unwrap())
    {
        let name = a["name"].as_str().unwrap();
        if ["scaffold", "synthesize", "merge"].contains(&name) || name.starts_with("export") {
            assert_eq!(a["outputs"], b["outputs"], "{name}");
        }
    }
}

/// A gate verdict that fails (the Q8_0 report marked failed, recorded as that stage's output):
/// the demo says so in demo.json and exits 1.
fn check_failing_gate(out: &Path) {
    let rel = "reports/validate-q8_0/report.json";
    let mut r = json(&out.join(rel));
    assert_eq!(r["verdict"]["pass"], true);
    r["verdict"]["pass"] = false.into();
    std::fs::write(out.join(rel), serde_json::to_string_pretty(&r).unwrap()).unwrap();
    record_output(out, "validate q8_0", rel);
    expect(
        &[
            "demo",
            "--quick",
            "--scaffold",
            "--out",
            out.to_str().unwrap(),
        ],
        1,
    );
    let m = json(&out.join("demo.json"));
    assert_eq!(m["verdict"], false);
    assert!(m["stages"]
        .as_array()
        .unwrap()
        .iter()
        .all(|s| s["skipped"] == true));
}

/// Wrong weights under the right contract: the demo's untrained base exported to `dir` at
/// Q8_0 with the trained model's action contract.
fn untrained_candidate(out: &Path, dir: &Path) -> PathBuf {
    expect(
        &[
            "export",
            "--model",
            out.join("checkpoints/tiny-base").to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
            "--name",
            "untrained",
            "--quant",
            "q8_0",
            "--contract",
            out.join("checkpoints/demo-merged/action_contract.json")
                .to_str()
                .unwrap(),
        ],
        0,
    );
    dir.join("untrained-q8_0.gguf")
}

/// `litevla validate` with `args`, writing to `tmp/name`: exit code and report.json.
fn validate_cli(tmp: &Path, name: &str, args: &[&str]) -> (Option<i32>, serde_json::Value) {
    let report = tmp.join(name);
    let mut all = vec!["validate", "--out", report.to_str().unwrap()];
    all.extend(args);
    let v = litevla(&all);
    let r = json(&report.join("report.json"));
    (v.status.code(), r)
}

/// validate's flags reach the gate: `--reference-adapter` (base + trained adapter is the
/// merged model: full agreement), `--split` / `--stride` pick the frames (counted here from
/// splits.json and frames.jsonl), and the threshold flags and file decide the verdict.
fn check_validate_flags(tmp: &Path, out: &Path) {
    let data = out.join("data/demo");
    let (data_s, base, merged) = (
        data.to_str().unwrap(),
        out.join("checkpoints/tiny-base"),
        out.join("checkpoints/demo-merged"),
    );
    // The adapter as shipped: its folder with the contract it trained with.
    let adapter = tmp.join("adapter-with-contract");
    std::fs::create_dir_all(&adapter).unwrap();
    for e in std::fs::read_dir(out.join("checkpoints/demo/adapter")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), adapter.join(e.file_name())).unwrap();
    }
    std::fs::copy(
        out.join("checkpoints/demo/contract.json"),
        adapter.join("contract.json"),
    )
    .unwrap();
    let train = split_episodes(&data, "train");
    let n_train = std::fs::read_to_string(data.join("frames.jsonl"))
        .unwrap()
        .lines()
        .filter(|l| {
            let r: serde_json::Value = serde_json::from_str(l).unwrap();
            train.contains(&r["episode"].as_u64().unwrap())
        })
        .count();
    let stride = 25;
    let pair = [
        "--reference",
        base.to_str().unwrap(),
        "--candidate",
        merged.to_str().unwrap(),
        "--data",
        data_s,
        "--split",
        "train",
        "--stride",
        "25",
    ];
    let with_adapter = [
        &pair[..],
        &["--reference-adapter", adapter.to_str().unwrap()],
    ]
    .concat();
    let (code, r) = validate_cli(tmp, "report-adapter", &with_adapter);
    assert_eq!(code, Some(0), "{r}");
    assert_eq!(r["split"], "train");
    assert_eq!(
        r["frames"].as_u64(),
        Some(n_train.div_ceil(stride) as u64),
        "{n_train} train frames"
    );
    assert_eq!(r["drift"]["token_agreement"].as_f64(), Some(1.0));
    // Without it the reference is the bare base, which has no action contract: could not run.
    let (code, r) = validate_cli(tmp, "report-no-adapter", &pair);
    assert_eq!(code, Some(2), "{r}");
    assert!(r["error"].as_str().unwrap().contains("contract"), "{r}");

    // The untrained candidate fails the default gate; loose thresholds pass it, from
    // flags or from a file, and a flag overrides the file.
    let bad = untrained_candidate(out, &tmp.join("bad"));
    let cand = [
        "--reference",
        merged.to_str().unwrap(),
        "--candidate",
        bad.to_str().unwrap(),
        "--data",
        data_s,
        "--max-frames",
        "10",
    ];
    let loose_flags = [
        "--max-disagreement",
        "1",
        "--max-abs-error",
        "linear_x=100",
        "--max-abs-error",
        "angular_z=100",
    ];
    let (code, r) = validate_cli(tmp, "report-strict", &cand);
    assert_eq!(code, Some(1), "{r}");
    let (code, r) = validate_cli(tmp, "report-loose", &[&cand[..], &loose_flags].concat());
    assert_eq!(code, Some(0), "{r}");
    assert_eq!(r["thresholds"]["max_disagreement"].as_f64(), Some(1.0));
    assert_eq!(
        r["thresholds"]["max_abs_error"]["angular_z"].as_f64(),
        Some(100.0)
    );
    let file = tmp.join("loose.toml");
    std::fs::write(
        &file,
        "max_disagreement = 1.0\nmax_extra_refusals = 1.0\n\n[max_abs_error]\nlinear_x = 100.0\nangular_z = 100.0\n",
    )
    .unwrap();
    let from_file = [&cand[..], &["--thresholds", file.to_str().unwrap()]].concat();
    let (code, r) = validate_cli(tmp, "report-file", &from_file);
    assert_eq!(code, Some(0), "{r}");
    let overridden = [&from_file[..], &["--max-disagreement", "0"]].concat();
    let (code, r) = validate_cli(tmp, "report-override", &overridden);
    assert_eq!(code, Some(1), "{r}");
    assert_eq!(r["thresholds"]["max_disagreement"].as_f64(), Some(0.0));
}

/// `litevla sim` from the command line on the demo's world (`--data`), seed and episode count
/// at 0 ms reproduces the demo's own rows: the expert, the constant baseline (the median of the
/// demo data's train split), and the two policies given with
/// `--policy` (the merged checkpoint in candle, the Q4_K_M GGUF in llama.cpp; the closed loop
/// runs on simulated time, so both engines are deterministic here).
fn check_sim_cli_rows(tmp: &Path, out: &Path) {
    let report = tmp.join("sim-cli");
    let merged = out.join("checkpoints/demo-merged");
    let q4 = out.join("export/demo-q4_k_m.gguf");
    let run = litevla(&[
        "sim",
        "--policy",
        merged.to_str().unwrap(),
        "--policy",
        q4.to_str().unwrap(),
        "--data",
        out.join("data/demo").to_str().unwrap(),
        "--constant-baseline",
        "--episodes",
        "2",
        "--latency-ms",
        "0",
        "--seed",
        "1000",
        "--out",
        report.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let demo = json(&out.join("reports/sim/sim.json"));
    let cli = json(&report.join("sim.json"));
    let cli = cli.as_array().unwrap();
    let names: Vec<&str> = cli.iter().map(|r| r["policy"].as_str().unwrap()).collect();
    assert_eq!(names[0], "expert");
    assert!(names[1].starts_with("constant ("), "{names:?}");
    assert_eq!(names[2..], [merged.to_str().unwrap(), q4.to_str().unwrap()]);
    for (row, demo_name) in
        cli.iter()
            .zip(["expert", names[1], "fp32 (candle)", "q4_k_m (llama.cpp)"])
    {
        let want = demo
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["policy"] == demo_name && r["latency_ms"] == 0)
            .unwrap_or_else(|| panic!("the demo's {demo_name} row at 0 ms"));
        assert_eq!(row["latency_ms"], 0);
        assert_eq!(row["summary"], want["summary"], "{demo_name}");
    }
    assert!(stdout.contains("| expert | 0 ms |"), "{stdout}");
}

fn export_tb(model: &str, out: &Path, args: &[&str]) {
    let mut all = vec![
        "export",
        "--model",
        model,
        "--out",
        out.to_str().unwrap(),
        "--name",
        "tb",
    ];
    all.extend(args);
    let e = litevla(&all);
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
}

/// Every page the quick demo wrote, rendered in headless Chromium: no console error, every
/// image decoded, the charts inline. The demo's own page and its rendering are kept as CI
/// artifacts in `$LITEVLA_CI_ARTIFACTS` when set.
fn pages_open_in_a_browser(out: &Path) {
    let demo = std::fs::read_to_string(out.join("demo.html")).unwrap();
    let pages = [
        "demo.html",
        "checkpoints/tiny-pretrain/report.html",
        "checkpoints/demo/report.html",
        "reports/validate-f32/report.html",
        "reports/validate-q8_0/report.html",
        "reports/validate-q4_k_m/report.html",
        "reports/sim/sim.html",
        "reports/bench.html",
    ];
    for page in &pages[1..] {
        if out.join(page).is_file() {
            assert!(
                demo.contains(&format!("href=\"{page}\"")),
                "demo.html links {page}"
            );
        }
    }
    for page in [
        "checkpoints/demo/report.html",
        "reports/sim/sim.html",
        "reports/bench.html",
    ] {
        let html = std::fs::read_to_string(out.join(page)).unwrap();
        assert!(
            html.contains("<svg") && html.contains("class=\"verdict"),
            "{page}"
        );
    }
    // The page leads with how the policies drive: the closed-loop sentence, the chart against
    // latency, and the strip of one held-out run, before the table.
    let front = &demo[..demo.find("Every policy").expect("the table's section")];
    assert!(
        front.contains("In closed loop on") && front.contains("<svg"),
        "demo.html front: {front}"
    );
    let strip = json(&out.join("reports/sim/strip.json"));
    let frames = strip["frames"].as_array().unwrap().len();
    assert_eq!(front.matches("<div class=\"card\"><img").count(), frames);
    let Some(browser) = common::browser::chromium_or_skip() else {
        return;
    };
    for page in pages {
        let path = out.join(page);
        if !path.is_file() {
            assert_ne!(page, "demo.html");
            continue;
        }
        let png = path.with_extension("png");
        common::browser::render_and_check(&browser, &path, &png, 2400);
    }
    if let Some(dir) = std::env::var_os("LITEVLA_CI_ARTIFACTS") {
        let dir = Path::new(&dir).join("quick-demo");
        std::fs::create_dir_all(&dir).unwrap();
        for f in ["demo.html", "demo.png"] {
            std::fs::copy(out.join(f), dir.join(f)).unwrap();
        }
    }
}

/// `validate --sensitivity` on the untrained base under the trained contract: random weights
/// decide on tiny logit margins, so an all-Q2_K file fails the gate and the search has to
/// promote tensors to Q8_0 until it passes. Swept by tensor, then by layer.
fn check_sensitivity(tmp: &Path, demo: &Path) {
    let model = tmp.join("untrained-model");
    std::fs::create_dir_all(&model).unwrap();
    for e in std::fs::read_dir(demo.join("checkpoints/tiny-base")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), model.join(e.file_name())).unwrap();
    }
    let contract = demo.join("checkpoints/demo-merged/action_contract.json");
    std::fs::copy(&contract, model.join("action_contract.json")).unwrap();
    let (m, data) = (model.to_str().unwrap(), demo.join("data/demo"));
    let f32_dir = tmp.join("untrained-f32");
    export_tb(m, &f32_dir, &["--quant", "f32"]);
    let f32_text = f32_dir.join("tb-f32.gguf");
    let frames = ["--data", data.to_str().unwrap(), "--max-frames", "6"];
    let by_tensor = [
        "blk.0.attn_k",
        "blk.0.attn_output",
        "blk.0.attn_q",
        "blk.0.attn_v",
        "blk.0.ffn_down",
        "blk.0.ffn_gate",
        "blk.0.ffn_up",
    ];
    let sweep = |group_by: &str, want: &[(&str, usize)]| {
        let sens = tmp.join(format!("sensitivity-{group_by}"));
        let mut args = vec![
            "validate",
            "--sensitivity",
            "--reference",
            m,
            "--f32",
            f32_text.to_str().unwrap(),
            "--type",
            "q2_k",
            "--group-by",
            group_by,
            "--out",
            sens.to_str().unwrap(),
        ];
        args.extend(frames);
        let stdout = expect(&args, 0);
        let s = json(&sens.join("sensitivity.json"));
        assert_eq!(s["group_by"], group_by);
        let mut got: Vec<(String, usize)> = s["groups"]
            .as_array()
            .unwrap()
            .iter()
            .map(|g| {
                let members = g["tensors"].as_array().unwrap();
                (g["group"].as_str().unwrap().to_string(), members.len())
            })
            .collect();
        got.sort();
        let want: Vec<(String, usize)> = want.iter().map(|(g, n)| (g.to_string(), *n)).collect();
        assert_eq!(got, want, "{group_by}");
        check_promotions(&s, &sens, &stdout);
        check_recommended_pair(tmp, m, &sens, &frames);
        (sens, s)
    };
    // 2 text layers x 7 + embeddings + output, 2 vision layers x 6 + projector.
    let mut tensors: Vec<(String, usize)> = Vec::new();
    for layer in ["blk.0", "blk.1"] {
        for t in by_tensor {
            tensors.push((t.replace("blk.0", layer), 1));
        }
    }
    for layer in ["v.blk.0", "v.blk.1"] {
        for t in [
            "attn_k", "attn_out", "attn_q", "attn_v", "ffn_down", "ffn_up",
        ] {
            tensors.push((format!("{layer}.{t}"), 1));
        }
    }
    for t in ["mm.model.fc", "output", "token_embd"] {
        tensors.push((t.into(), 1));
    }
    tensors.sort();
    let want: Vec<(&str, usize)> = tensors.iter().map(|(g, n)| (g.as_str(), *n)).collect();
    let (sens, s) = sweep("tensor", &want);
    let bytes = |c: &serde_json::Value| {
        c["text_bytes"].as_u64().unwrap() + c["mmproj_bytes"].as_u64().unwrap()
    };
    assert!(
        bytes(&s["recommended"]) < bytes(&s["files"][1]),
        "tensor by tensor the search ends below Q8_0"
    );
    let html = std::fs::read_to_string(sens.join("sensitivity.html")).unwrap();
    assert!(html.contains("Tensors, most sensitive first"));
    for f in [
        "sensitivity_groups.png",
        "sensitivity_kl.svg",
        "sensitivity_sizes.svg",
    ] {
        assert!(sens.join(f).is_file(), "{f}");
    }
    if let Some(browser) = common::browser::chromium_or_skip() {
        let page = sens.join("sensitivity.html");
        common::browser::render_and_check(&browser, &page, &sens.join("sensitivity.png"), 2400);
        assert!(html.contains("class=\"verdict pass\""));
    }
    let md = std::fs::read_to_string(sens.join("sensitivity.md")).unwrap();
    assert!(
        md.contains("**Recommended: top ") && md.contains("| all q2_k |"),
        "{md}"
    );
    // By layer: each block's tensors together, the rest alone.
    let (sens, _) = sweep(
        "layer",
        &[
            ("blk.0", 7),
            ("blk.1", 7),
            ("mm.model.fc", 1),
            ("output", 1),
            ("token_embd", 1),
            ("v.blk.0", 6),
            ("v.blk.1", 6),
        ],
    );
    let md = std::fs::read_to_string(sens.join("sensitivity.md")).unwrap();
    assert!(md.contains("## Layers, most sensitive first"), "{md}");
}

/// The files judged, and the search's overrides: the top-ranked groups' tensors at q8_0, in
/// rank order, over the q2_k base; one fewer group was tried and failed.
fn check_promotions(s: &serde_json::Value, sens: &Path, stdout: &str) {
    let files = s["files"].as_array().unwrap();
    let names: Vec<&str> = files.iter().map(|f| f["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["f32", "q8_0", "q4_k_m", "all q2_k"]);
    let bytes = |c: &serde_json::Value| {
        c["text_bytes"].as_u64().unwrap() + c["mmproj_bytes"].as_u64().unwrap()
    };
    // The F32 GGUF drives exactly like candle; the harsh base fails, so promotion is needed.
    assert_eq!(files[0]["moved"]["disagreement"].as_f64(), Some(0.0));
    assert_eq!(files[3]["pass"], false, "{stdout}");
    // The action tokens' KL is measured from the F32 pair itself: 0 there, above 0 once
    // everything is at q2_k.
    let kl = |c: &serde_json::Value| c["moved"]["mean_kl"].as_f64().unwrap();
    assert_eq!(kl(&files[0]), 0.0, "{stdout}");
    assert!(kl(&files[3]) > 0.0, "{stdout}");
    // Ties in disagreement and codec distance go to the larger KL.
    let groups = s["groups"].as_array().unwrap();
    for w in groups.windows(2) {
        let key = |g: &serde_json::Value| {
            let m = &g["moved"];
            (m["disagreement"].as_f64(), m["mean_bins"].as_f64())
        };
        if key(&w[0]) == key(&w[1]) {
            assert!(
                kl(&w[0]) >= kl(&w[1]),
                "{} before {}",
                w[0]["group"],
                w[1]["group"]
            );
        }
    }
    let rec = &s["recommended"];
    assert_eq!(rec["pass"], true);
    // Whole layers at q8_0 can add up to the Q8_0 file itself.
    assert!(
        bytes(rec) <= bytes(&files[1]) && bytes(&files[1]) < bytes(&files[0]),
        "{stdout}"
    );
    let ov: Vec<&str> = rec["overrides"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o.as_str().unwrap())
        .collect();
    let (last, promoted) = ov.split_last().unwrap();
    assert_eq!(*last, ".*=q2_k");
    assert!(!promoted.is_empty());
    let ranked: Vec<String> = groups
        .iter()
        .flat_map(|g| g["tensors"].as_array().unwrap())
        .map(|m| format!("^{}$=q8_0", regex::escape(m["tensor"].as_str().unwrap())))
        .collect();
    assert_eq!(promoted, &ranked[..promoted.len()]);
    let k = groups
        .iter()
        .scan(0, |n, g| {
            *n += g["tensors"].as_array().unwrap().len();
            Some(*n)
        })
        .position(|n| n == promoted.len())
        .expect("whole groups promoted")
        + 1;
    assert_eq!(rec["name"], format!("top {k} -> q8_0"));
    if k > 1 {
        let fewer = format!("top {} -> q8_0", k - 1);
        let tried = s["search"].as_array().unwrap();
        assert!(
            tried
                .iter()
                .any(|c| c["name"] == fewer.as_str() && c["pass"] == false),
            "{stdout}"
        );
    }
    // The written pair holds those types (read back with candle's GGUF reader).
    let mut checked = 0;
    for f in [
        sens.join("tb-q4_k_m.gguf"),
        sens.join("mmproj-tb-q4_k_m.gguf"),
    ] {
        for (name, (ty, _)) in litevla::export::tensor_types(&f).unwrap() {
            let Some(m) = groups
                .iter()
                .flat_map(|g| g["tensors"].as_array().unwrap())
                .find(|m| m["tensor"] == name.as_str())
            else {
                continue; // not swept (norms, biases, ...)
            };
            checked += 1;
            let exact = format!("^{}$=", regex::escape(&name));
            let want = if promoted.iter().any(|o| o.starts_with(&exact)) {
                "q8_0"
            } else {
                m["ggml_type"].as_str().unwrap()
            };
            assert_eq!(type_name(ty), Some(want), "{name} in {}", f.display());
        }
    }
    assert_eq!(
        checked,
        ranked.len(),
        "every swept tensor is in the written pair"
    );
}

/// The gate passes the recommended pair on the same frames, and one export command with the
/// overrides file reproduces the pair byte for byte.
fn check_recommended_pair(tmp: &Path, m: &str, sens: &Path, frames: &[&str]) {
    let text = sens.join("tb-q4_k_m.gguf");
    let report = sens.join("report-mixed");
    let mut args = vec![
        "validate",
        "--reference",
        m,
        "--candidate",
        text.to_str().unwrap(),
        "--out",
        report.to_str().unwrap(),
    ];
    args.extend(frames);
    expect(&args, 0);
    let repro = tmp.join("repro");
    let _ = std::fs::remove_dir_all(&repro);
    let overrides = sens.join("overrides.txt");
    export_tb(
        m,
        &repro,
        &[
            "--quant",
            "q4_k_m",
            "--mmproj-quant",
            "q4_k_m",
            "--tensor-type-file",
            overrides.to_str().unwrap(),
        ],
    );
    for f in ["tb-q4_k_m.gguf", "mmproj-tb-q4_k_m.gguf"] {
        assert!(
            std::fs::read(repro.join(f)).unwrap() == std::fs::read(sens.join(f)).unwrap(),
            "{f} differs from the sweep's"
        );
    }
}

/// `--recipe` and `--world` files are read before any stage: a recipe with an unknown key and
/// a missing world each fail naming the file, with no stage run.
#[test]
fn a_bad_demo_recipe_or_world_fails_before_any_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let recipe = tmp.path().join("bad.toml");
    let text = litevla::train::recipe::DEMO.replace("[lora]", "[lora]\nrank = 8");
    std::fs::write(&recipe, text).unwrap();
    let out = tmp.path().join("demo");
    // The demo's stderr with `flag file`; it must fail.
    let fails = |flag: &str, file: &Path| {
        let r = litevla(&[
            "demo",
            "--quick",
            "--out",
            out.to_str().unwrap(),
            flag,
            file.to_str().unwrap(),
        ]);
        assert!(!r.status.success());
        String::from_utf8_lossy(&r.stderr).into_owned()
    };
    let err = fails("--recipe", &recipe);
    assert!(err.contains("bad.toml") && err.contains("rank"), "{err}");
    let err = fails("--world", &tmp.path().join("no-such-world.toml"));
    assert!(err.contains("no-such-world.toml"), "{err}");
    let err = fails("--base", &tmp.path().join("no-such-base"));
    assert!(err.contains("no-such-base"), "{err}");
    assert!(!out.join("demo.json").exists());
    // A given base is not pretrained again.
    let both = expect(
        &[
            "demo",
            "--base",
            "b",
            "--pretrain-steps",
            "5",
            "--out",
            out.to_str().unwrap(),
        ],
        2,
    );
    assert!(both.contains("--pretrain-steps"), "{both}");
}

/// The committed pretrained stand-in base (checkpoints/tiny-pretrained/model, remade by
/// scripts/pretrained-base.sh; tests/pretrained_base.rs checks it against its provenance).
fn pretrained_base() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/tiny-pretrained/model")
}

/// The default demo at the quick size, the steering route on the committed pretrained base:
/// the FP32 and Q4_K_M policies reach go-to targets the constant command never reaches, and
/// the FP32 turn-rate error is well below the constant's. The margins are at most half the
/// smaller gain of two LoRA seeds measured on this base (docs/demo.md, "The steering route in
/// CI"): go-to success FP32 11/16 and 7/16, Q4_K_M 10/16 and 8/16, against the constant's 0/16
/// (20 held-out episodes), free-running angular_z MAE 0.370x and 0.366x the constant's; so at
/// least 20 points of go-to success over the constant for both and at most 0.68x its error.
#[test]
fn the_quick_demo_on_the_pretrained_base_steers() {
    let base = pretrained_base();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let path = |p: &Path| p.to_str().unwrap().to_string();
    let o = path(&out);
    // The default route: no --base, --recipe, --world or --train-steps.
    let demo = ["demo", "--quick", "--out", &o];
    expect(&demo, 0);
    let m = json(&out.join("demo.json"));
    // The committed base replaces scaffold and pretraining; the fine-tune records its hash, and
    // the scenes it was pretrained on (its summary.json) join the seed check.
    assert_eq!(stage_names(&m)[0], "synthesize");
    let ins = stage(&m, "fine-tune")["inputs"].as_object().unwrap();
    assert_eq!(ins[base.to_str().unwrap()].as_str().unwrap().len(), 64);
    let record = json(&base.parent().unwrap().join("summary.json"));
    assert_eq!(
        m["seeds"]["pretrain scenes"]["master"],
        record["scene_seed"]
    );
    assert_eq!(m["seeds"]["pretrain scenes"]["count"], record["scenes"]);
    let fp32 = &m["table"][2];
    assert_eq!(fp32["policy"], "fp32 (candle, merged)");
    let f = |v: &serde_json::Value| v.as_f64().unwrap();
    let (mae, mae0) = (f(&fp32["mae"][1]), f(&fp32["baseline_mae"][1]));
    assert!(mae <= 0.68 * mae0, "angular_z MAE {mae} vs constant {mae0}");

    // Closed loop on 20 held-out episodes at 0 ms: FP32 (candle) and Q4_K_M (llama.cpp)
    // against the constant command.
    let report = tmp.path().join("sim");
    let (merged, q4, data, rep) = (
        path(&out.join("checkpoints/demo-merged")),
        path(&out.join("export/demo-q4_k_m.gguf")),
        path(&out.join("data/demo")),
        path(&report),
    );
    let sim = [
        "sim",
        "--policy",
        &merged,
        "--policy",
        &q4,
        "--data",
        &data,
        "--constant-baseline",
        "--episodes",
        "20",
        "--latency-ms",
        "0",
        "--out",
        &rep,
    ];
    expect(&sim, 0);
    let rows = json(&report.join("sim.json"));
    let goto = |i: usize| f(&rows[i]["summary"]["goto_success_rate"]);
    assert!(rows[1]["policy"]
        .as_str()
        .unwrap()
        .starts_with("constant ("));
    for (i, name) in [(2, "FP32"), (3, "Q4_K_M")] {
        assert!(
            goto(i) >= goto(1) + 0.20,
            "{name} go-to success {} vs the constant's {}",
            goto(i),
            goto(1)
        );
    }

    // Calibration on this policy's train frames (the merged folder: exported to F32 first, in
    // a staging folder that goes away): every text and (with --vision) vision weight, and an
    // export with it that is another file than the plain Q4_K_M (an ignored imatrix would give
    // the same bytes).
    // Whether it drifts less is not asserted: on this policy it moves one to three of the 145
    // val frames either way (docs/calibrate.md).
    let im = tmp.path().join("demo.imatrix.gguf");
    let ims = path(&im);
    let said = expect(
        &[
            "calibrate",
            "--model",
            &merged,
            "--data",
            &data,
            "--vision",
            "--out",
            &ims,
        ],
        0,
    );
    assert!(said.contains("frames"), "{said}");
    assert!(!tmp
        .path()
        .join("demo.imatrix.gguf.f32-export.partial")
        .exists());
    let m = litevla::calibrate::Imatrix::read(&im).unwrap();
    for w in [
        "blk.0.attn_q.weight",
        "blk.1.ffn_down.weight",
        "v.blk.0.attn_q.weight",
    ] {
        assert!(
            m.entries.contains_key(w),
            "no {w} in {:?}",
            m.entries.keys()
        );
    }
    let train = litevla::data::Dataset::open(&data)
        .unwrap()
        .rows(litevla::data::Split::Train)
        .unwrap()
        .count();
    assert_eq!(m.provenance["frames"], train.to_string());
    assert_eq!(m.provenance["split"], "train");
    let cal = tmp.path().join("cal");
    let cals = path(&cal);
    expect(
        &[
            "export",
            "--model",
            &merged,
            "--quant",
            "q4_k_m",
            "--name",
            "demo",
            "--imatrix",
            &ims,
            "--out",
            &cals,
        ],
        0,
    );
    let sha = |p: &Path| litevla::artifact::FileDigest::of(p).unwrap().sha256;
    let cal_q4 = cal.join("demo-q4_k_m.gguf");
    assert_ne!(sha(&cal_q4), sha(Path::new(&q4)));
    // The gate's record names the imatrix and the frames it was calibrated on.
    let v = tmp.path().join("v-cal");
    let o = litevla(&[
        "validate",
        "--reference",
        &merged,
        "--candidate",
        &path(&cal_q4),
        "--data",
        &data,
        "--out",
        &path(&v),
    ]);
    assert!(matches!(o.status.code(), Some(0 | 1)), "{o:?}");
    let rec = json(&v.join("release.json"));
    assert_eq!(rec["imatrix"]["file"]["sha256"], sha(&im).as_str());
    assert_eq!(
        rec["imatrix"]["calibration"]["frames_sha256"],
        m.provenance["frames_sha256"].as_str()
    );
}
