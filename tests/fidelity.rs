//! `litevla fidelity` on the tiny scaffold: llama.cpp's per-position logits are candle's (so
//! each KL term compares the right rows), a file against itself scores KL 0 and full
//! agreement, and a Q4_K_M export scores a positive KL.

mod common;

use candle_core::{Device, Tensor};
use indicatif::ProgressBar;
use litevla::export::{export, ExportOptions, Quant};
use litevla::runtime::text::TextGguf;
use litevla::validate::fidelity::{measure, read_prompts};
use std::path::Path;

#[test]
fn fidelity_scores_files_of_the_tiny_scaffold() {
    let tmp = tempfile::tempdir().unwrap();
    let (dir, lm) = common::model::tiny(tmp.path());
    let gguf = |quant: Quant| {
        let opts = ExportOptions {
            model: dir.clone(),
            out_dir: tmp.path().join(quant.suffix()),
            name: None,
            quant,
            mmproj_quant: Some(Quant::F16),
            overrides: vec![],
            contract: None,
            threads: 2,
            imatrix: None,
        };
        export(&opts, &ProgressBar::hidden()).unwrap().text
    };
    let (f32_file, q4) = (gguf(Quant::F32), gguf(Quant::Q4KM));

    let prompts_file =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fidelity/prompts.txt");
    let prompts = read_prompts(&prompts_file).unwrap();
    let text = TextGguf::open(&f32_file, 2).unwrap();
    let ids = text.tokenize(&prompts[0]);
    assert_eq!(ids, lm.processor.tokenize(&prompts[0]).unwrap());
    let got = text.logits(&ids).unwrap();
    let want = common::model::all_logits(&lm, &ids, None);
    let got = Tensor::from_vec(got, want.dims(), &Device::Cpu).unwrap();
    let diff = common::model::max_diff(&got, &want);
    assert!(diff < 1e-2, "llama.cpp F32 vs candle logits: {diff}");

    let r = measure(
        &f32_file,
        &[&f32_file, &q4],
        &prompts[..4],
        2,
        &ProgressBar::hidden(),
    )
    .unwrap();
    let (same, quant) = (&r.candidates[0], &r.candidates[1]);
    assert!(same.positions > 50, "{same:?}");
    assert_eq!(same.top1_agreement, 1.0);
    assert!(same.mean_kl.abs() < 1e-6, "{same:?}");
    assert_eq!(quant.positions, same.positions);
    assert!(quant.mean_kl > 1e-6, "{quant:?}");
    assert!(r.markdown().contains("| top-1 agreement |"));
}
