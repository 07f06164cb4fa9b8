//! The committed pretrained stand-in base (checkpoints/tiny-pretrained, made by
//! scripts/pretrained-base.sh): its files hash to its provenance record, it is the tiny
//! scaffold's architecture (config, tokenizer and tensor inventory equal to a fresh
//! `scaffold --preset tiny`), it loads, and its record says it learned the bearing.

use indicatif::ProgressBar;
use litevla::model::scaffold::{write_scaffold_with, InitScheme, Preset, WeightDtype};
use litevla::model::LoadedModel;
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn base() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/tiny-pretrained")
}

fn json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn sha256(p: &Path) -> String {
    format!("{:x}", Sha256::digest(std::fs::read(p).unwrap()))
}

/// Tensor name -> (dtype, shape) of a safetensors file.
fn inventory(p: &Path) -> BTreeMap<String, String> {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensors()
        .into_iter()
        .map(|(n, t)| (n, format!("{:?} {:?}", t.dtype(), t.shape())))
        .collect()
}

#[test]
fn the_committed_files_hash_to_the_provenance_record() {
    let dir = base();
    let prov = json(&dir.join("provenance.json"));
    let files = prov["files"].as_object().unwrap();
    for f in [
        "model/model.safetensors",
        "model/config.json",
        "summary.json",
    ] {
        assert!(files.contains_key(f), "provenance lists {f}");
    }
    for (rel, want) in files {
        assert_eq!(sha256(&dir.join(rel)), want.as_str().unwrap(), "{rel}");
    }
    // Every file in the folder is in the record (nothing unrecorded ships beside it).
    let mut on_disk = Vec::new();
    let mut stack = vec![dir.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().unwrap() != "provenance.json" {
                on_disk.push(p.strip_prefix(&dir).unwrap().display().to_string());
            }
        }
    }
    on_disk.sort();
    let mut listed: Vec<String> = files.keys().cloned().collect();
    listed.sort();
    assert_eq!(on_disk, listed);
    // The recipe it names is the shipped one, byte for byte.
    let recipe = Path::new(env!("CARGO_MANIFEST_DIR")).join(prov["recipe"].as_str().unwrap());
    assert_eq!(sha256(&recipe), prov["recipe_sha256"].as_str().unwrap());
    assert!(prov["source_commit"].as_str().unwrap().len() == 40);
    assert!(!prov["cpu"].as_str().unwrap().is_empty());
    // It learned where objects are: its held-out bearing error, as its run record gives it,
    // is well under the constant answer's.
    let summary = json(&dir.join("summary.json"));
    let (mae, constant) = (
        summary["eval"]["bearing_mae_deg"].as_f64().unwrap(),
        summary["eval"]["bearing_baseline_mae_deg"]
            .as_f64()
            .unwrap(),
    );
    assert_eq!(prov["heldout_bearing_mae_deg"].as_f64(), Some(mae));
    assert!(
        mae < 0.5 * constant,
        "bearing MAE {mae} vs constant {constant}"
    );
}

#[test]
fn it_is_the_tiny_scaffolds_architecture_and_loads() {
    let dir = base().join("model");
    let t = tempfile::tempdir().unwrap();
    let fresh = t.path().join("tiny");
    write_scaffold_with(
        Preset::Tiny,
        &fresh,
        0,
        WeightDtype::F32,
        InitScheme::FanIn,
        &ProgressBar::hidden(),
        false,
    )
    .unwrap();
    assert_eq!(
        json(&dir.join("config.json")),
        json(&fresh.join("config.json"))
    );
    assert_eq!(
        std::fs::read(dir.join("tokenizer.json")).unwrap(),
        std::fs::read(fresh.join("tokenizer.json")).unwrap()
    );
    let (got, want) = (
        inventory(&dir.join("model.safetensors")),
        inventory(&fresh.join("model.safetensors")),
    );
    assert_eq!(got, want);
    // Pretrained, not the scaffold: the weights moved.
    assert_ne!(
        sha256(&dir.join("model.safetensors")),
        sha256(&fresh.join("model.safetensors"))
    );
    LoadedModel::load(dir.to_str().unwrap(), &candle_core::Device::Cpu).unwrap();
}
