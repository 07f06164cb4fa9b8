//! Running a policy: the llama.cpp engine, the one loader every command uses, and the latency
//! benchmark. See docs/runtime.md.

pub mod bench;
pub mod image_cache;
pub mod integrity;
pub mod llama;
pub mod text;

pub use image_cache::ImageEmbeddingCache;
pub use integrity::ReleaseGate;
pub use llama::{LayoutChunk, LlamaPolicy, RuntimeLora};

use crate::action::contract::CONTRACT_FILE;
use crate::action::ActionContract;
use crate::artifact::{export_name, Manifest, Quant};
use crate::model::lora::LoraAdapter;
use crate::model::policy::CandlePolicy;
use crate::model::LoadedModel;
use crate::policy::Policy;
use crate::{Error, Result};
use clap::ValueEnum;
use std::path::{Path, PathBuf};

/// How an engine runs. Everything but `n_ctx`, `max_new_tokens` and `device` applies to
/// llama.cpp only; `device` to candle only.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineOptions {
    /// Positions per frame: image + prompt + answer (the paper's 512).
    pub n_ctx: u32,
    /// Default: the codec's answer length; at most [`crate::policy::MAX_NEW_TOKENS_CAP`].
    pub max_new_tokens: Option<usize>,
    /// CPU threads for llama.cpp and mtmd; default: all cores.
    pub threads: Option<usize>,
    /// Text layers offloaded to the GPU (`-1`: all); ignored by CPU builds.
    pub n_gpu_layers: i32,
    /// Run the mmproj (vision encoder) on the GPU when there is one.
    pub mmproj_gpu: bool,
    /// Disable llama.cpp's CPU weight repacking (`use_extra_bufts = false`). Default: when the
    /// linked ggml has AMX kernels, whose repacked Q4_K path crashes (llama.cpp issue 20824).
    pub no_repack: Option<bool>,
    /// F32 KV cache and no flash attention: llama.cpp computes as candle does (for parity tests);
    /// the default F16 cache is what stock llama.cpp runs.
    pub f32_kv_cache: bool,
    /// With a 1x1 tile grid, encode the frame once and feed the embedding to both image chunks
    /// (tile and overview are the same pixels). Off only to prove the outputs identical.
    pub reuse_tile_embedding: bool,
    /// Image embeddings shared with other policies, keyed by the mmproj's bytes and the frame,
    /// so each frame is encoded once per distinct mmproj across them (the sensitivity sweep);
    /// `None`: encode every frame.
    pub image_embeddings: Option<ImageEmbeddingCache>,
    /// A LoRA adapter GGUF (`litevla export-adapter`) applied over the text weights.
    pub lora: Option<RuntimeLora>,
    /// Where the candle engine runs (a checkpoint policy: validate's reference, sim, infer).
    pub device: crate::model::DeviceChoice,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            n_ctx: 512,
            max_new_tokens: None,
            threads: None,
            n_gpu_layers: -1,
            mmproj_gpu: true,
            no_repack: None,
            f32_kv_cache: false,
            reuse_tile_embedding: true,
            image_embeddings: None,
            lora: None,
            device: crate::model::DeviceChoice::Auto,
        }
    }
}

impl EngineOptions {
    pub fn threads(&self) -> usize {
        self.threads.unwrap_or_else(|| {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        })
    }

    pub fn no_repack(&self) -> bool {
        self.no_repack.unwrap_or_else(llama::ggml_has_amx)
    }
}

/// What to run: a GGUF pair (llama.cpp) or a candle checkpoint (optionally with an adapter).
#[derive(Debug, Clone, Default)]
pub struct PolicySpec {
    /// A text `.gguf` file, or a checkpoint folder / Hub repo id.
    pub model: String,
    /// Default: the sibling `mmproj-<stem>.gguf`.
    pub mmproj: Option<PathBuf>,
    /// A PEFT adapter folder applied to a candle base checkpoint.
    pub adapter: Option<PathBuf>,
    /// The action contract the policy must use. Default: `action_contract.json` in the
    /// checkpoint or `contract.json` beside the adapter (candle), the GGUF's own metadata
    /// (llama.cpp). Given for a GGUF, the GGUF's contract must equal it.
    pub contract: Option<PathBuf>,
    pub engine: EngineOptions,
    /// The release record a GGUF pair must be covered by (none by default).
    pub release: ReleaseGate,
}

impl PolicySpec {
    pub fn is_gguf(&self) -> bool {
        Path::new(&self.model)
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("gguf"))
    }

    /// The mmproj the GGUF branch loads: `mmproj` if given; else what `litevla export` writes
    /// beside `NAME-<quant>.gguf`, `mmproj-NAME-<mmproj quant>.gguf` (by default f16 for every
    /// quantized text file): `mmproj-<file name>` when it exists, else the one the export
    /// manifest `NAME-<quant>.manifest.json` names, else the one such file.
    pub fn mmproj_path(&self) -> Result<PathBuf> {
        if let Some(p) = &self.mmproj {
            return Ok(p.clone());
        }
        let text = Path::new(&self.model);
        // Said first: a missing text file would otherwise read as a missing mmproj.
        if !text.is_file() {
            return Err(Error::ModelNotFound(format!(
                "{}: no such GGUF file",
                text.display()
            )));
        }
        let file = text.file_name().unwrap_or_default().to_string_lossy();
        let same = text.with_file_name(format!("mmproj-{file}"));
        if same.is_file() {
            return Ok(same);
        }
        // The pair export wrote together, wherever the files were copied to.
        if let Some(file) = Manifest::beside(text)
            .ok()
            .flatten()
            .and_then(|(_, m)| m.mmproj_file_name())
        {
            let paired = text.with_file_name(file);
            if paired.is_file() {
                return Ok(paired);
            }
        }
        let name = export_name(text);
        let found: Vec<PathBuf> = Quant::value_variants()
            .iter()
            .map(|q| text.with_file_name(format!("mmproj-{name}-{}.gguf", q.suffix())))
            .filter(|p| p.is_file())
            .collect();
        match found.as_slice() {
            [one] => Ok(one.clone()),
            [] => Err(Error::ModelNotFound(format!(
                "no mmproj beside {} ({} or mmproj-{name}-<quant>.gguf); pass --mmproj",
                text.display(),
                same.display()
            ))),
            many => Err(Error::Invalid(format!(
                "several mmproj files beside {}: {}; pass --mmproj",
                text.display(),
                many.iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))),
        }
    }
}

/// The one loader: a `.gguf` model opens the llama.cpp engine, anything else the candle
/// reference. Both check the action contract and the context budget before the first frame;
/// a GGUF pair's bytes are first checked against its export manifest and the release gate.
pub fn open_policy(spec: &PolicySpec) -> Result<Box<dyn Policy + Send>> {
    let expected = spec
        .contract
        .as_deref()
        .map(ActionContract::load)
        .transpose()?;
    if spec.engine.lora.is_some() && !spec.is_gguf() {
        return Err(Error::Usage {
            flag: "--lora".into(),
            msg: format!(
                "{} is not a GGUF: llama.cpp applies an adapter GGUF over a text GGUF; for a \
                 checkpoint, pass the PEFT folder as --adapter",
                spec.model
            ),
        });
    }
    if spec.is_gguf() {
        if let Some(a) = &spec.adapter {
            return Err(Error::Invalid(format!(
                "adapter {}: a GGUF is already merged; pass the candle base checkpoint as --model",
                a.display()
            )));
        }
        let (text, mmproj) = (Path::new(&spec.model), spec.mmproj_path()?);
        let lora = spec.engine.lora.as_ref().map(|l| l.path.as_path());
        integrity::check_pair(text, &mmproj, lora, &spec.release)?;
        let policy = LlamaPolicy::open(text, &mmproj, expected.as_ref(), &spec.engine)?;
        return Ok(Box::new(policy));
    }
    if spec.release.is_set() {
        return Err(Error::Invalid(format!(
            "{}: --release and --require-release check a GGUF pair, not a checkpoint",
            spec.model
        )));
    }
    let mut lm = LoadedModel::load(&spec.model, &spec.engine.device.open()?)?;
    if let Some(dir) = &spec.adapter {
        LoraAdapter::load(&mut lm.model, dir)?;
    }
    let contract = match expected {
        Some(c) => c,
        None => default_contract(&lm.files.dir, spec.adapter.as_deref(), &spec.model)?,
    };
    let policy = CandlePolicy::new(lm, &contract)?
        .with_limits(spec.engine.n_ctx as usize, spec.engine.max_new_tokens)?;
    Ok(Box::new(policy))
}

/// The checkpoint's and the adapter's contract files; when both exist they must agree.
fn default_contract(
    checkpoint: &Path,
    adapter: Option<&Path>,
    model: &str,
) -> Result<ActionContract> {
    let found: Vec<PathBuf> = [
        Some(checkpoint.join(CONTRACT_FILE)),
        adapter.and_then(crate::model::lora::find_contract),
    ]
    .into_iter()
    .flatten()
    .filter(|p| p.is_file())
    .collect();
    let mut loaded = found
        .iter()
        .map(|p| ActionContract::load(p).map(|c| (p, c)))
        .collect::<Result<Vec<_>>>()?;
    if let [(_, a), (p, b)] = loaded.as_slice() {
        a.ensure_same(b, &p.display().to_string())?;
    }
    loaded.pop().map(|(_, c)| c).ok_or_else(|| {
        Error::Contract(format!(
            "no action contract for {model}: pass --contract FILE, or put {CONTRACT_FILE} in the \
             checkpoint (or {} beside the adapter)",
            crate::model::lora::ADAPTER_CONTRACT_FILE
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exported_mmproj_is_found_beside_the_text_file() {
        let dir = tempfile::tempdir().unwrap();
        let touch = |n: &str| std::fs::write(dir.path().join(n), b"").unwrap();
        let spec = |n: &str| PolicySpec {
            model: dir.path().join(n).display().to_string(),
            ..PolicySpec::default()
        };
        touch("m-q4_k_m.gguf");
        assert!(spec("m-q4_k_m.gguf").mmproj_path().is_err());
        touch("mmproj-m-f16.gguf");
        let got = spec("m-q4_k_m.gguf").mmproj_path().unwrap();
        assert_eq!(got, dir.path().join("mmproj-m-f16.gguf"));
        touch("mmproj-m-f32.gguf");
        let err = spec("m-q4_k_m.gguf").mmproj_path().unwrap_err().to_string();
        assert!(err.contains("several"), "{err}");
        // The export manifest names the pair (a path from the machine that exported it).
        let text = dir.path().join("m-q4_k_m.gguf");
        let mut m = crate::artifact::manifest::tests::manifest(&text, &text);
        m.mmproj.digest.path = "/elsewhere/export/mmproj-m-f16.gguf".into();
        let json = serde_json::to_vec(&m).unwrap();
        std::fs::write(dir.path().join("m-q4_k_m.manifest.json"), json).unwrap();
        let got = spec("m-q4_k_m.gguf").mmproj_path().unwrap();
        assert_eq!(got, dir.path().join("mmproj-m-f16.gguf"));
        touch("mmproj-m-q4_k_m.gguf");
        let got = spec("m-q4_k_m.gguf").mmproj_path().unwrap();
        assert_eq!(
            got,
            dir.path().join("mmproj-m-q4_k_m.gguf"),
            "same name first"
        );
    }
}
