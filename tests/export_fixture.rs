//! Our export of the tiny scaffold against what stock convert_hf_to_gguf.py writes for it
//! (tests/fixtures/export/convert_tiny.json, made by tests/fixtures/make_export_fixture.py):
//! every metadata key with its GGUF type and value, every tensor's name, ne, type and bytes.
//! Equal F32 tensor bytes also mean llama.cpp's quantizer gets the same input from both, so the
//! quantized files' tensors are the same too.

mod common;

use candle_core::quantized::gguf_file::{Content, Value};
use indicatif::ProgressBar;
use litevla::export::{export, ExportOptions, Quant};
use litevla::model::scaffold::{write_scaffold, Preset, WeightDtype};
use serde_json::Value as Json;
use sha2::{Digest, Sha256};
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

/// Keys that differ on purpose.
const EXPECTED_DIFFERENCES: &[(&str, &str)] = &[
    // convert derives "Tiny" from the folder name; we write the export name as given.
    ("general.name", "cosmetic"),
    // convert's parameter-count label; llama.cpp only prints it.
    ("general.size_label", "cosmetic"),
    // convert copies size.longest_edge (1024: mtmd would upscale to 4x4 tiles); we write the
    // tile size so mtmd makes the 1 tile + overview layout litevla trains with.
    ("clip.vision.preproc_image_size", "canonical layout"),
];

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::U8(_) => "UINT8",
        Value::I8(_) => "INT8",
        Value::U16(_) => "UINT16",
        Value::I16(_) => "INT16",
        Value::U32(_) => "UINT32",
        Value::I32(_) => "INT32",
        Value::U64(_) => "UINT64",
        Value::I64(_) => "INT64",
        Value::F32(_) => "FLOAT32",
        Value::F64(_) => "FLOAT64",
        Value::Bool(_) => "BOOL",
        Value::String(_) => "STRING",
        Value::Array(_) => "ARRAY",
    }
}

/// A scalar as the fixture's JSON has it (Python's `str()` for the array hash).
fn scalar(v: &Value) -> (Json, String) {
    match v {
        Value::U8(x) => (Json::from(*x), x.to_string()),
        Value::I8(x) => (Json::from(*x), x.to_string()),
        Value::U16(x) => (Json::from(*x), x.to_string()),
        Value::I16(x) => (Json::from(*x), x.to_string()),
        Value::U32(x) => (Json::from(*x), x.to_string()),
        Value::I32(x) => (Json::from(*x), x.to_string()),
        Value::U64(x) => (Json::from(*x), x.to_string()),
        Value::I64(x) => (Json::from(*x), x.to_string()),
        Value::F32(x) => (Json::from(*x as f64), x.to_string()),
        Value::F64(x) => (Json::from(*x), x.to_string()),
        Value::Bool(x) => (Json::from(*x), x.to_string()),
        Value::String(x) => (Json::from(x.as_str()), x.clone()),
        Value::Array(_) => panic!("nested array"),
    }
}

fn record(v: &Value) -> Json {
    match v {
        Value::Array(items) => {
            let mut r = serde_json::json!({
                "type": "ARRAY",
                "elem": items.first().map(type_name),
                "len": items.len(),
            });
            let parts: Vec<(Json, String)> = items.iter().map(scalar).collect();
            if items.len() > 16 {
                let text: Vec<&str> = parts.iter().map(|p| p.1.as_str()).collect();
                r["sha256"] = Json::from(format!("{:x}", Sha256::digest(text.join("\n"))));
            } else {
                r["value"] = Json::Array(parts.into_iter().map(|p| p.0).collect());
            }
            r
        }
        _ => serde_json::json!({"type": type_name(v), "value": scalar(v).0}),
    }
}

fn compare(ours: &Path, want: &Json, differences: &mut Vec<String>) {
    let mut f = std::fs::File::open(ours).unwrap();
    let c = Content::read(&mut f).unwrap();
    let name = ours.file_name().unwrap().to_string_lossy().into_owned();
    let want_meta = want["metadata"].as_object().unwrap();
    let mut keys: Vec<&String> = want_meta.keys().chain(c.metadata.keys()).collect();
    keys.sort();
    keys.dedup();
    for key in keys {
        let got = c.metadata.get(key).map(record);
        let exp = want_meta.get(key);
        if got.as_ref() != exp {
            differences.push(format!("{name}: {key}: ours {got:?}, convert {exp:?}"));
        }
    }
    let want_t = want["tensors"].as_object().unwrap();
    let mut names: Vec<&String> = c.tensor_infos.keys().collect();
    names.sort();
    let want_names: Vec<&String> = want_t.keys().collect();
    assert_eq!(names, want_names, "{name}: tensor names");
    for (tname, info) in &c.tensor_infos {
        let exp = &want_t[tname];
        let ne: Vec<usize> = info.shape.dims().iter().rev().copied().collect();
        assert_eq!(Json::from(ne), exp["ne"], "{name}: {tname} ne");
        assert_eq!(
            format!("{:?}", info.ggml_dtype),
            exp["type"].as_str().unwrap(),
            "{name}: {tname} type"
        );
        let n =
            info.shape.elem_count() / info.ggml_dtype.block_size() * info.ggml_dtype.type_size();
        let mut bytes = vec![0u8; n];
        f.seek(SeekFrom::Start(c.tensor_data_offset + info.offset))
            .unwrap();
        f.read_exact(&mut bytes).unwrap();
        assert_eq!(
            format!("{:x}", Sha256::digest(&bytes)),
            exp["sha256"].as_str().unwrap(),
            "{name}: {tname} bytes"
        );
    }
}

/// Every difference from convert is one of [`EXPECTED_DIFFERENCES`] or `extra`.
fn assert_only_expected(differences: &[String], extra: &[&str]) {
    let unexpected: Vec<&String> = differences
        .iter()
        .filter(|d| {
            !EXPECTED_DIFFERENCES
                .iter()
                .map(|(k, _)| *k)
                .chain(extra.iter().copied())
                .any(|k| d.contains(&format!(": {k}: ")))
        })
        .collect();
    assert!(
        unexpected.is_empty(),
        "differences from convert: {unexpected:#?}"
    );
}

#[test]
fn export_matches_stock_convert() {
    let fixture: Json =
        serde_json::from_str(include_str!("fixtures/export/convert_tiny.json")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let model = tmp.path().join("tiny");
    let seed = fixture["scaffold"]["seed"].as_u64().unwrap();
    write_scaffold(
        Preset::Tiny,
        &model,
        seed,
        WeightDtype::F32,
        &ProgressBar::hidden(),
        false,
    )
    .unwrap();
    let mut differences = Vec::new();
    for quant in [Quant::F32, Quant::F16] {
        let opts = ExportOptions {
            model: model.clone(),
            out_dir: tmp.path().join("export"),
            name: None,
            quant,
            mmproj_quant: Some(quant),
            overrides: vec![],
            contract: None,
            threads: 2,
            imatrix: None,
        };
        let r = export(&opts, &ProgressBar::hidden()).unwrap();
        let q = quant.suffix();
        compare(
            &r.text,
            &fixture["files"][format!("tiny-{q}")],
            &mut differences,
        );
        compare(
            &r.mmproj,
            &fixture["files"][format!("mmproj-tiny-{q}")],
            &mut differences,
        );
    }
    assert_only_expected(&differences, &[]);
    // Each listed difference is real (the list does not hide keys that now agree).
    for (k, _) in EXPECTED_DIFFERENCES {
        assert!(
            differences.iter().any(|d| d.contains(&format!(": {k}: "))),
            "{k} now agrees"
        );
    }
}

/// The real-text 256M (tests/common/real_text.rs): its text GGUF against stock convert with NO
/// pre-tokenizer patch (tests/fixtures/real_text/convert_text_f32.json), so the tokenizer the
/// import rebuilt hashes to SmolLM's `smollm` and every key and tensor agrees.
#[test]
fn real_text_export_matches_unpatched_stock_convert() {
    let Some(model) = common::real_text::checkpoint() else {
        return;
    };
    let path = common::real_text::fixture_dir().join("convert_text_f32.json");
    let fixture: Json = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert!(
        fixture["patch"].is_null(),
        "the fixture was made without a patch"
    );
    let tmp = tempfile::tempdir().unwrap();
    let opts = ExportOptions {
        model: model.to_path_buf(),
        out_dir: tmp.path().join("export"),
        name: None,
        quant: Quant::F32,
        // The mmproj is scaffolded vision (covered by the tiny fixture): the cheapest type.
        mmproj_quant: Some(Quant::F16),
        overrides: vec![],
        contract: None,
        threads: 2,
        imatrix: None,
    };
    let r = export(&opts, &ProgressBar::hidden()).unwrap();
    let mut differences = Vec::new();
    compare(&r.text, &fixture["files"]["text-f32"], &mut differences);
    // convert also derives a basename from the folder name ("real-text" of real-text-256m).
    assert_only_expected(&differences, &["general.basename"]);
}

fn tiny(dir: &Path) -> std::path::PathBuf {
    let model = dir.join("tiny");
    common::model::scaffold_tiny(&model, 3, WeightDtype::F32);
    model
}

fn try_export(model: &Path, out: &Path, quant: Quant, overrides: &[&str]) -> litevla::Result<()> {
    let opts = ExportOptions {
        model: model.to_path_buf(),
        out_dir: out.to_path_buf(),
        name: None,
        quant,
        mmproj_quant: None,
        overrides: overrides.iter().map(|o| o.parse().unwrap()).collect(),
        contract: None,
        threads: 2,
        imatrix: None,
    };
    export(&opts, &ProgressBar::hidden()).map(|_| ())
}

fn edit_json(path: &Path, f: impl FnOnce(&mut Json)) {
    let mut v: Json = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn bad_inputs_are_clear_errors_and_leave_no_files() {
    let tmp = tempfile::tempdir().unwrap();
    let model = tiny(tmp.path());
    let out = tmp.path().join("out");

    let e = try_export(&model, &out, Quant::Q4KM, &[r"no_such_tensor=q8_0"]).unwrap_err();
    assert!(
        e.to_string().contains("no_such_tensor=q8_0") && e.to_string().contains("matches no"),
        "{e}"
    );
    // Overrides only act in a quantizer run.
    let e = try_export(&model, &out, Quant::F16, &[r"ffn_down=q8_0"]).unwrap_err();
    assert!(e.to_string().contains("matches no"), "{e}");
    assert!(!out.exists() || std::fs::read_dir(&out).unwrap().count() == 0);

    let cfg = model.join("config.json");
    let original = std::fs::read_to_string(&cfg).unwrap();
    edit_json(&cfg, |v| {
        v["vision_config"]["hidden_size"] = Json::from(128)
    });
    let e = try_export(&model, &out, Quant::F32, &[])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("modality_projection") && e.contains("hidden size"),
        "{e}"
    );
    std::fs::write(&cfg, original).unwrap();

    edit_json(&model.join("tokenizer.json"), |v| {
        let added = v["added_tokens"].as_array_mut().unwrap();
        added.retain(|t| t["content"] != "<global-img>");
    });
    let e = try_export(&model, &out, Quant::F32, &[])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("tokenizer.json") && e.contains("<global-img>"),
        "{e}"
    );
    assert!(!out.exists() || std::fs::read_dir(&out).unwrap().count() == 0);
}

#[test]
fn cli_rejects_unknown_quant_types() {
    use clap::Parser;
    let parse = |args: &[&str]| litevla::cli::Cli::try_parse_from(args).map(|_| ());
    let e = parse(&["litevla", "export", "--model", "m", "--quant", "q3_k_s"]).unwrap_err();
    assert!(e.to_string().contains("q3_k_s"), "{e}");
    let e = parse(&[
        "litevla",
        "export",
        "--model",
        "m",
        "--quant",
        "f16",
        "--tensor-type",
        "x=q9",
    ])
    .unwrap_err();
    assert!(e.to_string().contains("unknown type"), "{e}");
    parse(&[
        "litevla",
        "export",
        "--model",
        "m",
        "--quant",
        "q4_k_m",
        "--mmproj-quant",
        "q8_0",
    ])
    .unwrap();
}

#[test]
fn action_contract_travels_as_litevla_keys() {
    use litevla::action::contract::{ActionContract, CONTRACT_FILE};
    use litevla::action::{CodecRequest, Interval};
    let tmp = tempfile::tempdir().unwrap();
    let model = tiny(tmp.path());
    let tok = tokenizers::Tokenizer::from_file(model.join("tokenizer.json")).unwrap();
    let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.0, 1.0)];
    let c = ActionContract::build(&tok, &CodecRequest::default(), limits, Some(limits)).unwrap();
    c.save(&model.join(CONTRACT_FILE)).unwrap();
    let opts = ExportOptions {
        model: model.clone(),
        out_dir: tmp.path().join("out"),
        name: None,
        quant: Quant::F16,
        mmproj_quant: None,
        overrides: vec![],
        contract: None,
        threads: 2,
        imatrix: None,
    };
    let r = export(&opts, &ProgressBar::hidden()).unwrap();
    let content = Content::read(&mut std::fs::File::open(&r.text).unwrap()).unwrap();
    let json = content.metadata["litevla.contract.json"]
        .to_string()
        .unwrap();
    assert_eq!(ActionContract::from_json(json, "gguf").unwrap(), c);
    let ids = content.metadata["litevla.contract.token_ids"]
        .to_vec()
        .unwrap();
    assert_eq!(ids.len(), c.used_token_ids().len());
    assert_eq!(r.manifest.contract.as_deref(), Some(c.to_json().as_str()));
}
