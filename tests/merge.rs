//! `litevla merge`: the merged checkpoint computes what base + adapter computes (litevla's own
//! adapters and PEFT's), keeps the base's layout, exports to GGUF, and bad adapters are errors
//! that name the tensor or option.

mod common;

use candle_core::{DType, Device, Tensor};
use common::model::{
    fixtures, frame_logits, load, max_diff, set_b_pattern, tail_logits, tiny, tiny_with,
};
use indicatif::ProgressBar;
use litevla::action::contract::{ActionContract, CONTRACT_FILE};
use litevla::action::{CodecRequest, Interval};
use litevla::export::{export, ExportOptions, Quant};
use litevla::model::lora::{
    LoraAdapter, LoraConfig, TargetModules, CONNECTOR_TARGETS, TEXT_TARGETS, VISION_TARGETS,
};
use litevla::model::merge::{merge, MergeOptions};
use litevla::model::scaffold::WeightDtype;
use litevla::model::LoadedModel;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

const FRAMES: [&str; 2] = ["square", "wide"];

fn opts(base: &Path, adapter: &Path, out: &Path) -> MergeOptions {
    MergeOptions {
        base: base.display().to_string(),
        adapter: adapter.to_path_buf(),
        out: out.to_path_buf(),
        contract: None,
        no_contract: false,
        force: false,
    }
}

fn run(o: &MergeOptions) -> litevla::Result<litevla::model::merge::MergeReport> {
    merge(o, &ProgressBar::hidden())
}

/// An adapter on every text, connector and vision projection with non-zero B (B = 0 would
/// make the merge a no-op), saved as fine-tune saves it: `run/adapter/` + `run/contract.json`.
fn trained_adapter(
    lm: &mut LoadedModel,
    run: &Path,
    use_rslora: bool,
) -> (PathBuf, ActionContract) {
    let config = LoraConfig {
        r: 4,
        alpha: 8.0,
        dropout: 0.0,
        targets: TargetModules::any_of(&[TEXT_TARGETS, CONNECTOR_TARGETS, VISION_TARGETS]),
        base_model: "tiny".into(),
        use_rslora,
    };
    let adapter = LoraAdapter::init(&mut lm.model, config, 5).unwrap();
    set_b_pattern(&adapter, 0.3, 0.05);
    let dir = run.join("adapter");
    adapter.save(&dir).unwrap();
    let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.0, 1.0)];
    let c = ActionContract::build(
        lm.processor.tokenizer(),
        &CodecRequest::default(),
        limits,
        Some(limits),
    )
    .unwrap();
    c.save(&run.join("contract.json")).unwrap();
    (dir, c)
}

fn logits(lm: &LoadedModel) -> Vec<Tensor> {
    FRAMES.iter().map(|f| frame_logits(lm, f)).collect()
}

/// The largest logit difference over the fixture frames.
fn worst(a: &[Tensor], b: &[Tensor]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| max_diff(x, y))
        .fold(0.0, f32::max)
}

fn dtypes(dir: &Path) -> HashMap<String, DType> {
    load(&dir.join("model.safetensors"))
        .into_iter()
        .map(|(n, t)| (n, t.dtype()))
        .collect()
}

fn load_model(dir: &Path) -> LoadedModel {
    LoadedModel::load(dir.to_str().unwrap(), &Device::Cpu).unwrap()
}

#[test]
fn merged_checkpoint_gives_the_adapter_models_logits_and_exports() {
    let tmp = tempfile::tempdir().unwrap();
    let (base, mut lm) = tiny(tmp.path());
    let base_logits = logits(&lm);
    let (adapter, contract) = trained_adapter(&mut lm, &tmp.path().join("run"), false);
    let want = logits(&lm);
    assert!(
        worst(&base_logits, &want) > 1e-2,
        "the adapter moves the logits"
    );

    let out = tmp.path().join("checkpoints/merged");
    let r = run(&opts(&base, &adapter, &out)).unwrap();
    // 2 text layers x 7, the connector, 2 vision layers x 6.
    assert_eq!(r.merged.len(), 14 + 1 + 12);
    assert_eq!(r.scale, 2.0);
    assert_eq!(r.contract, Some(tmp.path().join("run/contract.json")));

    let merged = load_model(&out);
    let got = logits(&merged);
    let d = worst(&got, &want);
    eprintln!("max |logit(merged) - logit(base + adapter)| = {d:e}");
    assert!(d < 1e-5, "merged logits differ by {d}");

    // The base's layout: same tensor names, dtypes kept, merged ones F32; side files copied.
    let (b, m) = (dtypes(&base), dtypes(&out));
    assert_eq!(
        b.keys().collect::<std::collections::BTreeSet<_>>(),
        m.keys().collect()
    );
    assert!(m.values().all(|t| *t == DType::F32));
    for f in [
        "config.json",
        "tokenizer.json",
        "tokenizer_config.json",
        "special_tokens_map.json",
        "chat_template.json",
        "preprocessor_config.json",
        "processor_config.json",
        "generation_config.json",
    ] {
        assert_eq!(
            std::fs::read(base.join(f)).unwrap(),
            std::fs::read(out.join(f)).unwrap(),
            "{f}"
        );
        assert!(r.copied.iter().any(|c| c == f), "{f} not reported");
    }
    assert_eq!(
        ActionContract::load(&out.join(CONTRACT_FILE)).unwrap(),
        contract
    );
    // Nothing but the output folder next to it (the staging folder is gone).
    let siblings: Vec<_> = std::fs::read_dir(out.parent().unwrap()).unwrap().collect();
    assert_eq!(siblings.len(), 1);

    // The merged checkpoint is what export takes; its contract travels into the GGUF.
    let e = export(
        &ExportOptions {
            model: out.clone(),
            out_dir: tmp.path().join("export"),
            name: None,
            quant: Quant::F32,
            mmproj_quant: None,
            overrides: vec![],
            contract: None,
            threads: 2,
            imatrix: None,
        },
        &ProgressBar::hidden(),
    )
    .unwrap();
    assert!(e.text.is_file() && e.mmproj.is_file());
    assert_eq!(e.manifest.contract, Some(contract.to_json()));

    // An existing output is refused without --force and replaced with it.
    let err = run(&opts(&base, &adapter, &out)).unwrap_err().to_string();
    assert!(err.contains("--force"), "{err}");
    let forced = MergeOptions {
        force: true,
        ..opts(&base, &adapter, &out)
    };
    run(&forced).unwrap();
    assert!(worst(&logits(&load_model(&out)), &want) < 1e-5);
}

#[test]
fn rslora_adapter_on_a_bf16_base_keeps_bf16_and_merges_in_f32() {
    let tmp = tempfile::tempdir().unwrap();
    let (base, mut lm) = tiny_with(tmp.path(), WeightDtype::Bf16);
    let (adapter, _) = trained_adapter(&mut lm, &tmp.path().join("run"), true);
    let want = logits(&lm);
    let out = tmp.path().join("merged");
    let r = run(&opts(&base, &adapter, &out)).unwrap();
    // rsLoRA: alpha / sqrt(r) = 8 / 2.
    assert_eq!(r.scale, 4.0);
    let d = worst(&logits(&load_model(&out)), &want);
    assert!(d < 1e-5, "merged logits differ by {d}");
    let m = dtypes(&out);
    let merged: Vec<String> = r.merged.iter().map(|n| format!("{n}.weight")).collect();
    for (name, t) in &m {
        let expect = if merged.contains(name) {
            DType::F32
        } else {
            DType::BF16
        };
        assert_eq!(*t, expect, "{name}");
    }
}

#[test]
fn peft_adapter_merges_to_peft_logits() {
    // Made by tests/fixtures/make_peft_fixtures.py (PEFT 0.17.1) for the tiny scaffold, seed 0:
    // r=4, alpha=16; q/v of vision and text layers, down_proj, the connector.
    let tmp = tempfile::tempdir().unwrap();
    let (base, mut lm) = tiny(tmp.path());
    let dir = fixtures().join("lora/mixed_r4_a16");
    let peft = load(&dir.join("logits.safetensors"));
    let n = peft["logits"].dim(0).unwrap();
    let out = tmp.path().join("merged");
    let err = run(&opts(&base, &dir, &out)).unwrap_err().to_string();
    assert!(err.contains("--no-contract"), "{err}");
    let r = run(&MergeOptions {
        no_contract: true,
        ..opts(&base, &dir, &out)
    })
    .unwrap();
    assert_eq!(r.merged.len(), 11);
    assert!(!out.join(CONTRACT_FILE).exists());
    let merged = load_model(&out);
    let d_peft = max_diff(&tail_logits(&merged, n), &peft["logits"]);
    LoraAdapter::load(&mut lm.model, &dir).unwrap();
    let d_adapter = worst(&logits(&merged), &logits(&lm));
    eprintln!("merged PEFT adapter: {d_peft:e} to PEFT's logits, {d_adapter:e} to litevla's adapter model");
    assert!(d_peft < 1e-4, "{d_peft}");
    assert!(d_adapter < 1e-5, "{d_adapter}");

    // transformers itself loads the merged folder (opt-in: needs torch).
    let Some(python) = common::model::python() else {
        return;
    };
    let status = std::process::Command::new(python)
        .arg(fixtures().join("check_merged_transformers.py"))
        .arg("--merged")
        .arg(&out)
        .arg("--adapter-fixture")
        .arg(&dir)
        .arg("--inputs")
        .arg(fixtures().join("model/square.safetensors"))
        .status()
        .unwrap();
    assert!(
        status.success(),
        "transformers' logits on the merged folder differ from PEFT's"
    );
}

/// A copy of the PEFT fixture adapter with its config and tensors edited.
fn edited_adapter(
    tmp: &Path,
    config: impl FnOnce(&mut serde_json::Value),
    tensors: impl FnOnce(&mut HashMap<String, Tensor>),
) -> PathBuf {
    let src = fixtures().join("lora/mixed_r4_a16");
    let dir = tmp.join("edited");
    std::fs::create_dir_all(&dir).unwrap();
    let mut c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("adapter_config.json")).unwrap())
            .unwrap();
    config(&mut c);
    std::fs::write(dir.join("adapter_config.json"), c.to_string()).unwrap();
    let mut t = load(&src.join("adapter_model.safetensors"));
    tensors(&mut t);
    candle_core::safetensors::save(&t, dir.join("adapter_model.safetensors")).unwrap();
    dir
}

#[test]
fn bad_adapters_are_errors_naming_the_tensor_or_option_and_write_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let (base, _) = tiny(tmp.path());
    let out = tmp.path().join("merged");
    let fail = |adapter: &Path| -> String {
        let o = MergeOptions {
            no_contract: true,
            ..opts(&base, adapter, &out)
        };
        let e = run(&o).unwrap_err().to_string();
        assert!(!out.exists(), "a failed merge left {}", out.display());
        e
    };
    let a = "base_model.model.model.text_model.layers.0.self_attn.q_proj.lora_A.weight";

    // A module the base does not have (layer 9 of a 2-layer model).
    let ghost = "base_model.model.model.text_model.layers.9.self_attn.q_proj.lora_A.weight";
    let dir = edited_adapter(
        tmp.path(),
        |_| {},
        |t| {
            let v = t[a].clone();
            t.insert(ghost.into(), v);
        },
    );
    let e = fail(&dir);
    assert!(e.contains(ghost) && e.contains("no module"), "{e}");

    let dir = edited_adapter(
        tmp.path(),
        |_| {},
        |t| {
            let v = t[a].narrow(1, 0, 3).unwrap();
            t.insert(a.into(), v);
        },
    );
    let e = fail(&dir);
    assert!(e.contains(a) && e.contains("shape"), "{e}");

    let dir = edited_adapter(tmp.path(), |c| c["use_dora"] = true.into(), |_| {});
    let e = fail(&dir);
    assert!(e.contains("use_dora"), "{e}");

    // The command: a clear message and a non-zero exit.
    let o = common::bin()
        .args(["merge", "--no-contract", "--base"])
        .arg(&base)
        .arg("--adapter")
        .arg(&dir)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(stderr.contains("use_dora is not supported"), "{stderr}");
}
