//! `litevla calibrate` and `export --imatrix` against stock llama.cpp: the fixture in
//! tests/fixtures/imatrix/ was made by stock llama-imatrix and llama-quantize (commit and build
//! flags in stock.json) on the committed tiny pretrained base, by make_imatrix_fixture.py.

mod common;

use common::{expect, expect_in};
use litevla::artifact::Manifest;
use litevla::calibrate::Imatrix;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fixture() -> (PathBuf, serde_json::Value) {
    let dir = root().join("tests/fixtures/imatrix");
    let stock =
        serde_json::from_str(&std::fs::read_to_string(dir.join("stock.json")).unwrap()).unwrap();
    (dir, stock)
}

fn sha256(p: &Path) -> String {
    litevla::artifact::FileDigest::of(p).unwrap().sha256
}

fn base() -> String {
    root()
        .join("checkpoints/tiny-pretrained/model")
        .display()
        .to_string()
}

/// The F32 text file of the base, checked to be the bytes stock's tools were run on.
fn f32_export(tmp: &Path, stock: &serde_json::Value) -> PathBuf {
    let out = tmp.join("f32");
    let o = out.to_str().unwrap();
    expect(
        &[
            "export",
            "--model",
            &base(),
            "--quant",
            "f32",
            "--name",
            "base",
            "--out",
            o,
        ],
        0,
    );
    let text = out.join("base-f32.gguf");
    assert_eq!(
        sha256(&text),
        stock["f32_sha256"].as_str().unwrap(),
        "the F32 export is not the file the fixture's stock runs quantized"
    );
    text
}

#[test]
fn export_with_an_imatrix_is_byte_identical_to_stock_llama_quantize() {
    let (dir, stock) = fixture();
    let tmp = tempfile::tempdir().unwrap();
    f32_export(tmp.path(), &stock);
    let work = tmp.path().join("work");
    std::fs::create_dir(&work).unwrap();
    std::fs::copy(
        dir.join("stock.imatrix.gguf"),
        work.join("stock.imatrix.gguf"),
    )
    .unwrap();
    let b = base();
    let common = [
        "export", "--model", &b, "--quant", "q4_k_m", "--name", "base",
    ];
    // The imatrix is named relative to `work`, as stock was given it.
    expect_in(
        &work,
        &[
            &common[..],
            &["--imatrix", "stock.imatrix.gguf", "--out", "cal"],
        ]
        .concat(),
        0,
    );
    expect_in(&work, &[&common[..], &["--out", "plain"]].concat(), 0);
    let (cal, plain) = (
        work.join("cal/base-q4_k_m.gguf"),
        work.join("plain/base-q4_k_m.gguf"),
    );
    assert_eq!(
        sha256(&cal),
        stock["q4_k_m_imatrix_sha256"].as_str().unwrap()
    );
    assert_eq!(
        sha256(&plain),
        stock["q4_k_m_plain_sha256"].as_str().unwrap()
    );
    // Not the same file: the weighted rounding changed bytes (an ignored imatrix would not).
    assert_ne!(sha256(&cal), sha256(&plain));
    let m = Manifest::from_json_slice(
        &std::fs::read(work.join("cal/base-q4_k_m.manifest.json")).unwrap(),
        "manifest",
    )
    .unwrap();
    let im = m.imatrix.expect("the manifest names the imatrix");
    assert_eq!(im.file.sha256, stock["imatrix_sha256"].as_str().unwrap());
    assert_eq!(im.entries, 14);
}

#[test]
fn calibrate_on_text_agrees_with_stock_llama_imatrix() {
    let (dir, stock) = fixture();
    let tmp = tempfile::tempdir().unwrap();
    let f32 = f32_export(tmp.path(), &stock);
    let ours = tmp.path().join("ours.imatrix.gguf");
    let text = dir.join("calibration.txt");
    let chunk = stock["chunk"].as_u64().unwrap().to_string();
    expect(
        &[
            "calibrate",
            "--model",
            f32.to_str().unwrap(),
            "--text",
            text.to_str().unwrap(),
            "--chunk",
            &chunk,
            "--out",
            ours.to_str().unwrap(),
        ],
        0,
    );
    let (a, b) = (
        Imatrix::read(&dir.join("stock.imatrix.gguf")).unwrap(),
        Imatrix::read(&ours).unwrap(),
    );
    assert_eq!((a.chunk_count, a.chunk_size), (b.chunk_count, b.chunk_size));
    assert_eq!(
        a.entries.keys().collect::<Vec<_>>(),
        b.entries.keys().collect::<Vec<_>>()
    );
    let (wa, wb) = (a.quantizer_weights(), b.quantizer_weights());
    let mut worst = 0f64;
    for ((name, x), (_, y)) in wa.iter().zip(&wb) {
        assert_eq!(a.entries[name].counts, b.entries[name].counts, "{name}");
        for (j, (&x, &y)) in x.iter().zip(y).enumerate() {
            let rel = f64::from((x - y).abs()) / f64::from(x.abs()).max(1e-30);
            assert!(rel <= 1e-4, "{name} column {j}: stock {x}, ours {y}");
            worst = worst.max(rel);
        }
    }
    eprintln!("largest relative difference from stock: {worst:.2e}");
    assert_eq!(
        b.provenance["model_sha256"],
        stock["f32_sha256"].as_str().unwrap()
    );
}

#[test]
fn calibrate_refuses_a_quantized_model_and_too_little_text() {
    let (dir, stock) = fixture();
    let tmp = tempfile::tempdir().unwrap();
    let f32 = f32_export(tmp.path(), &stock);
    let out = tmp.path().join("m.gguf");
    let o = out.to_str().unwrap();
    let short = tmp.path().join("short.txt");
    std::fs::write(&short, "Drive to the red box.").unwrap();
    let e = expect(
        &[
            "calibrate",
            "--model",
            f32.to_str().unwrap(),
            "--text",
            short.to_str().unwrap(),
            "--out",
            o,
        ],
        2,
    );
    assert!(e.contains("short.txt") && e.contains("at least"), "{e}");
    let q = tmp.path().join("q");
    let qs = q.to_str().unwrap();
    expect(
        &[
            "export",
            "--model",
            &base(),
            "--quant",
            "q8_0",
            "--name",
            "b",
            "--out",
            qs,
        ],
        0,
    );
    let text = dir.join("calibration.txt");
    let e = expect(
        &[
            "calibrate",
            "--model",
            q.join("b-q8_0.gguf").to_str().unwrap(),
            "--text",
            text.to_str().unwrap(),
            "--out",
            o,
        ],
        2,
    );
    assert!(e.contains("b-q8_0.gguf") && e.contains("F32 export"), "{e}");
    assert!(!out.exists(), "nothing written on failure");
    let e = expect(
        &[
            "export",
            "--model",
            &base(),
            "--quant",
            "q4_k_m",
            "--imatrix",
            text.to_str().unwrap(),
            "--out",
            qs,
        ],
        2,
    );
    assert!(
        e.contains("calibration.txt") && e.contains("importance matrix"),
        "{e}"
    );
}
