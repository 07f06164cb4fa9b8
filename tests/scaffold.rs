//! `litevla scaffold`: the 256M preset against the real SmolVLM-256M-Instruct inventory, same seed
//! -> same bytes, the written files, the CLI, and the tokenizer against ids HF's AutoTokenizer
//! produced on our tokenizer.json (fixtures from tests/fixtures/check_scaffold.py).

mod common;

use indicatif::ProgressBar;
use litevla::model::scaffold::{
    self, parameter_count, tensor_inventory, tokenizer, write_scaffold, Preset, WeightDtype,
};
use litevla::model::Idefics3Config;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::Path;

/// The real checkpoint's tensors (research notes smolvlm-candle.md §1.2, written out by hand so
/// the test does not derive them from the code under test).
fn real_smolvlm_256m_inventory() -> BTreeMap<String, Vec<usize>> {
    let mut m = BTreeMap::new();
    let mut add = |name: String, shape: &[usize]| {
        assert!(m.insert(name, shape.to_vec()).is_none());
    };
    add("model.text_model.embed_tokens.weight".into(), &[49280, 576]);
    add("lm_head.weight".into(), &[49280, 576]);
    add("model.text_model.norm.weight".into(), &[576]);
    for i in 0..30 {
        let l = format!("model.text_model.layers.{i}");
        add(format!("{l}.self_attn.q_proj.weight"), &[576, 576]);
        add(format!("{l}.self_attn.k_proj.weight"), &[192, 576]);
        add(format!("{l}.self_attn.v_proj.weight"), &[192, 576]);
        add(format!("{l}.self_attn.o_proj.weight"), &[576, 576]);
        add(format!("{l}.mlp.gate_proj.weight"), &[1536, 576]);
        add(format!("{l}.mlp.up_proj.weight"), &[1536, 576]);
        add(format!("{l}.mlp.down_proj.weight"), &[576, 1536]);
        add(format!("{l}.input_layernorm.weight"), &[576]);
        add(format!("{l}.post_attention_layernorm.weight"), &[576]);
    }
    let v = "model.vision_model";
    add(
        format!("{v}.embeddings.patch_embedding.weight"),
        &[768, 3, 16, 16],
    );
    add(format!("{v}.embeddings.patch_embedding.bias"), &[768]);
    add(
        format!("{v}.embeddings.position_embedding.weight"),
        &[1024, 768],
    );
    for i in 0..12 {
        let l = format!("{v}.encoder.layers.{i}");
        for p in ["layer_norm1", "layer_norm2"] {
            add(format!("{l}.{p}.weight"), &[768]);
            add(format!("{l}.{p}.bias"), &[768]);
        }
        for p in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            add(format!("{l}.self_attn.{p}.weight"), &[768, 768]);
            add(format!("{l}.self_attn.{p}.bias"), &[768]);
        }
        add(format!("{l}.mlp.fc1.weight"), &[3072, 768]);
        add(format!("{l}.mlp.fc1.bias"), &[3072]);
        add(format!("{l}.mlp.fc2.weight"), &[768, 3072]);
        add(format!("{l}.mlp.fc2.bias"), &[768]);
    }
    add(format!("{v}.post_layernorm.weight"), &[768]);
    add(format!("{v}.post_layernorm.bias"), &[768]);
    add(
        "model.connector.modality_projection.proj.weight".into(),
        &[576, 12288],
    );
    m
}

#[test]
fn smolvlm_256m_preset_matches_the_real_checkpoint() {
    let cfg = Preset::SmolVlm256m.config();
    let ours: BTreeMap<String, Vec<usize>> = tensor_inventory(&cfg)
        .into_iter()
        .map(|s| (s.name, s.shape))
        .collect();
    let real = real_smolvlm_256m_inventory();
    assert_eq!(ours, real);
    assert_eq!(ours.len(), 471);
    assert_eq!(parameter_count(&cfg), 256_484_928);
    assert_eq!(cfg.image_token_id, 49190);
    assert_eq!(cfg.scale_factor, 4);
    assert_eq!(cfg.text_config.vocab_size, 49280);
    assert!(!cfg.tie_word_embeddings);
    assert_eq!(cfg.image_seq_len(), 64);
}

fn sha256_files(dir: &Path) -> BTreeMap<String, String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let bytes = std::fs::read(e.path()).unwrap();
            let digest = Sha256::digest(&bytes);
            let hex = digest.iter().map(|b| format!("{b:02x}")).collect();
            (e.file_name().to_string_lossy().into_owned(), hex)
        })
        .collect()
}

const FILES: [&str; 9] = [
    "chat_template.json",
    "config.json",
    "generation_config.json",
    "model.safetensors",
    "preprocessor_config.json",
    "processor_config.json",
    "special_tokens_map.json",
    "tokenizer.json",
    "tokenizer_config.json",
];

#[test]
fn same_seed_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let bar = ProgressBar::hidden();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    write_scaffold(Preset::Tiny, &a, 11, WeightDtype::F32, &bar, false).unwrap();
    write_scaffold(Preset::Tiny, &b, 11, WeightDtype::F32, &bar, false).unwrap();
    write_scaffold(Preset::Tiny, &c, 12, WeightDtype::F32, &bar, false).unwrap();
    let (ha, hb, hc) = (sha256_files(&a), sha256_files(&b), sha256_files(&c));
    let names: Vec<&str> = ha.keys().map(String::as_str).collect();
    assert_eq!(names, FILES.to_vec());
    assert_eq!(ha, hb);
    // Another seed changes the weights only.
    for (name, hash) in &ha {
        assert_eq!(name == "model.safetensors", hc[name] != *hash, "{name}");
    }
    // Nothing left beside the checkpoints (staging directories are renamed or removed).
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 3);
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn tiny_bf16_checkpoint_files() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("tiny");
    write_scaffold(
        Preset::Tiny,
        &out,
        5,
        WeightDtype::Bf16,
        &ProgressBar::hidden(),
        false,
    )
    .unwrap();
    let cfg = Idefics3Config::from_file(&out.join("config.json")).unwrap();
    let mut want = Preset::Tiny.config();
    want.torch_dtype = Some("bfloat16".into());
    assert_eq!(cfg, want);
    let raw = read_json(&out.join("config.json"));
    assert_eq!(raw["text_config"]["architectures"][0], "VLlama3ForCausalLM");
    assert_eq!(raw["vision_config"]["max_image_size"]["longest_edge"], 256);

    let bytes = std::fs::read(out.join("model.safetensors")).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let format = meta.metadata().as_ref().and_then(|m| m.get("format"));
    assert_eq!(format.map(String::as_str), Some("pt"));
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let inventory = tensor_inventory(&cfg);
    assert_eq!(st.len(), inventory.len());
    for spec in &inventory {
        let t = st.tensor(&spec.name).unwrap();
        assert_eq!(t.dtype(), safetensors::Dtype::BF16, "{}", spec.name);
        assert_eq!(t.shape(), &spec.shape[..], "{}", spec.name);
        let values: Vec<f32> = t
            .data()
            .chunks_exact(2)
            .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect();
        let n = values.len() as f32;
        let mean = values.iter().sum::<f32>() / n;
        let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n).sqrt();
        // Norm weights 1 + N(0, 0.1), biases N(0, 0.02), weights N(0, initializer_range 0.02).
        let (want_mean, want_std) = match spec.init {
            scaffold::Init::Norm => (1.0, 0.1),
            scaffold::Init::Bias => (0.0, 0.02),
            scaffold::Init::Normal(s) => (0.0, s),
        };
        let tol = 4.0 * want_std / n.sqrt();
        assert!(
            (mean - want_mean).abs() < tol.max(1e-3),
            "{}: mean {mean}",
            spec.name
        );
        assert!(
            (std / want_std - 1.0).abs() < 0.25,
            "{}: std {std}",
            spec.name
        );
    }

    let gen = read_json(&out.join("generation_config.json"));
    assert_eq!(gen["eos_token_id"], 2048 + 127);
    let proc = read_json(&out.join("processor_config.json"));
    assert_eq!(proc["image_seq_len"], 16);
    let tok_cfg = read_json(&out.join("tokenizer_config.json"));
    assert_eq!(tok_cfg["chat_template"], tokenizer::CHAT_TEMPLATE);
    assert_eq!(
        tok_cfg["added_tokens_decoder"]["2086"]["content"],
        "<image>"
    );
    assert_eq!(tok_cfg["eos_token"], "<end_of_utterance>");
}

#[test]
fn cli_writes_and_refuses_to_overwrite() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ckpt");
    let run = |extra: &[&str]| {
        common::bin()
            .args(["scaffold", "--preset", "tiny", "--seed", "3", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let first = run(&[]);
    assert!(first.status.success(), "{first:?}");
    assert!(String::from_utf8_lossy(&first.stdout).contains("4660736 parameters"));
    let before = sha256_files(&out);
    let again = run(&["--dtype", "bf16"]);
    assert!(!again.status.success());
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(err.contains("--force") && err.contains("ckpt"), "{err}");
    assert_eq!(sha256_files(&out), before);
    let forced = run(&["--dtype", "bf16", "--force"]);
    assert!(forced.status.success(), "{forced:?}");
    assert_ne!(
        sha256_files(&out)["model.safetensors"],
        before["model.safetensors"]
    );
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1);
}

/// HF's AutoTokenizer ids for our tokenizer.json (recorded by check_scaffold.py) must equal what
/// the Rust `tokenizers` pipeline produces, and the tokenizer must be the one they were made on.
fn check_against_hf_fixture(fixture: &str) -> tokenizers::Tokenizer {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(fixture);
    let fx = read_json(&path);
    let bpe = fx["bpe_vocab_size"].as_u64().unwrap() as usize;
    let tok = tokenizer::build_tokenizer(bpe).unwrap();
    let json = tokenizer::tokenizer_json(&tok).unwrap();
    let digest: String = Sha256::digest(json.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(
        digest,
        fx["tokenizer_json_sha256"].as_str().unwrap(),
        "the tokenizer changed since {fixture} was recorded: rerun tests/fixtures/check_scaffold.py"
    );
    for case in fx["cases"].as_array().unwrap() {
        let text = case["text"].as_str().unwrap();
        let want: Vec<u32> = case["ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        let got = tok.encode(text, true).unwrap();
        assert_eq!(got.get_ids(), &want[..], "{text:?}");
        let decoded = tok.decode(&want, false).unwrap();
        assert_eq!(decoded, case["decoded"].as_str().unwrap(), "{text:?}");
    }
    tok
}

#[test]
fn tiny_tokenizer_matches_hf() {
    check_against_hf_fixture("scaffold_tokenizer_tiny.json");
}

#[test]
fn smolvlm_256m_tokenizer_matches_hf_and_layout() {
    let tok = check_against_hf_fixture("scaffold_tokenizer_smolvlm-256m.json");
    assert_eq!(tok.get_vocab_size(false), 49152);
    assert_eq!(tok.get_vocab_size(true), 49280);
    for (id, token) in [
        (0, "<|endoftext|>"),
        (1, "<|im_start|>"),
        (2, "<|im_end|>"),
        (16, "<empty_output>"),
        (49152, "<global-img>"),
        (49153, "<row_1_col_1>"),
        (49188, "<row_6_col_6>"),
        (49189, "<fake_token_around_image>"),
        (49190, "<image>"),
        (49191, "<|reserved_special_token_0|>"),
        (49278, "<|reserved_special_token_87|>"),
        (49279, "<end_of_utterance>"),
    ] {
        assert_eq!(tok.token_to_id(token), Some(id), "{token}");
    }
    // The block the action codec reserves: ordinary learned merges, not special tokens.
    let added = tok.get_added_tokens_decoder();
    for id in 49152 - 256..49152 {
        assert!(!added.contains_key(&id), "{id} is an added token");
        let piece = tok.id_to_token(id).unwrap();
        assert!(
            piece.chars().count() >= 2,
            "{id} = {piece:?} is not a merge"
        );
    }
}
