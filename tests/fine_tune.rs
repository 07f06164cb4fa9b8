//! `litevla fine-tune` end to end on the tiny scaffold and synthesized demonstrations.

mod common;

use candle_core::Device;
use litevla::model::scaffold::{write_scaffold, Preset, WeightDtype};
use litevla::sim::synth::{synthesize, SynthOptions};
use litevla::train::{fine_tune, Recipe};
use std::path::{Path, PathBuf};

struct Setup {
    _tmp: tempfile::TempDir,
    root: PathBuf,
}

fn setup(episodes: u64) -> Setup {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().to_path_buf();
    let bar = indicatif::ProgressBar::hidden();
    write_scaffold(
        Preset::Tiny,
        &root.join("tiny"),
        0,
        WeightDtype::F32,
        &bar,
        false,
    )
    .unwrap();
    let opts = SynthOptions {
        episodes,
        seed: 1,
        sim: litevla::sim::SimConfig {
            image_size: 256,
            ..Default::default()
        },
        writer: litevla::data::WriterOptions {
            split_seed: 1,
            val_fraction: 0.3,
            ..Default::default()
        },
    };
    synthesize(&root.join("data"), &opts, &bar).unwrap();
    Setup { _tmp: tmp, root }
}

fn sets(root: &Path, out: &str, extra: &[&str]) -> Vec<String> {
    let mut v = vec![
        format!("base_model={}", root.join("tiny").display()),
        format!("dataset={}", root.join("data").display()),
        format!("output={}", root.join(out).display()),
    ];
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn demo(root: &Path, out: &str, extra: &[&str]) -> Recipe {
    Recipe::parse(
        litevla::train::recipe::DEMO,
        "demo",
        &sets(root, out, extra),
    )
    .unwrap()
}

fn err_of(recipe: &Recipe) -> String {
    fine_tune(recipe, false, false, &Device::Cpu)
        .err()
        .unwrap()
        .to_string()
}

#[test]
fn bad_inputs_fail_before_training() {
    let s = setup(2);
    let r = &s.root;
    let e = err_of(&demo(r, "a", &[r#"lora.targets=["model\\.nothing"]"#]));
    assert!(e.contains("match no linear layer"), "{e}");
    let e = err_of(&demo(r, "b", &[r#"codec.end_token="<no such token>""#]));
    assert!(e.contains("not in the vocabulary"), "{e}");

    // A base that is not Idefics3.
    let cfg_path = r.join("tiny/config.json");
    let cfg = std::fs::read_to_string(&cfg_path).unwrap();
    std::fs::write(&cfg_path, cfg.replace("\"idefics3\"", "\"llava\"")).unwrap();
    let e = err_of(&demo(r, "c", &[]));
    assert!(e.contains("supports only \"idefics3\""), "{e}");
    std::fs::write(&cfg_path, cfg).unwrap();

    // A dataset that fails `data check`: one image gone.
    let img = std::fs::read_dir(r.join("data/images/000000"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    std::fs::remove_file(&img).unwrap();
    let e = err_of(&demo(r, "d", &[]));
    assert!(e.contains("data check"), "{e}");
    assert!(
        !r.join("d").exists(),
        "nothing written before the checks pass"
    );
}

/// `metrics.jsonl`'s rows, one JSON value per line.
fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn adapter_bytes(dir: &Path) -> Vec<u8> {
    std::fs::read(dir.join("adapter/adapter_model.safetensors")).unwrap()
}

#[test]
fn resume_after_kill_continues_from_the_checkpoint_to_the_uninterrupted_result() {
    let s = setup(3);
    let extra = [
        "train.max_steps=12",
        "train.checkpoint_every=4",
        "train.eval_every=0",
        "train.log_every=1",
        "train.batch_size=2",
        "lora.dropout=0.1",
    ];
    let whole = demo(&s.root, "whole", &extra);
    fine_tune(&whole, false, false, &Device::Cpu).unwrap();

    let mut args: Vec<String> = vec!["fine-tune".into()];
    for set in sets(&s.root, "killed", &extra) {
        args.push("--set".into());
        args.push(set);
    }
    let killed = s.root.join("killed");
    let ck = killed.join("checkpoint-000004");
    assert!(
        common::kill_when(&args, &killed, |_| ck.exists()),
        "the run ended before the kill"
    );
    assert!(!killed.join("checkpoint-000012").exists());
    // The newest checkpoint (the run may have passed step 4 before the kill landed).
    let resumed_at: u64 = std::fs::read_dir(&killed)
        .unwrap()
        .filter_map(|e| {
            let name = e.unwrap().file_name().into_string().unwrap();
            name.strip_prefix("checkpoint-")?.parse().ok()
        })
        .max()
        .unwrap();
    assert!(resumed_at < 12, "the kill came after the last checkpoint");
    let before = metrics(&killed);
    assert!(before.len() as u64 >= resumed_at, "{before:?}");

    let out = common::bin()
        .args(["-v"])
        .args(&args)
        .arg("--resume")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    // It started at the checkpoint's step, not at 0.
    let at = format!("checkpoint-{resumed_at:06} at step {resumed_at}");
    assert!(
        stderr.contains(&at),
        "no \"resumed from .. {at}\" in:\n{stderr}"
    );
    let after = metrics(&killed);
    let steps: Vec<u64> = after.iter().map(|r| r["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, (1..=12).collect::<Vec<_>>(), "one row per step");
    // The rows up to the checkpoint are the killed run's own (their frames/s is a timing, so a
    // re-run of those steps could not reproduce them); rows after it are the resumed run's.
    for (a, b) in before.iter().zip(&after).take(resumed_at as usize) {
        assert_eq!(a, b, "a row before the kill changed");
    }
    // The resumed run reaches the uninterrupted run's losses and adapter, byte for byte:
    // the checkpoint restored the LoRA factors, AdamW's moments and the step counter.
    for (a, b) in metrics(&s.root.join("whole")).iter().zip(&after) {
        let (la, lb) = (a["loss"].as_f64().unwrap(), b["loss"].as_f64().unwrap());
        assert!(
            (la - lb).abs() <= 1e-5 * la.abs(),
            "step {}: uninterrupted {la} vs resumed {lb}",
            a["step"]
        );
    }
    assert!(
        adapter_bytes(&s.root.join("whole")) == adapter_bytes(&killed),
        "the resumed adapter differs from the uninterrupted run's"
    );
}

#[test]
fn vision_tower_lora_trains_through_the_tower_every_step() {
    let s = setup(2);
    let r = &s.root;
    let recipe = demo(
        r,
        "v",
        &[
            r#"lora.targets=["vision","connector","text","lm_head"]"#,
            "train.max_steps=3",
            "train.batch_size=2",
            "train.eval_every=0",
            "train.checkpoint_every=0",
            "train.max_eval_frames=4",
        ],
    );
    let summary = fine_tune(&recipe, false, false, &Device::Cpu).unwrap();
    assert_eq!(summary.steps, 3);
    // Every LoRA B (zeros at init) moved, the tower's included: gradients flow through the
    // tower, which runs on the cached pixels every step.
    let bytes = std::fs::read(r.join("v/adapter/adapter_model.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut kinds = std::collections::BTreeSet::new();
    for (name, view) in st.tensors() {
        if !name.ends_with("lora_B.weight") {
            continue;
        }
        let moved = view
            .data()
            .chunks_exact(4)
            .any(|c| f32::from_le_bytes(c.try_into().unwrap()) != 0.0);
        assert!(moved, "{name} did not move");
        for k in ["vision_model", "connector", "text_model", "lm_head"] {
            if name.contains(k) {
                kinds.insert(k);
            }
        }
    }
    assert_eq!(kinds.len(), 4, "{kinds:?}");
}
