//! LoRA interop with PEFT itself. Fixtures: tests/fixtures/make_peft_fixtures.py (PEFT 0.17.1)
//! made adapters for the tiny scaffold (seed 0) and recorded PEFT's logits on the model
//! fixtures' square frame. The reverse direction (PEFT loads what litevla writes) needs torch
//! and runs only with LITEVLA_PYTHON_TESTS=1.

mod common;

use common::model::{fixtures, load, max_diff, set_b_pattern, tail_logits, tiny};
use litevla::model::lora::{LoraAdapter, LoraConfig, TargetModules};
use std::collections::HashMap;

fn check_peft_adapter(name: &str, modules: usize) {
    let tmp = tempfile::tempdir().unwrap();
    let (_dir, mut lm) = tiny(tmp.path());
    let dir = fixtures().join("lora").join(name);
    let want = load(&dir.join("logits.safetensors"));
    let n = want["logits"].dim(0).unwrap();
    // The base model alone reproduces PEFT's base logits, and the adapter moves them a lot.
    let base = tail_logits(&lm, n);
    assert!(max_diff(&base, &want["base_logits"]) < 1e-4);
    let moved = max_diff(&want["base_logits"], &want["logits"]);
    assert!(
        moved > 1e-2,
        "{name}: the fixture adapter barely changes the logits ({moved})"
    );

    let adapter = LoraAdapter::load(&mut lm.model, &dir).unwrap();
    assert_eq!(adapter.params.len(), modules, "{name}: adapted modules");
    let d = max_diff(&tail_logits(&lm, n), &want["logits"]);
    eprintln!("{name}: max logit difference to PEFT {d:e} (adapter moves them by {moved})");
    assert!(d < 1e-4, "{name}: logits differ from PEFT's by {d}");
}

#[test]
fn peft_text_adapter_gives_peft_logits() {
    // r=8, alpha=8, the 7 projections of both text layers.
    check_peft_adapter("text_r8_a8", 14);
}

#[test]
fn peft_list_targets_and_alpha_scaling_give_peft_logits() {
    // r=4, alpha=16 (scale 4); q/v of 2 vision + 2 text layers, 2 down_proj, the connector.
    check_peft_adapter("mixed_r4_a16", 4 + 4 + 2 + 1);
}

#[test]
fn peft_loads_a_litevla_adapter() {
    let Some(python) = common::model::python() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (ckpt, mut lm) = tiny(tmp.path());
    let config = LoraConfig {
        r: 8,
        alpha: 16.0,
        dropout: 0.0,
        targets: TargetModules::default(),
        base_model: ckpt.display().to_string(),
        use_rslora: false,
    };
    let adapter = LoraAdapter::init(&mut lm.model, config, 11).unwrap();
    set_b_pattern(&adapter, 0.7, 0.1);
    let out = tmp.path().join("adapter");
    adapter.save(&out).unwrap();
    let logits = tail_logits(&lm, 16);
    candle_core::safetensors::save(
        &HashMap::from([("logits".to_string(), logits)]),
        out.join("logits.safetensors"),
    )
    .unwrap();
    let status = std::process::Command::new(python)
        .arg(fixtures().join("check_peft_load.py"))
        .arg("--checkpoint")
        .arg(&ckpt)
        .arg("--adapter")
        .arg(&out)
        .arg("--inputs")
        .arg(fixtures().join("model/square.safetensors"))
        .status()
        .unwrap();
    assert!(status.success(), "PEFT's logits differ from litevla's");
}
