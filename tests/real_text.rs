//! Real pretrained text weights in the loop (issue 15): SmolLM2-135M-Instruct's Q4_1 GGUF
//! imported as the text half of the 256M (`scaffold --text-from`), judged by independent
//! engines: transformers (tests/fixtures/real_text, make_real_text_fixtures.py) and stock
//! llama.cpp running the ORIGINAL GGUF in-process. Skips when the GGUF is not cached
//! (tests/common/real_text.rs).

mod common;

use candle_core::{DType, Device, Tensor};
use common::real_text::{checkpoint, expected, fixture_dir, gguf, sha256_file};
use litevla::model::generate::{generate, greedy, GenerateOptions};
use litevla::model::{LoadedModel, Mode};
use llama_cpp_2::context::params::LlamaContextParams;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::LlamaModel;
use serde_json::Value;
use std::num::NonZeroU32;
use std::sync::OnceLock;

fn ids(v: &Value) -> Vec<u32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u32)
        .collect()
}

fn model() -> Option<&'static LoadedModel> {
    static M: OnceLock<Option<LoadedModel>> = OnceLock::new();
    M.get_or_init(|| {
        let dir = checkpoint()?;
        Some(LoadedModel::load(dir.to_str().unwrap(), &Device::Cpu).unwrap())
    })
    .as_ref()
}

#[test]
fn the_import_is_deterministic_the_fixtures_checkpoint() {
    let Some(dir) = checkpoint() else { return };
    let exp = expected();
    assert_eq!(
        sha256_file(&gguf().unwrap()),
        exp["gguf_sha256"].as_str().unwrap()
    );
    // The bytes transformers judged are the bytes this build writes.
    assert_eq!(
        sha256_file(&dir.join("model.safetensors")),
        exp["checkpoint_sha256"].as_str().unwrap()
    );
    for (key, keys) in exp["loading_info"].as_object().unwrap() {
        assert_eq!(
            keys.as_array().unwrap().len(),
            0,
            "transformers {key}: {keys}"
        );
    }
}

#[test]
fn greedy_answers_equal_transformers() {
    let Some(lm) = model() else { return };
    let exp = expected();
    let max_new = exp["max_new_tokens"].as_u64().unwrap() as usize;
    for (name, case) in exp["chat"].as_object().unwrap() {
        let prompt = case["prompt"].as_str().unwrap();
        let prompt_ids = lm.processor.tokenize(prompt).unwrap();
        assert_eq!(prompt_ids, ids(&case["ids"]), "{name}: prompt ids");
        let gen = generate(
            &lm.model,
            &prompt_ids,
            None,
            &GenerateOptions {
                max_new_tokens: max_new,
                eos: lm.eos_ids().unwrap(),
                ..Default::default()
            },
        )
        .unwrap();
        let text = lm.processor.tokenizer().decode(&gen.tokens, true).unwrap();
        eprintln!("{name}: candle answers {text:?}");
        assert_eq!(gen.tokens, ids(&case["greedy"]), "{name}: {text:?}");
    }
    let answer = exp["chat"]["chatml"]["text"].as_str().unwrap();
    assert!(answer.contains("Paris"), "{answer:?}");
}

#[test]
fn frame_logits_equal_transformers_within_1e_3() {
    let Some(lm) = model() else { return };
    let exp = expected();
    let frame = image::open(fixture_dir().join("frame_512.png"))
        .unwrap()
        .to_rgb8();
    let instruction = exp["frame"]["instruction"].as_str().unwrap();
    let enc = lm.processor.encode(&frame, instruction).unwrap();
    assert_eq!(enc.input_ids, ids(&exp["frame"]["input_ids"]), "prompt ids");
    let feats = lm.model.frame_features(&enc.pixels, Mode::Infer).unwrap();
    let all = common::model::all_logits(lm, &enc.input_ids, Some(&feats));
    let n = all.dim(0).unwrap();
    let tail = all.narrow(0, n - 2, 2).unwrap();
    let want = common::model::load(&fixture_dir().join("frame_logits.safetensors"))["logits_tail"]
        .to_dtype(DType::F32)
        .unwrap();
    let diff = common::model::max_diff(&tail, &want);
    eprintln!("max |logit(candle) - logit(transformers)| on the 512 px frame: {diff:e}");
    assert!(diff <= 1e-3, "max logit diff {diff}");
}

/// Strings for the tokenizer check: chat markup, digits (split one by one), unicode, runs of
/// whitespace, code, contractions.
const TEXTS: &[&str] = &[
    "<|im_start|>user\nturn left 90 degrees<|im_end|>\n<|im_start|>assistant\n",
    "1234567890 3.14159 -42 1,000,000 x2 2x 0.001",
    "Café naïve résumé façade Ångström — 机器人 前进 ロボット 로봇 привет мир مرحبا",
    "Emoji: 🤖👍🏽🇺🇸 and ❤️ → ± µs …",
    "  leading and trailing  ",
    "multiple   internal    spaces\t\ttabs\nnewlines\r\n\n\n end",
    "    def move_forward(speed, dt=0.1):\n        return speed * dt  # metres\n",
    "I'm sure they'll say it's fine, don't you think? We've seen it.",
    "<|endoftext|><jupyter_code><empty_output> <|im_start|",
];

/// One function: llama.cpp allows one backend per process.
#[test]
fn llama_cpp_on_the_original_gguf_tokenizes_and_answers_the_same() {
    let Some(lm) = model() else { return };
    let exp = expected();
    let backend = LlamaBackend::init().unwrap();
    let model = LlamaModel::load_from_file(&backend, gguf().unwrap(), &LlamaModelParams::default())
        .unwrap();
    let vocab = model.vocab();
    for text in TEXTS {
        let ours = lm.processor.tokenize(text).unwrap();
        let stock: Vec<u32> = vocab
            .tokenize(text.as_bytes(), false, true)
            .iter()
            .map(|t| t.0 as u32)
            .collect();
        assert_eq!(ours, stock, "{text:?}");
    }

    let case = &exp["chat"]["chatml"];
    let prompt = ids(&case["ids"]);
    let mut ctx = model
        .new_context(
            &backend,
            LlamaContextParams::default()
                .with_n_ctx(NonZeroU32::new(256))
                .with_n_threads(2)
                .with_n_threads_batch(2),
        )
        .unwrap();
    let mut batch = LlamaBatch::new(prompt.len(), 1);
    for (i, &t) in prompt.iter().enumerate() {
        batch
            .add(
                llama_cpp_2::token::LlamaToken(t as i32),
                i as i32,
                &[0],
                i + 1 == prompt.len(),
            )
            .unwrap();
    }
    ctx.decode(&mut batch).unwrap();
    let max_new = exp["max_new_tokens"].as_u64().unwrap() as usize;
    let mut answer = Vec::new();
    let mut logits_at = batch.n_tokens() - 1;
    while answer.len() < max_new {
        let logits = Tensor::new(ctx.get_logits_ith(logits_at), &Device::Cpu).unwrap();
        let next = greedy(&logits).unwrap();
        answer.push(next);
        let token = llama_cpp_2::token::LlamaToken(next as i32);
        if vocab.is_eog(token) {
            break;
        }
        batch.clear();
        batch
            .add(token, (prompt.len() + answer.len() - 1) as i32, &[0], true)
            .unwrap();
        ctx.decode(&mut batch).unwrap();
        logits_at = 0;
    }
    let text = lm.processor.tokenizer().decode(&answer, true).unwrap();
    eprintln!("llama.cpp (original Q4_1) answers {text:?}");
    assert_eq!(answer, ids(&case["greedy"]), "{text:?}");
}
