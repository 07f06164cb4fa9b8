//! Random-init checkpoints in HF layout (`litevla scaffold`), since real weights cannot be
//! downloaded here. A scaffold is what `Idefics3ForConditionalGeneration.from_pretrained` and
//! `AutoProcessor.from_pretrained` load: `config.json`, `model.safetensors`, the tokenizer files,
//! the processor files and `generation_config.json`.
//!
//! Initialization differs from HF's on purpose: weights are N(0, initializer_range) as in HF, but
//! biases are N(0, 0.02) and norm weights 1 + N(0, 0.1) instead of zeros and ones, so that parity
//! tests against transformers exercise every parameter (a zero bias hides a missing bias add).
//! Values come from ChaCha8 streams keyed by (seed, tensor name): same seed, same bytes, on any
//! thread count.

mod hf_files;
mod presets;
pub mod tokenizer;
mod weights;

pub use hf_files::{hf_config_json, preprocessor_config_json};
pub use presets::{
    parameter_count, preset, tensor_inventory, Init, InitScheme, Preset, PretrainedText,
    ScaffoldSpec, TensorSpec, WeightDtype, TINY_BPE_VOCAB,
};

use crate::{Error, Result};
use hf_files::{generation_config_json, processor_config_json, write_json, write_text};
use indicatif::ProgressBar;
use std::path::Path;
use weights::write_weights;

/// Write a random-init checkpoint of `preset` (HF's init) into `out_dir`; see
/// [`write_scaffold_with`].
pub fn write_scaffold(
    preset: Preset,
    out_dir: &Path,
    seed: u64,
    dtype: WeightDtype,
    progress: &ProgressBar,
    force: bool,
) -> Result<()> {
    write_scaffold_with(
        preset,
        out_dir,
        seed,
        dtype,
        InitScheme::Hf,
        progress,
        force,
    )
}

/// Write a random-init checkpoint of `preset` into `out_dir`, atomically: everything goes to a
/// staging directory beside it that is renamed into place at the end. An existing non-empty
/// `out_dir` is refused unless `force`, in which case it is replaced as a whole.
pub fn write_scaffold_with(
    preset: Preset,
    out_dir: &Path,
    seed: u64,
    dtype: WeightDtype,
    init: InitScheme,
    progress: &ProgressBar,
    force: bool,
) -> Result<()> {
    let spec = ScaffoldSpec {
        preset,
        seed,
        dtype,
        init,
        text: None,
        progress,
    };
    write_scaffold_spec(&spec, out_dir, force)
}

/// Write the checkpoint `spec` describes into `out_dir`, atomically (see
/// [`write_scaffold_with`]).
pub fn write_scaffold_spec(spec: &ScaffoldSpec<'_>, out_dir: &Path, force: bool) -> Result<()> {
    let progress = spec.progress;
    let staging = crate::fsutil::StagedDir::begin(out_dir, force, "scaffold")?;
    let dir = staging.path();

    let mut cfg = spec.preset.config();
    cfg.torch_dtype = Some(spec.dtype.torch_name().into());

    let trained;
    let tok = match spec.text {
        Some(t) => &t.tokenizer,
        None => {
            progress.set_message("training tokenizer");
            let bpe_vocab = cfg.text_config.vocab_size - tokenizer::N_ADDED;
            trained = tokenizer::build_tokenizer(bpe_vocab)?;
            &trained
        }
    };
    write_text(dir, "tokenizer.json", &tokenizer::tokenizer_json(tok)?)?;
    write_json(
        dir,
        "tokenizer_config.json",
        &tokenizer::tokenizer_config(tok, cfg.text_config.max_position_embeddings),
    )?;
    write_json(
        dir,
        "special_tokens_map.json",
        &tokenizer::special_tokens_map(),
    )?;
    // The real chat_template.json ends without a newline.
    write_text(
        dir,
        "chat_template.json",
        &serde_json::to_string_pretty(&tokenizer::chat_template_json())
            .map_err(|e| Error::Invalid(e.to_string()))?,
    )?;
    write_json(dir, "config.json", &hf_config_json(&cfg)?)?;
    write_json(
        dir,
        "preprocessor_config.json",
        &preprocessor_config_json(&cfg),
    )?;
    write_json(dir, "processor_config.json", &processor_config_json(&cfg))?;
    write_json(
        dir,
        "generation_config.json",
        &generation_config_json(&cfg, spec.text.is_some()),
    )?;
    let weights = dir.join("model.safetensors");
    write_weights(&cfg, &weights, spec)?;
    // The safetensors writer goes through a 0600 temp file; give it the mode the other files got.
    let mode = std::fs::metadata(dir.join("config.json"))
        .map_err(|e| Error::io(dir, e))?
        .permissions();
    std::fs::set_permissions(&weights, mode).map_err(|e| Error::io(&weights, e))?;

    progress.set_message("moving into place");
    staging.commit()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::config::Idefics3Config;

    #[test]
    fn presets_round_trip_through_config_json() {
        for p in Preset::ALL {
            let cfg = p.config();
            let text = serde_json::to_string(&hf_config_json(&cfg).unwrap()).unwrap();
            let back = Idefics3Config::from_json_str(&text, p.name()).unwrap();
            assert_eq!(back, cfg, "{}", p.name());
            assert_eq!(preset(p.name()).unwrap(), cfg);
        }
        assert!(preset("smolvlm-2b")
            .unwrap_err()
            .to_string()
            .contains("smolvlm-2b"));
    }

    #[test]
    fn tiny_dims_fit_k_quant_blocks() {
        let cfg = Preset::Tiny.config();
        for spec in tensor_inventory(&cfg) {
            if spec.shape.len() >= 2 {
                let row: usize = spec.shape[1..].iter().product();
                assert_eq!(row % 256, 0, "{} row length {row}", spec.name);
            }
        }
        assert_eq!(cfg.image_seq_len(), 16);
        assert_eq!(cfg.text_config.head_dim(), 64);
        assert_eq!(cfg.image_token_id, 2048 + 38);
    }

    #[test]
    fn fan_in_init_scales_weights_by_fan_in_and_keeps_biases_and_norms() {
        let cfg = Preset::Tiny.config();
        let inv = tensor_inventory(&cfg);
        let get = |suffix: &str| inv.iter().find(|s| s.name.ends_with(suffix)).unwrap();
        let fan = InitScheme::FanIn;
        let cases = [
            (
                "text_model.layers.0.mlp.down_proj.weight",
                1.0 / 512f32.sqrt(),
            ),
            (
                "vision_model.embeddings.patch_embedding.weight",
                1.0 / 768f32.sqrt(),
            ),
            (
                "connector.modality_projection.proj.weight",
                1.0 / 4096f32.sqrt(),
            ),
            ("lm_head.weight", 1.0 / 256f32.sqrt()),
            ("embed_tokens.weight", 1.0),
            ("position_embedding.weight", 0.5),
        ];
        for (name, std) in cases {
            assert_eq!(fan.init(get(name)), Init::Normal(std), "{name}");
            assert_eq!(InitScheme::Hf.init(get(name)), get(name).init, "{name}");
        }
        for name in [
            "post_layernorm.weight",
            "post_layernorm.bias",
            "norm.weight",
        ] {
            assert_eq!(fan.init(get(name)), get(name).init, "{name}");
        }
    }

    /// Two metadata keys (`--init fan-in`): the same scaffold twice gives the same bytes, with
    /// the metadata in sorted order (safetensors alone writes HashMap order).
    #[test]
    fn fan_in_scaffold_is_byte_deterministic() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str| {
            let out = dir.path().join(name);
            let bar = ProgressBar::hidden();
            write_scaffold_with(
                Preset::Tiny,
                &out,
                0,
                WeightDtype::F32,
                InitScheme::FanIn,
                &bar,
                false,
            )
            .unwrap();
            std::fs::read(out.join("model.safetensors")).unwrap()
        };
        let runs: Vec<Vec<u8>> = (0..4).map(|i| write(&format!("s{i}"))).collect();
        assert!(runs.iter().all(|r| r == &runs[0]));
        let n = u64::from_le_bytes(runs[0][..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&runs[0][8..8 + n]).unwrap();
        assert!(
            header.starts_with(r#"{"__metadata__":{"format":"pt","litevla.init":"fan-in"},"#),
            "{}",
            &header[..80]
        );
        // Readers still find every tensor where the header says.
        let st = safetensors::SafeTensors::deserialize(&runs[0]).unwrap();
        assert_eq!(st.len(), tensor_inventory(&Preset::Tiny.config()).len());
    }

    #[test]
    fn non_empty_output_is_refused_without_force() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ckpt");
        std::fs::create_dir(&out).unwrap();
        std::fs::write(out.join("keep.txt"), "x").unwrap();
        let e = write_scaffold(
            Preset::Tiny,
            &out,
            0,
            WeightDtype::F32,
            &ProgressBar::hidden(),
            false,
        )
        .unwrap_err();
        assert!(matches!(e, Error::NotEmpty(_)), "{e}");
        assert!(out.join("keep.txt").exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
