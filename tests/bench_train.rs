//! `litevla bench-train` on the tiny scaffold: it runs, our kernels and candle's composed ops
//! compute the same loss, and (opt-in, LITEVLA_PYTHON_TESTS=1: needs torch + peft) the
//! PyTorch script runs the same sequence, so its first loss (B = 0: the base model's loss)
//! matches litevla's.

mod common;

/// `bench-train` on the tiny scaffold, with the PyTorch step under `python` when given: its
/// JSON report.
fn bench(python: Option<&str>) -> serde_json::Value {
    let tmp = tempfile::tempdir().unwrap();
    let (model, _) = common::model::tiny(tmp.path());
    let json = tmp.path().join("bench.json");
    let mut cmd = common::bin();
    cmd.args([
        "bench-train",
        "--steps",
        "2",
        "--warmup",
        "1",
        "--compare-composed",
    ])
    .arg("--model")
    .arg(&model)
    .arg("--json")
    .arg(&json)
    .arg("--script")
    .arg(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/scripts/bench_train_torch.py"
    ));
    if let Some(py) = python {
        cmd.arg("--python").arg(py);
    }
    let o = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("median"), "{stdout}");
    serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
}

fn first(t: &serde_json::Value) -> f64 {
    t["first_loss"].as_f64().unwrap()
}

/// The PyTorch step saw the same pixels, features and sequence as litevla's.
fn assert_torch_agrees(r: &serde_json::Value) {
    // The vision tower + connector of both engines on the same pixels (the fused attention at
    // inference against transformers').
    let diff = r["torch"]["vision_max_abs_diff"].as_f64().unwrap();
    assert!(diff < 1e-4, "features differ by {diff}");
    let (ours, theirs) = (first(&r["litevla"]), first(&r["torch"]));
    assert!(
        (ours - theirs).abs() < 1e-4,
        "litevla {ours} vs torch {theirs} ({})",
        r["torch"]["transformers"]
    );
}

#[test]
fn bench_train_runs_and_engines_agree_on_the_first_loss() {
    let python = common::model::python();
    let r = bench(python.as_deref());
    let ours = first(&r["litevla"]);
    assert!(ours.is_finite() && ours > 0.0);
    // The fused kernels' forward is the composed ops' within rounding; the frozen-matmul op's
    // is bit-identical to candle's matmul.
    let composed = r["composed"].as_array().unwrap();
    assert_eq!(composed.len(), 2);
    let kernels = first(&composed[0]);
    assert!((ours - kernels).abs() <= 1e-5 * ours, "{ours} vs {kernels}");
    assert_eq!(kernels, first(&composed[1]));
    assert_eq!(r["litevla"]["step_seconds"].as_array().unwrap().len(), 2);
    assert!(r["litevla"]["peak_rss_bytes"].as_u64().unwrap() > 0);
    // The default 3 timed vision forwards.
    assert_eq!(r["vision_seconds"].as_array().unwrap().len(), 3);
    assert!(r["vision_median_s"].as_f64().unwrap() > 0.0);
    if python.is_some() {
        assert_torch_agrees(&r);
    }
}

/// transformers 5 returns `get_image_features` as a model output and takes the image features
/// as `mm_encoder_outputs` (an unknown `image_hidden_states` is silently ignored): the peer
/// must still run the same step.
#[test]
fn the_pytorch_step_runs_on_transformers_5() {
    if let Some(py) = common::model::python5() {
        assert_torch_agrees(&bench(Some(&py)));
    }
}
