//! `litevla export`: an HF-layout SmolVLM checkpoint -> the GGUF pair stock llama.cpp runs
//! (text model, arch `llama`; vision projector, arch `clip` / `idefics3`), laid out as
//! convert_hf_to_gguf.py lays it out, plus a manifest. Quantized files come from llama.cpp's
//! quantizer run on our F32 file.

pub mod adapter;
pub mod gguf;
pub mod metadata;
pub mod names;
pub mod quantize;

use crate::action::contract::{ActionContract, CONTRACT_FILE};
use crate::model::{hub, Idefics3Config};
use crate::{Error, Result};
use candle_core::quantized::gguf_file::{Content, TensorInfo};
use candle_core::quantized::GgmlDType;
use gguf::{StoreType, TensorHeader};
use indicatif::ProgressBar;
use llama_cpp_sys_2 as sys;
use names::{Part, Transform};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub use crate::artifact::{FileDigest, Manifest, OutputFile, Quant, TensorRow};
pub use quantize::{read_overrides, TensorOverride};

impl Quant {
    /// What our writer stores: F16 directly, everything else as F32 (the quantizer's input).
    fn store(self) -> StoreType {
        if self == Quant::F16 {
            StoreType::F16
        } else {
            StoreType::F32
        }
    }
    /// llama.cpp ftype, for the types made by its quantizer.
    fn llama_ftype(self) -> Option<sys::llama_ftype> {
        match self {
            Quant::Q8_0 => Some(sys::LLAMA_FTYPE_MOSTLY_Q8_0),
            Quant::Q4KM => Some(sys::LLAMA_FTYPE_MOSTLY_Q4_K_M),
            Quant::F32 | Quant::F16 => None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub model: PathBuf,
    pub out_dir: PathBuf,
    /// Base name of the files; default: the model folder's name.
    pub name: Option<String>,
    pub quant: Quant,
    /// Default: f32 for an f32 export, else f16 (what ggml-org publishes for SmolVLM).
    pub mmproj_quant: Option<Quant>,
    pub overrides: Vec<TensorOverride>,
    /// Default: `action_contract.json` beside the weights, when there is one.
    pub contract: Option<PathBuf>,
    pub threads: i32,
    /// An importance matrix for the quantizer runs (`--imatrix`).
    pub imatrix: Option<quantize::Importance>,
}

pub struct ExportReport {
    pub text: PathBuf,
    pub mmproj: PathBuf,
    pub manifest_path: PathBuf,
    pub manifest: Manifest,
}

/// One tensor to write: where it comes from, its header, what to do to it.
struct Planned {
    hf: String,
    header: TensorHeader,
    transform: Transform,
}

/// convert_hf_to_gguf.py's dtype rules for an f16 file (`prepare_tensors` and SmolVLM's
/// `tensor_force_quant`): vision embeddings, 1-D tensors, norms and non-`.weight` tensors F32.
fn store_for(part: Part, hf: &str, gguf: &str, ndims: usize, q: Quant) -> StoreType {
    let forced_f32 = (part == Part::Mmproj && hf.contains(".embeddings."))
        || ndims <= 1
        || gguf.ends_with("_norm.weight")
        || !gguf.ends_with(".weight");
    if forced_f32 {
        StoreType::F32
    } else {
        q.store()
    }
}

fn read_content(path: &Path) -> Result<Content> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_gguf(&mut f, &path.display().to_string())
}

/// A GGUF header (metadata and tensor table) through candle's reader; `origin` names the
/// file in errors.
pub fn read_gguf<R: std::io::Read + std::io::Seek>(r: &mut R, origin: &str) -> Result<Content> {
    let bad = |msg: String| Error::Weights {
        path: origin.to_string(),
        msg,
    };
    // candle 0.11.1 panics on some malformed headers (`general.alignment` = 0 divides by zero;
    // upstream fix pending, huggingface/candle PR 3876): a bad file is an error, not a crash.
    match crate::error::catch_panic(|| Content::read(r)) {
        Ok(read) => read.map_err(|e| bad(e.to_string())),
        Err(why) => Err(bad(format!(
            "malformed GGUF header (candle's reader: {why})"
        ))),
    }
}

/// Why candle must not read tensor `info` of `c` from a file of `len` bytes, if it must not:
/// no elements (candle 0.11.1 casts the empty buffer's dangling pointer to the element type,
/// undefined behaviour that debug builds abort on; found by fuzzing imatrix files), or data
/// running past the end of the file (candle would first allocate the size the header claims).
pub fn unreadable_tensor(c: &Content, info: &TensorInfo, len: u64) -> Option<String> {
    let dims = info.shape.dims();
    let elements = dims
        .iter()
        .try_fold(1u128, |a, &d| a.checked_mul(d as u128));
    let (block, size) = (
        info.ggml_dtype.block_size() as u128,
        info.ggml_dtype.type_size() as u128,
    );
    let end = elements
        .and_then(|n| (n / block).checked_mul(size))
        .map(|b| c.tensor_data_offset as u128 + info.offset as u128 + b);
    if elements == Some(0) {
        Some(format!("shape {dims:?} has no elements"))
    } else if end.is_none_or(|e| e > u128::from(len)) {
        Some(format!("shape {dims:?} runs past the end of the file"))
    } else {
        None
    }
}

/// The tensor table of a GGUF file, read back with candle's reader.
pub fn tensor_table(path: &Path) -> Result<Vec<TensorRow>> {
    Ok(tensor_rows(&read_content(path)?))
}

/// The tensor table of a GGUF header, sorted by name.
pub fn tensor_rows(c: &Content) -> Vec<TensorRow> {
    let mut rows: Vec<TensorRow> = c
        .tensor_infos
        .iter()
        .map(|(name, info)| TensorRow {
            name: name.clone(),
            ne: info.shape.dims().iter().rev().copied().collect(),
            ggml_type: format!("{:?}", info.ggml_dtype),
        })
        .collect();
    rows.sort_by(|a, b| a.name.cmp(&b.name));
    rows
}

/// Each tensor's stored type and number of dimensions, by name.
pub fn tensor_types(path: &Path) -> Result<BTreeMap<String, (GgmlDType, usize)>> {
    let c = read_content(path)?;
    Ok(c.tensor_infos
        .iter()
        .map(|(n, i)| (n.clone(), (i.ggml_dtype, i.shape.rank())))
        .collect())
}

/// Names llama.cpp's quantizer may change (`tensor_allows_quantization`, the parts that
/// apply to these two architectures).
pub(crate) fn quantizable(name: &str, ndims: usize) -> bool {
    ndims >= 2
        && name.ends_with("weight")
        && !name.ends_with("_norm.weight")
        && !name.contains("position_embd")
        && !name.contains("patch_embd")
}

pub fn export(opts: &ExportOptions, progress: &ProgressBar) -> Result<ExportReport> {
    let t0 = Instant::now();
    let files = hub::resolve(&opts.model.display().to_string())?;
    let cfg = Idefics3Config::from_file(&files.config)?;
    let dir = files.dir.clone();
    let name = match &opts.name {
        Some(n) => n.clone(),
        None => dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .ok_or_else(|| {
                Error::Invalid(format!("{}: no folder name; pass --name", dir.display()))
            })?,
    };
    let mmproj_quant = opts.mmproj_quant.unwrap_or(if opts.quant == Quant::F32 {
        Quant::F32
    } else {
        Quant::F16
    });
    let contract_path = opts.contract.clone().or_else(|| {
        let p = dir.join(CONTRACT_FILE);
        p.is_file().then_some(p)
    });
    let contract = contract_path
        .as_ref()
        .map(|p| ActionContract::load_for_tokenizer(p, &files.tokenizer))
        .transpose()?;

    let st = files.mmap_weights()?;
    let hf_names = hub::CheckpointFiles::tensor_shapes(&st);
    let weights_path = files.weights[0].display().to_string();
    let mut text_plan = Vec::new();
    let mut mm_plan = Vec::new();
    for (hf, shape) in &hf_names {
        if hf.ends_with(".rotary_emb.inv_freq") {
            continue;
        }
        let (rule, gguf_name) = names::map(hf).ok_or_else(|| Error::Tensor {
            path: weights_path.clone(),
            name: hf.clone(),
            msg: "no GGUF name for this tensor (not a SmolVLM/Idefics3 weight)".into(),
        })?;
        let q = if rule.part == Part::Text {
            opts.quant
        } else {
            mmproj_quant
        };
        let planned = Planned {
            hf: hf.clone(),
            header: TensorHeader {
                store: store_for(rule.part, hf, &gguf_name, shape.len(), q),
                name: gguf_name,
                shape: shape.clone(),
            },
            transform: rule.transform,
        };
        match rule.part {
            Part::Text => text_plan.push(planned),
            Part::Mmproj => mm_plan.push(planned),
        }
    }
    check_shapes(&cfg, &weights_path, &hf_names)?;
    let quantized = [opts.quant, mmproj_quant]
        .iter()
        .any(|q| q.llama_ftype().is_some());
    if opts.imatrix.is_some() && !quantized {
        return Err(Error::Usage {
            flag: "--imatrix".into(),
            msg: format!(
                "an importance matrix weights quantization; a {} / mmproj {} export is not quantized",
                opts.quant.suffix(),
                mmproj_quant.suffix()
            ),
        });
    }

    // Every override must hit a tensor that a quantizer run will see.
    let quantized_names: Vec<&str> = [(opts.quant, &text_plan), (mmproj_quant, &mm_plan)]
        .iter()
        .filter(|(q, _)| q.llama_ftype().is_some())
        .flat_map(|(_, plan)| plan.iter())
        .filter(|p| quantizable(&p.header.name, p.header.shape.len()))
        .map(|p| p.header.name.as_str())
        .collect();
    for o in &opts.overrides {
        if !quantized_names.iter().any(|n| o.pattern.is_match(n)) {
            return Err(Error::Invalid(format!(
                "--tensor-type {}={}: the pattern matches no quantizable tensor of a q8_0/q4_k_m file",
                o.pattern.as_str(),
                o.type_name
            )));
        }
    }

    std::fs::create_dir_all(&opts.out_dir).map_err(|e| Error::io(&opts.out_dir, e))?;
    let text_path = opts
        .out_dir
        .join(format!("{name}-{}.gguf", opts.quant.suffix()));
    let mm_path = opts
        .out_dir
        .join(format!("mmproj-{name}-{}.gguf", mmproj_quant.suffix()));
    progress.set_length((text_plan.len() + mm_plan.len()) as u64);

    let mut text_meta = metadata::text(&cfg, &dir, &name, file_type(opts.quant))?;
    if let Some(c) = &contract {
        text_meta.extend(metadata::contract(c));
    }
    let mm_meta = metadata::mmproj(&cfg, &dir, &name, file_type(mmproj_quant))?;
    let t = &cfg.text_config;
    let load = |p: &Planned| -> Result<Vec<u8>> {
        let wrap = |e: candle_core::Error| Error::Tensor {
            path: weights_path.clone(),
            name: p.hf.clone(),
            msg: e.to_string(),
        };
        let v = st
            .load(&p.hf, &candle_core::Device::Cpu)
            .and_then(|x| x.to_dtype(candle_core::DType::F32))
            .and_then(|x| x.flatten_all())
            .and_then(|x| x.to_vec1::<f32>())
            .map_err(wrap)?;
        let cols = p.header.shape.last().copied().unwrap_or(1);
        let v = match p.transform {
            Transform::None => v,
            Transform::PermuteQ => names::permute_rows(&v, t.num_attention_heads, cols),
            Transform::PermuteK => names::permute_rows(&v, t.num_kv_heads(), cols),
        };
        progress.inc(1);
        Ok(p.header.store.encode(&v))
    };
    // All three files are written under temporary names and renamed into place only once
    // complete (the manifest hashing the finished files), so a killed export never leaves a
    // partial file under a final name.
    let manifest_path = crate::artifact::manifest_path(&text_path);
    let mut staged = crate::fsutil::StagedFiles::default();
    let (text_tmp, mm_tmp, manifest_tmp) = (
        staged.stage(&text_path),
        staged.stage(&mm_path),
        staged.stage(&manifest_path),
    );
    // One imatrix serves both runs: the quantizer looks each tensor up by name, and
    // `litevla calibrate` collects the mmproj's `v.*` / `mm.*` weights beside the text ones.
    for (path, meta, plan, q) in [
        (&text_tmp, &text_meta, &text_plan, opts.quant),
        (&mm_tmp, &mm_meta, &mm_plan, mmproj_quant),
    ] {
        let headers: Vec<TensorHeader> = plan.iter().map(|p| p.header.clone()).collect();
        match q.llama_ftype() {
            None => gguf::write_file(path, meta, &headers, |i| load(&plan[i]))?,
            Some(ftype) => {
                let f32_path = path.with_extension("f32.gguf");
                let r = gguf::write_file(&f32_path, meta, &headers, |i| load(&plan[i])).and_then(
                    |()| {
                        quantize::quantize(
                            &f32_path,
                            path,
                            ftype,
                            &opts.overrides,
                            opts.imatrix.as_ref(),
                            opts.threads,
                        )
                    },
                );
                let _ = std::fs::remove_file(&f32_path);
                r?;
            }
        }
    }

    let mut inputs = vec![FileDigest::of(&files.config)?];
    for w in &files.weights {
        inputs.push(FileDigest::of(w)?);
    }
    for f in [
        "tokenizer.json",
        "tokenizer_config.json",
        "preprocessor_config.json",
    ] {
        inputs.push(FileDigest::of(&dir.join(f))?);
    }
    if let Some(p) = &contract_path {
        inputs.push(FileDigest::of(p)?);
    }
    let output = |tmp: &Path, path: &Path, quant: Quant| -> Result<OutputFile> {
        Ok(OutputFile {
            digest: FileDigest {
                path: path.display().to_string(),
                ..FileDigest::of(tmp)?
            },
            quant,
            tensors: tensor_table(tmp)?,
        })
    };
    let manifest = Manifest {
        tool: format!("litevla {}", env!("CARGO_PKG_VERSION")),
        llama_cpp: "llama-cpp-sys-2 0.1.161 (vendored llama.cpp, ggml 0.26.0)".into(),
        source: files.source.clone(),
        inputs,
        text: output(&text_tmp, &text_path, opts.quant)?,
        mmproj: output(&mm_tmp, &mm_path, mmproj_quant)?,
        overrides: opts.overrides.iter().map(TensorOverride::spec).collect(),
        contract: contract.map(|c| c.to_json()),
        seconds: t0.elapsed().as_secs_f64(),
        imatrix: opts.imatrix.as_ref().map(|im| im.record.clone()),
    };
    let json = serde_json::to_string_pretty(&manifest)
        .map_err(|e| Error::Invalid(format!("manifest: {e}")))?;
    crate::fsutil::write_atomic(&manifest_tmp, json.as_bytes())?;
    staged.commit()?;
    Ok(ExportReport {
        text: text_path,
        mmproj: mm_path,
        manifest_path,
        manifest,
    })
}

/// `general.file_type` our writer puts in a file; the quantizer overwrites it.
fn file_type(q: Quant) -> u32 {
    match q {
        Quant::F16 => 1,
        _ => 0,
    }
}

/// The checks llama.cpp would otherwise fail on at load time, with the tensor named.
fn check_shapes(cfg: &Idefics3Config, path: &str, tensors: &[(String, Vec<usize>)]) -> Result<()> {
    let t = &cfg.text_config;
    let v = &cfg.vision_config;
    let expect = [
        (
            "model.connector.modality_projection.proj.weight",
            vec![t.hidden_size, v.hidden_size * cfg.scale_factor * cfg.scale_factor],
            "text hidden_size x vision hidden_size * scale_factor^2 (text/vision hidden size mismatch?)",
        ),
        (
            "model.text_model.embed_tokens.weight",
            vec![t.vocab_size, t.hidden_size],
            "vocab_size x text hidden_size",
        ),
        (
            "model.vision_model.embeddings.patch_embedding.weight",
            vec![v.hidden_size, v.num_channels, v.patch_size, v.patch_size],
            "vision hidden_size x channels x patch x patch",
        ),
    ];
    for (name, want, what) in expect {
        let got = tensors.iter().find(|(n, _)| n == name).map(|(_, s)| s);
        match got {
            Some(s) if *s == want => {}
            Some(s) => {
                return Err(Error::Tensor {
                    path: path.into(),
                    name: name.into(),
                    msg: format!("shape {s:?}, config says {want:?} ({what})"),
                })
            }
            None => {
                return Err(Error::Tensor {
                    path: path.into(),
                    name: name.into(),
                    msg: "missing".into(),
                })
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_dtype_rules_follow_convert() {
        let q = Quant::F16;
        let m = Part::Mmproj;
        assert_eq!(
            store_for(
                m,
                "model.vision_model.embeddings.patch_embedding.weight",
                "v.patch_embd.weight",
                4,
                q
            ),
            StoreType::F32
        );
        assert_eq!(
            store_for(m, "x.bias", "v.blk.0.attn_q.bias", 1, q),
            StoreType::F32
        );
        assert_eq!(
            store_for(m, "x", "mm.model.fc.weight", 2, q),
            StoreType::F16
        );
        assert_eq!(
            store_for(Part::Text, "x", "blk.0.attn_norm.weight", 1, q),
            StoreType::F32
        );
        assert_eq!(
            store_for(Part::Text, "x", "token_embd.weight", 2, q),
            StoreType::F16
        );
        assert_eq!(
            store_for(Part::Text, "x", "token_embd.weight", 2, Quant::Q4KM),
            StoreType::F32
        );
    }

    /// Found by the gguf_metadata fuzz target: `general.alignment` = 0 made candle divide by
    /// zero. 57 bytes: GGUF v3, no tensors, that one key.
    #[test]
    fn zero_alignment_is_an_error_naming_the_file() {
        let mut b = b"GGUF".to_vec();
        b.extend(3u32.to_le_bytes());
        b.extend(0u64.to_le_bytes());
        b.extend(1u64.to_le_bytes());
        b.extend(17u64.to_le_bytes());
        b.extend(b"general.alignment");
        b.extend(4u32.to_le_bytes()); // GGUF_TYPE_UINT32
        b.extend(0u32.to_le_bytes());
        assert_eq!(b.len(), 57);
        let e = read_gguf(&mut std::io::Cursor::new(b), "bad.gguf").unwrap_err();
        assert!(e.to_string().contains("bad.gguf"), "{e}");
    }

    /// The committed fuzz seeds stay readable: manifests load, and candle reads the GGUF
    /// files gguf-py wrote (`fuzz/seeds/make_gguf_seeds.py`), the text one with its contract.
    #[test]
    fn fuzz_seeds_load() {
        let seeds = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds");
        for name in ["with_contract.json", "no_contract.json"] {
            let path = seeds.join("export_manifest").join(name);
            let m = Manifest::from_json_slice(&std::fs::read(&path).unwrap(), name).unwrap();
            assert_eq!(m.contract.is_some(), name == "with_contract.json");
        }
        let c = read_content(&seeds.join("gguf_metadata/text.gguf")).unwrap();
        assert_eq!(tensor_rows(&c).len(), 3);
        let json = c.metadata[crate::artifact::CONTRACT_KEY]
            .to_string()
            .unwrap();
        ActionContract::from_json(json, "text.gguf").unwrap();
        read_content(&seeds.join("gguf_metadata/mmproj.gguf")).unwrap();
    }
}
