//! `litevla pretrain` end to end on the tiny scaffold: resume after kill -9, and the inputs
//! that must fail before any training.

mod common;

use candle_core::Device;
use litevla::model::scaffold::{write_scaffold_with, InitScheme, Preset, WeightDtype};
use litevla::pretrain::{pretrain, PretrainRecipe};
use std::path::{Path, PathBuf};

fn scaffold(root: &Path) -> PathBuf {
    let base = root.join("tiny");
    write_scaffold_with(
        Preset::Tiny,
        &base,
        0,
        WeightDtype::F32,
        InitScheme::FanIn,
        &indicatif::ProgressBar::hidden(),
        false,
    )
    .unwrap();
    base
}

/// A run small enough for CI: one frame of two questions per step.
fn sets(base: &Path, out: &Path, extra: &[&str]) -> Vec<String> {
    let mut v = vec![
        format!("base_model={:?}", base.display().to_string()),
        format!("output={:?}", out.display().to_string()),
        "train.batch_size=1".into(),
        "qa.questions_per_frame=2".into(),
        "qa.eval_scenes=2".into(),
        "train.eval_every=0".into(),
        "train.log_every=1".into(),
    ];
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

fn recipe(base: &Path, out: &Path, extra: &[&str]) -> PretrainRecipe {
    PretrainRecipe::parse(
        litevla::pretrain::recipe::TINY,
        "pretrain-tiny.toml",
        &sets(base, out, extra),
    )
    .unwrap()
}

fn rows(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn args_of(sets: Vec<String>) -> Vec<String> {
    let mut args = vec!["pretrain".to_string()];
    for s in sets {
        args.push("--set".into());
        args.push(s);
    }
    args
}

#[test]
fn resume_after_kill_reaches_the_uninterrupted_loss_at_the_same_step() {
    resumes_to_the_same_loss(&["train.max_steps=8", "train.checkpoint_every=2"]);
}

/// A pool of 3 scenes over 8 frames, the tower frozen for 6 steps: the resumed run rebuilds
/// the cached tower outputs, reuses the scenes in the same order, then trains the tower.
#[test]
fn a_pooled_run_with_cached_towers_resumes_to_the_same_loss() {
    resumes_to_the_same_loss(&[
        "train.max_steps=8",
        "train.checkpoint_every=2",
        "train.scene_pool=3",
        "train.frozen_tower_steps=6",
    ]);
}

fn resumes_to_the_same_loss(extra: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let base = scaffold(tmp.path());
    let whole = tmp.path().join("whole");
    let s = pretrain(&recipe(&base, &whole, extra), false, false, &Device::Cpu).unwrap();
    assert_eq!(s.steps, 8);

    let killed = tmp.path().join("killed");
    let args = args_of(sets(&base, &killed, extra));
    let ck = killed.join("checkpoint-000002");
    assert!(
        common::kill_when(&args, &killed, |_| ck.exists()),
        "the run ended before the kill"
    );
    assert!(!killed.join("model").exists(), "killed after the end");
    // The newest checkpoint (the run may have passed step 2 before the kill landed).
    let at = std::fs::read_dir(&killed)
        .unwrap()
        .filter_map(|e| {
            let name = e.unwrap().file_name().into_string().unwrap();
            name.strip_prefix("checkpoint-")?.parse::<u64>().ok()
        })
        .max()
        .unwrap();
    assert!(at < 8, "the kill came after the last checkpoint");
    // Marks every row the killed run logged. The run is seeded, so a resume that restarted
    // from step 0 would reach the same losses; but it would rewrite every row, unmarked.
    let marked: String = std::fs::read_to_string(killed.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut row: serde_json::Value = serde_json::from_str(l).unwrap();
            row["killed_run"] = true.into();
            format!("{row}\n")
        })
        .collect();
    std::fs::write(killed.join("metrics.jsonl"), marked).unwrap();
    let mut resume = args.clone();
    resume.push("--resume".into());
    let out = common::litevla(&resume);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (a, b) = (rows(&whole), rows(&killed));
    // One row per step, 1..=8, in both: the resumed run neither repeats nor skips a step.
    let steps = |r: &[serde_json::Value]| -> Vec<u64> {
        r.iter().map(|x| x["step"].as_u64().unwrap()).collect()
    };
    assert_eq!(steps(&a), (1..=8).collect::<Vec<_>>());
    assert_eq!(steps(&b), steps(&a));
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(killed.join("checkpoint-000008/state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["step"], 8);
    let (la, lb) = (
        a.last().unwrap()["loss"].as_f64().unwrap(),
        b.last().unwrap()["loss"].as_f64().unwrap(),
    );
    assert!(
        (la - lb).abs() <= 1e-5 * la.abs(),
        "uninterrupted {la} vs resumed {lb}"
    );
    // The loss moved: the check compares trained runs, not two copies of the base.
    let l1 = a[0]["loss"].as_f64().unwrap();
    assert!((l1 - la).abs() > 1e-3, "step 1 {l1}, step 8 {la}");
    // The output is a checkpoint the loader (and transformers) reads: HF layout.
    for f in ["config.json", "model.safetensors", "tokenizer.json"] {
        assert!(killed.join("model").join(f).is_file(), "{f}");
    }
    litevla::model::LoadedModel::load(&killed.join("model").display().to_string(), &Device::Cpu)
        .unwrap();
    // The resume started at the checkpoint's step: it kept the killed run's rows up to it and
    // dropped the later ones, which it redid.
    let kept: Vec<u64> = steps(&b)
        .into_iter()
        .zip(&b)
        .filter(|(_, r)| r["killed_run"] == true)
        .map(|(s, _)| s)
        .collect();
    assert_eq!(
        kept,
        (1..=at).collect::<Vec<_>>(),
        "resumed from step {at}?"
    );
    // It restored the weights and AdamW's moments: both end where the uninterrupted run's do
    // (moments restarted from zero at the checkpoint would not).
    for f in ["model.safetensors", "optimizer.safetensors"] {
        let ck = |dir: &Path| dir.join("checkpoint-000008").join(f);
        assert_same_tensors(&ck(&whole), &ck(&killed));
    }
}

/// Asserts the safetensors files hold the same tensors, equal to within rounding.
fn assert_same_tensors(a: &Path, b: &Path) {
    let load = |p: &Path| candle_core::safetensors::load(p, &Device::Cpu).unwrap();
    let (a, b) = (load(a), load(b));
    let names = |m: &std::collections::HashMap<String, candle_core::Tensor>| {
        m.keys().cloned().collect::<std::collections::BTreeSet<_>>()
    };
    assert_eq!(names(&a), names(&b));
    for (name, t) in &a {
        let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (x, y) = (flat(t), flat(&b[name]));
        let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = x
            .iter()
            .zip(&y)
            .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        assert!(
            worst <= 1e-4 * scale,
            "{name}: differs by {worst} (largest value {scale})"
        );
    }
}

/// Runs the CLI expecting failure before training: non-zero exit, the message, no output.
fn fails_before_training(args: Vec<String>, out: &Path, want: &[&str]) {
    let o = common::litevla(&args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "succeeded: {err}");
    for w in want {
        assert!(err.contains(w), "{w:?} not in: {err}");
    }
    assert!(!out.exists(), "{} was created", out.display());
}

#[test]
fn bad_inputs_fail_with_a_clear_error_before_training() {
    let tmp = tempfile::tempdir().unwrap();
    let base = scaffold(tmp.path());
    let out = tmp.path().join("run");

    // A recipe file with an unknown key: the file and the key are named.
    let file = tmp.path().join("bad.toml");
    let text = litevla::pretrain::recipe::TINY.replace("[qa]\n", "[qa]\nquestion_per_frame = 2\n");
    std::fs::write(&file, text).unwrap();
    let mut args = vec![
        "pretrain".to_string(),
        "--recipe".into(),
        file.display().to_string(),
    ];
    args.extend(args_of(sets(&base, &out, &[])).into_iter().skip(1));
    fails_before_training(args, &out, &["bad.toml", "question_per_frame"]);

    // A base that is not Idefics3.
    let llava = tmp.path().join("llava");
    std::fs::create_dir_all(&llava).unwrap();
    for e in std::fs::read_dir(&base).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), llava.join(e.file_name())).unwrap();
    }
    let cfg = std::fs::read_to_string(llava.join("config.json"))
        .unwrap()
        .replace("\"idefics3\"", "\"llava\"");
    std::fs::write(llava.join("config.json"), cfg).unwrap();
    fails_before_training(
        args_of(sets(&llava, &out, &[])),
        &out,
        &["llava", "idefics3"],
    );

    // A world that cannot place the requested objects: eight in a 2.5 m room.
    fails_before_training(
        args_of(sets(
            &base,
            &out,
            &[
                "world.room.min_size_m=2.5",
                "world.room.max_size_m=2.5",
                "world.room.min_objects=8",
                "world.room.max_objects=8",
            ],
        )),
        &out,
        &["[world]", "too small for the object count"],
    );
}

#[test]
fn a_frozen_tower_trains_the_connector_and_text_model_only() {
    let tmp = tempfile::tempdir().unwrap();
    let base = scaffold(tmp.path());
    let out = tmp.path().join("run");
    let r = recipe(
        &base,
        &out,
        &["train.max_steps=2", "train.frozen_tower_steps=2"],
    );
    pretrain(&r, false, false, &Device::Cpu).unwrap();
    let read = |dir: &Path| std::fs::read(dir.join("model.safetensors")).unwrap();
    let (before, after) = (read(&base), read(&out.join("model")));
    let (before, after) = (
        safetensors::SafeTensors::deserialize(&before).unwrap(),
        safetensors::SafeTensors::deserialize(&after).unwrap(),
    );
    let (mut tower, mut moved) = (0, std::collections::BTreeSet::new());
    for (name, t) in before.tensors() {
        let same = after.tensor(&name).unwrap().data() == t.data();
        if name.starts_with("model.vision_model.") {
            assert!(same, "{name} moved while the tower was frozen");
            tower += 1;
        } else if !same {
            moved.insert(name.split('.').take(2).collect::<Vec<_>>().join("."));
        }
    }
    assert!(tower > 0, "no vision tower tensors in the checkpoint");
    for part in ["model.connector", "model.text_model"] {
        assert!(moved.contains(part), "{part} did not train: {moved:?}");
    }
}
