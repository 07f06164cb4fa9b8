//! The candle SmolVLM against HF transformers: fixtures made by
//! tests/fixtures/make_model_fixtures.py from the tiny scaffold (seed 0).

mod common;

use candle_core::{DType, Device, Tensor};
use litevla::model::generate::{generate, GenerateOptions};
use litevla::model::{LoadedModel, Mode};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/model")
}

fn meta() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixtures().join("meta.json")).unwrap()).unwrap()
}

/// The tiny scaffold the fixtures were made from, rebuilt here (same seed, same bytes).
fn tiny() -> (tempfile::TempDir, LoadedModel) {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, lm) = common::model::tiny(tmp.path());
    let bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
    let sha = format!("{:x}", Sha256::digest(&bytes));
    assert_eq!(
        sha,
        meta()["checkpoint_sha256"].as_str().unwrap(),
        "the scaffold changed: regenerate the fixtures with make_model_fixtures.py"
    );
    (tmp, lm)
}

fn reference(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(format!("{name}.safetensors")), &Device::Cpu)
        .unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    litevla::model::vision::max_abs_diff(a, b).unwrap()
}

fn ids_of(t: &Tensor) -> Vec<u32> {
    t.to_dtype(DType::U32).unwrap().to_vec1::<u32>().unwrap()
}

/// Compare every stage for one frame; returns (pixel diff, logit diff).
fn check_frame(lm: &LoadedModel, name: &str, pixel_tol: f32) -> (f32, f32) {
    let m = meta();
    let fm = &m["frames"][name];
    let r = reference(name);
    let frame =
        litevla::model::image::load_frame(&fixtures().join(format!("frame_{name}.png"))).unwrap();
    let enc = lm
        .processor
        .encode(&frame, fm["instruction"].as_str().unwrap())
        .unwrap();
    assert_eq!(
        enc.prompt,
        fm["prompt"].as_str().unwrap(),
        "{name}: prompt string"
    );
    assert_eq!(enc.input_ids, ids_of(&r["input_ids"]), "{name}: input ids");
    assert_eq!((enc.pixels.grid.rows, enc.pixels.grid.cols), (1, 1));

    let px = max_diff(&enc.pixels.tensor, &r["pixel_values"]);
    assert!(px <= pixel_tol, "{name}: pixel values differ by {px}");
    let vision = lm
        .model
        .vision
        .forward(&r["pixel_values"], Mode::Infer)
        .unwrap();
    let dv = max_diff(&vision, &r["vision_hidden"]);
    assert!(dv < 1e-4, "{name}: vision features differ by {dv}");
    let conn = lm.model.connector.forward(&vision).unwrap();
    let dc = max_diff(&conn, &r["connector_out"]);
    assert!(dc < 1e-4, "{name}: connector output differs by {dc}");

    // The deployed path: our pixels, one tower pass reused for tile and overview.
    let feats = lm.model.frame_features(&enc.pixels, Mode::Infer).unwrap();
    let opts = GenerateOptions {
        max_new_tokens: r["generated_ids"].dim(0).unwrap(),
        eos: lm.eos_ids().unwrap(),
        keep_logits: true,
        constraint: None,
    };
    let g = generate(&lm.model, &enc.input_ids, Some(&feats), &opts).unwrap();
    let dl = max_diff(g.prompt_logits.as_ref().unwrap(), &r["logits"]);
    assert!(dl < 1e-4, "{name}: logits differ by {dl}");
    assert_eq!(
        g.tokens,
        ids_of(&r["generated_ids"]),
        "{name}: greedy tokens"
    );
    (px, dl)
}

#[test]
fn tiny_model_matches_transformers_on_a_tile_sized_frame() {
    let (_tmp, lm) = tiny();
    // A tile-sized frame passes through both resizes untouched: pixels are bit-exact.
    let (px, dl) = check_frame(&lm, "square", 0.0);
    eprintln!("square: pixel diff {px:e}, logit diff {dl:e}");
}

#[test]
fn tiny_model_matches_transformers_on_a_640x480_frame() {
    let (_tmp, lm) = tiny();
    // Two Pillow-exact Lanczos passes (640x480 -> 256x192 -> 256x256): still bit-exact.
    let (px, dl) = check_frame(&lm, "wide", 0.0);
    eprintln!("wide: pixel diff {px:e}, logit diff {dl:e}");
}

#[test]
fn kv_cache_decoding_equals_recomputing_the_whole_sequence() {
    let (_tmp, lm) = tiny();
    let r = reference("square");
    let ids = ids_of(&r["input_ids"]);
    let feats = lm
        .model
        .connector
        .forward(
            &lm.model
                .vision
                .forward(&r["pixel_values"], Mode::Infer)
                .unwrap(),
        )
        .unwrap();
    let opts = GenerateOptions {
        max_new_tokens: 6,
        eos: vec![],
        keep_logits: true,
        constraint: None,
    };
    let g = generate(&lm.model, &ids, Some(&feats), &opts).unwrap();
    assert_eq!(g.tokens.len(), 6);
    for step in 0..g.tokens.len() {
        let mut seq = ids.clone();
        seq.extend(&g.tokens[..step]);
        let t = Tensor::new(seq.as_slice(), &Device::Cpu)
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        let mut fresh = lm.model.text.new_cache();
        let h = lm
            .model
            .forward(&t, Some(&feats), &mut fresh, Mode::Infer)
            .unwrap();
        let last = h.squeeze(0).unwrap().narrow(0, seq.len() - 1, 1).unwrap();
        let logits = lm.model.text.logits(&last).unwrap().squeeze(0).unwrap();
        let next = litevla::model::generate::greedy(&logits).unwrap();
        assert_eq!(next, g.tokens[step], "step {step}");
        let d = max_diff(&logits, &g.step_logits[step]);
        assert!(d < 1e-4, "step {step}: cached logits differ by {d}");
    }
}

#[test]
fn one_tower_pass_for_a_1x1_grid_equals_encoding_both_tiles() {
    let (_tmp, lm) = tiny();
    let r = reference("wide");
    let frame = litevla::model::image::load_frame(&fixtures().join("frame_wide.png")).unwrap();
    let pixels = lm.processor.pixels(&frame).unwrap();
    let once = lm.model.frame_features(&pixels, Mode::Infer).unwrap();
    let both = lm
        .model
        .image_features(&pixels.tensor, Mode::Infer)
        .unwrap();
    assert_eq!(max_diff(&once, &both), 0.0);
    assert_eq!(max_diff(&pixels.tensor, &r["pixel_values"]), 0.0);
}

#[test]
fn infer_cli_dump_matches_transformers() {
    let (tmp, _lm) = tiny();
    let dump = tmp.path().join("dump");
    let out = common::bin()
        .args(["infer", "--model"])
        .arg(tmp.path().join("tiny"))
        .arg("--image")
        .arg(fixtures().join("frame_square.png"))
        .args([
            "--instruction",
            "drive to the red cube",
            "--max-new-tokens",
            "8",
            "--dump",
        ])
        .arg(&dump)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    let r = reference("square");
    assert!(
        stdout.contains(&format!("{:?}", ids_of(&r["generated_ids"]))),
        "{stdout}"
    );
    let d = candle_core::safetensors::load(dump.join("infer.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(ids_of(&d["input_ids"]), ids_of(&r["input_ids"]));
    assert_eq!(max_diff(&d["pixel_values"], &r["pixel_values"]), 0.0);
    assert!(max_diff(&d["prompt_logits"], &r["logits"]) < 1e-4);
    assert_eq!(d["step_logits"].dims(), &[8, 2176]);
}

#[test]
fn infer_cli_names_a_missing_model_and_fails() {
    let out = common::bin()
        .args([
            "infer",
            "--model",
            "/nonexistent/ckpt",
            "--image",
            "x.png",
            "--instruction",
            "go",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/ckpt"), "{err}");
}

#[test]
fn sharded_checkpoint_loads_the_same_model() {
    let (tmp, lm) = tiny();
    let src = tmp.path().join("tiny");
    let dst = tmp.path().join("sharded");
    std::fs::create_dir_all(&dst).unwrap();
    for f in std::fs::read_dir(&src).unwrap() {
        let p = f.unwrap().path();
        if p.file_name().unwrap() != "model.safetensors" {
            std::fs::copy(&p, dst.join(p.file_name().unwrap())).unwrap();
        }
    }
    // Two shards (text / everything else) and the index transformers writes.
    let all = candle_core::safetensors::load(src.join("model.safetensors"), &Device::Cpu).unwrap();
    let (mut a, mut b) = (HashMap::new(), HashMap::new());
    let mut weight_map = serde_json::Map::new();
    for (name, t) in all {
        let shard = if name.contains("text_model") {
            "model-00001-of-00002.safetensors"
        } else {
            "model-00002-of-00002.safetensors"
        };
        weight_map.insert(name.clone(), shard.into());
        if shard.starts_with("model-00001") {
            a.insert(name, t)
        } else {
            b.insert(name, t)
        };
    }
    candle_core::safetensors::save(&a, dst.join("model-00001-of-00002.safetensors")).unwrap();
    candle_core::safetensors::save(&b, dst.join("model-00002-of-00002.safetensors")).unwrap();
    let index = serde_json::json!({"metadata": {}, "weight_map": weight_map});
    std::fs::write(dst.join("model.safetensors.index.json"), index.to_string()).unwrap();

    let sharded = LoadedModel::load(dst.to_str().unwrap(), &Device::Cpu).unwrap();
    assert_eq!(sharded.files.weights.len(), 2);
    let r = reference("square");
    let f1 = lm
        .model
        .image_features(&r["pixel_values"], Mode::Infer)
        .unwrap();
    let f2 = sharded
        .model
        .image_features(&r["pixel_values"], Mode::Infer)
        .unwrap();
    assert_eq!(max_diff(&f1, &f2), 0.0);
    let ids = Tensor::new(ids_of(&r["input_ids"]).as_slice(), &Device::Cpu)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let logits = |m: &LoadedModel| {
        let mut cache = m.model.text.new_cache();
        let h = m
            .model
            .forward(&ids, Some(&f1), &mut cache, Mode::Infer)
            .unwrap();
        m.model.text.logits(&h).unwrap()
    };
    assert_eq!(max_diff(&logits(&lm), &logits(&sharded)), 0.0);
}
