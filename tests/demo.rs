//! `litevla demo --quick` end to end (the CI size), its run manifest and stage skipping, and
//! the drift gate refusing damaged candidates made from the demo's own model.

use std::path::Path;
use std::process::Command;

fn litevla(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_litevla"))
        .args(args)
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .expect("run litevla")
}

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

#[test]
fn quick_demo_runs_every_stage_records_hashes_and_skips_unchanged_stages() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let o = out.to_str().unwrap();
    let run = litevla(&["demo", "--quick", "--out", o]);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let m = json(&out.join("demo.json"));
    let stages: Vec<&str> = m["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        stages,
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
    for s in m["stages"].as_array().unwrap() {
        assert_eq!(s["skipped"], false);
        for (_, h) in s["outputs"].as_object().unwrap() {
            assert_eq!(h.as_str().unwrap().len(), 64, "{s}");
        }
    }
    // Each stage names the hashes of what it consumed: the exports consumed the merge's output.
    let merged = &m["stages"][3]["outputs"]["checkpoints/demo-merged"];
    assert_eq!(&m["stages"][6]["inputs"]["checkpoints/demo-merged"], merged);
    // The table: expert, FP32, and the three exports, with sizes, gate verdicts and figures.
    let table = m["table"].as_array().unwrap();
    let names: Vec<&str> = table
        .iter()
        .map(|r| r["policy"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "expert",
            "fp32 (candle, merged)",
            "f32 (llama.cpp)",
            "q8_0 (llama.cpp)",
            "q4_k_m (llama.cpp)"
        ]
    );
    assert!(table[0]["sim_success"].as_f64().unwrap() > 0.9);
    let fp32 = &table[1];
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
    every_lora_parameter_moved(&out);
    // The F32 GGUF drives exactly like candle; the gate passes F32 and Q8_0.
    assert_eq!(table[2]["agreement_with_fp32"].as_f64(), Some(1.0));
    assert_eq!(table[2]["gate"], true);
    assert_eq!(table[3]["gate"], true);
    assert!(table[4]["latency_ms"].as_f64().unwrap() > 0.0);
    let sizes: Vec<u64> = table[2..]
        .iter()
        .map(|r| r["bytes"].as_u64().unwrap())
        .collect();
    assert!(sizes[0] > sizes[1] && sizes[1] > sizes[2], "{sizes:?}");
    assert!(stdout.contains("| q4_k_m (llama.cpp) |") && stdout.contains("Drift gate"));
    for f in [
        "demo.md",
        "reports/sim/success_vs_latency.svg",
        "reports/validate-q4_k_m/report.md",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }

    // Nothing changed: every stage is skipped and the outputs keep their hashes.
    let again = litevla(&["demo", "--quick", "--out", o]);
    assert!(again.status.success());
    let m2 = json(&out.join("demo.json"));
    for (a, b) in m["stages"]
        .as_array()
        .unwrap()
        .iter()
        .zip(m2["stages"].as_array().unwrap())
    {
        assert_eq!(b["skipped"], true, "{}", b["name"]);
        assert_eq!(a["outputs"], b["outputs"]);
    }

    // The gate on damaged candidates of the same merged model.
    let merged = out.join("checkpoints/demo-merged");
    let data = out.join("data/demo");
    let bad = tmp.path().join("bad");
    // 1. Wrong weights under the right contract: the untrained base exported with the
    // trained model's action contract. The gate must see it act differently: exit 1.
    let e = litevla(&[
        "export",
        "--model",
        out.join("checkpoints/tiny-base").to_str().unwrap(),
        "--out",
        bad.to_str().unwrap(),
        "--name",
        "untrained",
        "--quant",
        "q8_0",
        "--contract",
        merged.join("action_contract.json").to_str().unwrap(),
    ]);
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let report = tmp.path().join("report-untrained");
    let v = litevla(&[
        "validate",
        "--reference",
        merged.to_str().unwrap(),
        "--candidate",
        bad.join("untrained-q8_0.gguf").to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--max-frames",
        "40",
        "--out",
        report.to_str().unwrap(),
    ]);
    assert_eq!(
        v.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&v.stdout)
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
