//! The GGUF import's reading against stock gguf-py on a small file it wrote
//! (tests/fixtures/import, made by make_gguf_import_fixture.py): every ggml type candle reads
//! dequantizes to gguf-py's values, and q/k rows put through convert's `LlamaModel.permute`
//! come back in HF order. Refusals name the key that does not fit.

mod common;

use litevla::export::names::Transform;
use litevla::import::gguf::GgufFile;
use litevla::model::scaffold::{tokenizer::N_ADDED, Preset};

fn fixture() -> std::path::PathBuf {
    common::model::fixtures().join("import")
}

fn expected(name: &str) -> Vec<f32> {
    let all = common::model::load(&fixture().join("expected.safetensors"));
    all[name].flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn every_type_dequantizes_to_gguf_py_values() {
    let mut g = GgufFile::open(&fixture().join("small.gguf")).unwrap();
    let types = [
        "f32", "f16", "bf16", "q4_0", "q4_1", "q5_0", "q5_1", "q8_0", "q2_k", "q3_k", "q4_k",
        "q5_k", "q6_k",
    ];
    for ty in types {
        let name = format!("t.{ty}");
        let got = g.dequantize(&name).unwrap();
        assert_eq!(got.shape, vec![4, 256], "{name}");
        let want = expected(&name);
        let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
        let diff = got
            .data
            .iter()
            .zip(&want)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        // gguf-py computes in numpy float32 in a different order: equal up to rounding.
        assert!(
            diff <= scale * 1e-6,
            "{name}: max diff {diff} (scale {scale})"
        );
        assert!(scale > 0.0, "{name}: all zero");
    }
}

#[test]
fn q_and_k_rows_come_back_in_hf_order() {
    let mut g = GgufFile::open(&fixture().join("small.gguf")).unwrap();
    for (gguf, transform, hf) in [
        ("blk.0.attn_q.weight", Transform::PermuteQ, "hf.q_proj"),
        ("blk.0.attn_k.weight", Transform::PermuteK, "hf.k_proj"),
    ] {
        let got = g.hf_tensor(gguf, transform).unwrap();
        assert_eq!(got.data, expected(hf), "{gguf}");
        // Read as stored, the rows are the permuted ones: the test can fail.
        let raw = g.hf_tensor(gguf, Transform::None).unwrap();
        assert_ne!(raw.data, expected(hf), "{gguf}");
    }
}

#[test]
fn a_file_that_does_not_fit_the_preset_is_refused_by_key() {
    let g = GgufFile::open(&fixture().join("small.gguf")).unwrap();
    let e = g
        .check_llama(&Preset::SmolVlm256m.config().text_config, N_ADDED)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("llama.block_count") && e.contains("small.gguf"),
        "{e}"
    );

    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.gguf");
    std::fs::write(&junk, b"GGUF but not really").unwrap();
    let e = GgufFile::open(&junk).err().unwrap().to_string();
    assert!(e.contains("junk.gguf"), "{e}");
}
