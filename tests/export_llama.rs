//! The exported GGUF pair in stock llama.cpp (llama-cpp-2 + mtmd): it loads, and greedy decoding
//! on the F32 export follows candle (logits within 1e-3). tests/runtime.rs proves the layout.
//! One test function, because llama.cpp allows one backend per process.

use candle_core::Device;
use indicatif::ProgressBar;
use litevla::export::{export, ExportOptions, Quant};
use litevla::model::generate::{generate, GenerateOptions};
use litevla::model::scaffold::{write_scaffold, Preset, WeightDtype};
use litevla::model::{LoadedModel, Mode};
use llama_cpp_2::context::params::{KvCacheType, LlamaContextParams};
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::LlamaModel;
use llama_cpp_2::mtmd::{
    mtmd_default_marker, MtmdBitmap, MtmdContext, MtmdContextParams, MtmdInputText,
};
use llama_cpp_2::token::LlamaToken;
use std::ffi::CString;
use std::num::NonZeroU32;

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn stock_llama_cpp_runs_the_export_like_candle() {
    let tmp = tempfile::tempdir().unwrap();
    let model_dir = tmp.path().join("tiny");
    write_scaffold(
        Preset::Tiny,
        &model_dir,
        11,
        WeightDtype::F32,
        &ProgressBar::hidden(),
        false,
    )
    .unwrap();
    let out = tmp.path().join("export");
    let opts = |quant| ExportOptions {
        model: model_dir.clone(),
        out_dir: out.clone(),
        name: None,
        quant,
        mmproj_quant: None,
        overrides: vec![],
        contract: None,
        threads: 2,
        imatrix: None,
    };
    let f32_files = export(&opts(Quant::F32), &ProgressBar::hidden()).unwrap();
    // Q4_K_M with the override hook: every ffn_down forced to Q8_0.
    let q4 = export(
        &ExportOptions {
            overrides: vec![r"ffn_down\.weight=q8_0".parse().unwrap()],
            ..opts(Quant::Q4KM)
        },
        &ProgressBar::hidden(),
    )
    .unwrap();
    // A Q4_K_M vision projector too (`--mmproj-quant q4_k_m`), under its own name.
    let q4_mmproj = export(
        &ExportOptions {
            name: Some("tiny-mm4".into()),
            mmproj_quant: Some(Quant::Q4KM),
            ..opts(Quant::Q4KM)
        },
        &ProgressBar::hidden(),
    )
    .unwrap();
    let mm_types: Vec<&str> = q4_mmproj
        .manifest
        .mmproj
        .tensors
        .iter()
        .map(|r| r.ggml_type.as_str())
        .collect();
    assert!(mm_types.contains(&"Q4K"), "{mm_types:?}");
    let types = |pred: &dyn Fn(&str) -> bool| -> Vec<String> {
        let t = &q4.manifest.text.tensors;
        t.iter()
            .filter(|r| pred(&r.name))
            .map(|r| r.ggml_type.clone())
            .collect()
    };
    // The tiny scaffold has 2 text layers: one of each projection per layer, two norms per
    // layer plus the output norm. Exact lists, so a renamed tensor cannot pass as "none".
    assert_eq!(types(&|n| n.ends_with("ffn_down.weight")), ["Q8_0"; 2]);
    assert_eq!(types(&|n| n.ends_with("attn_q.weight")), ["Q4K"; 2]);
    assert_eq!(types(&|n| n.ends_with("_norm.weight")), ["F32"; 2 * 2 + 1]);

    // candle reference.
    let candle = LoadedModel::load(model_dir.to_str().unwrap(), &Device::Cpu).unwrap();
    let img = litevla::model::image::pattern_frame(candle.processor.tile_size() as u32);
    let instruction = "Drive to the red cube.";
    let enc = candle.processor.encode(&img, instruction).unwrap();
    let feats = candle
        .model
        .frame_features(&enc.pixels, Mode::Infer)
        .unwrap();
    let steps = 4;
    let gen = generate(
        &candle.model,
        &enc.input_ids,
        Some(&feats),
        &GenerateOptions {
            max_new_tokens: steps,
            eos: vec![],
            keep_logits: true,
            constraint: None,
        },
    )
    .unwrap();

    let backend = LlamaBackend::init().unwrap();
    let marker = mtmd_default_marker();
    let block = candle.processor.image_block(&enc.pixels.grid);
    let mtmd_prompt = enc.prompt.replacen(&block, marker, 1);
    assert_ne!(mtmd_prompt, enc.prompt, "the image block is in the prompt");

    for (files, check_logits) in [(&f32_files, true), (&q4, false), (&q4_mmproj, false)] {
        let model = LlamaModel::load_from_file(&backend, &files.text, &LlamaModelParams::default())
            .unwrap();
        let mut ctx = model
            .new_context(
                &backend,
                LlamaContextParams::default()
                    .with_n_ctx(NonZeroU32::new(1024))
                    .with_n_batch(512)
                    .with_n_ubatch(512)
                    .with_n_threads(2)
                    .with_n_threads_batch(2)
                    // llama.cpp's default F16 KV cache would round what candle keeps in F32.
                    .with_type_k(KvCacheType::F32)
                    .with_type_v(KvCacheType::F32)
                    .with_flash_attention_policy(llama_cpp_sys_2::LLAMA_FLASH_ATTN_TYPE_DISABLED),
            )
            .unwrap();
        let mut mctx = MtmdContext::init_from_file(
            files.mmproj.to_str().unwrap(),
            &model,
            &MtmdContextParams {
                use_gpu: false,
                print_timings: false,
                n_threads: 2,
                media_marker: CString::new(marker).unwrap(),
                image_min_tokens: -1,
                image_max_tokens: -1,
            },
        )
        .unwrap();
        assert!(mctx.support_vision());
        let bitmap = MtmdBitmap::from_image_data(img.width(), img.height(), img.as_raw()).unwrap();
        let chunks = mctx
            .tokenize(
                MtmdInputText {
                    text: mtmd_prompt.clone(),
                    add_special: true,
                    parse_special: true,
                },
                &[&bitmap],
            )
            .unwrap();
        // The token layout (mtmd == our processor) is proven through the runtime in
        // tests/runtime.rs; here only the positions, which the decode steps continue.
        assert_eq!(chunks.total_positions() as usize, enc.input_ids.len());

        let n_prompt = chunks
            .eval_chunks(&mut mctx, &mut ctx, 0, 0, 512, true)
            .unwrap();
        let mut logits = ctx.get_logits_ith(-1).to_vec();
        let mut tokens = Vec::new();
        let mut worst = 0f32;
        for step in 0..steps {
            let next = argmax(&logits);
            if check_logits {
                let reference = gen.step_logits[step].to_vec1::<f32>().unwrap();
                worst = worst.max(max_diff(&logits, &reference));
            }
            tokens.push(next);
            let mut batch = LlamaBatch::new(8, 1);
            batch
                .add(LlamaToken(next as i32), n_prompt + step as i32, &[0], true)
                .unwrap();
            ctx.decode(&mut batch).unwrap();
            logits = ctx.get_logits_ith(0).to_vec();
        }
        if check_logits {
            // Reached 4.8e-4 on the tiny scaffold; what remains is mtmd's vision attention,
            // which casts K/V to F16 (clip flash attention, not switchable through llama-cpp-2).
            eprintln!("max |logit(candle) - logit(llama.cpp f32)| over {steps} steps: {worst:e}");
            assert!(worst < 1e-3, "max logit diff {worst}");
            assert_eq!(tokens, gen.tokens, "greedy tokens llama.cpp f32 == candle");
        }
    }
}

/// Ties go to the lowest id, as candle's greedy does.
fn argmax(v: &[f32]) -> u32 {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best as u32
}
