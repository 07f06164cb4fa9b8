//! A llama-architecture GGUF read back into HF tensors: candle's reader, every tensor
//! dequantized to F32 (any type candle decodes: F32, F16, BF16, Q4_0/1, Q5_0/1, Q8_0, K-quants),
//! q/k rows returned to HF's rotate-half order, and the header checked against the text config
//! the tensors are meant for.

use crate::export::names::{self, Part, Transform};
use crate::model::TextConfig;
use crate::{Error, Result};
use candle_core::quantized::gguf_file::{Content, Value};
use candle_core::quantized::GgmlDType;
use candle_core::Device;
use std::fs::File;
use std::path::{Path, PathBuf};

/// An open GGUF file: its header (metadata and tensor table) and the reader for tensor data.
pub struct GgufFile {
    path: PathBuf,
    file: File,
    pub content: Content,
}

/// One dequantized tensor: PyTorch-order shape (candle reverses GGUF's `ne`) and row-major data.
#[derive(Debug, Clone, PartialEq)]
pub struct F32Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl GgufFile {
    pub fn open(path: &Path) -> Result<Self> {
        let mut file = File::open(path).map_err(|e| Error::io(path, e))?;
        let content = Content::read(&mut file).map_err(|e| Error::Weights {
            path: path.display().to_string(),
            msg: format!("not a readable GGUF: {e}"),
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            content,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn key_err(&self, key: &str, msg: impl std::fmt::Display) -> Error {
        Error::Config {
            path: self.path.display().to_string(),
            msg: format!("key {key}: {msg}"),
        }
    }

    pub fn value(&self, key: &str) -> Result<&Value> {
        self.content
            .metadata
            .get(key)
            .ok_or_else(|| self.key_err(key, "missing"))
    }

    pub fn string(&self, key: &str) -> Result<&str> {
        self.value(key)?
            .to_string()
            .map(String::as_str)
            .map_err(|e| self.key_err(key, e))
    }

    pub fn u32(&self, key: &str) -> Result<u32> {
        self.value(key)?.to_u32().map_err(|e| self.key_err(key, e))
    }

    pub fn f32(&self, key: &str) -> Result<f32> {
        self.value(key)?.to_f32().map_err(|e| self.key_err(key, e))
    }

    pub fn array(&self, key: &str) -> Result<&Vec<Value>> {
        self.value(key)?.to_vec().map_err(|e| self.key_err(key, e))
    }

    pub fn has_tensor(&self, name: &str) -> bool {
        self.content.tensor_infos.contains_key(name)
    }

    pub fn tensor_type(&self, name: &str) -> Option<GgmlDType> {
        self.content.tensor_infos.get(name).map(|i| i.ggml_dtype)
    }

    /// Tensor `name` dequantized to F32, rows as stored in the file.
    pub fn dequantize(&mut self, name: &str) -> Result<F32Tensor> {
        let bad = |msg: String| Error::Tensor {
            path: self.path.display().to_string(),
            name: name.to_string(),
            msg,
        };
        let info = self
            .content
            .tensor_infos
            .get(name)
            .ok_or_else(|| bad("not in the file".into()))?;
        let len = self.file.metadata().map_err(|e| bad(e.to_string()))?.len();
        if let Some(why) = crate::export::unreadable_tensor(&self.content, info, len) {
            return Err(bad(why));
        }
        let q = self
            .content
            .tensor(&mut self.file, name, &Device::Cpu)
            .map_err(|e| bad(e.to_string()))?;
        let t = q
            .dequantize(&Device::Cpu)
            .and_then(|t| t.flatten_all())
            .map_err(|e| bad(format!("dequantizing {:?}: {e}", q.dtype())))?;
        Ok(F32Tensor {
            shape: q.shape().dims().to_vec(),
            data: t.to_vec1::<f32>().map_err(|e| bad(e.to_string()))?,
        })
    }

    /// Tensor `gguf_name` in HF's layout: dequantized, and for q/k projections (`transform`)
    /// with convert_hf_to_gguf.py's RoPE row permutation undone, using the file's head counts.
    pub fn hf_tensor(&mut self, gguf_name: &str, transform: Transform) -> Result<F32Tensor> {
        let heads = match transform {
            Transform::None => None,
            Transform::PermuteQ => Some(self.u32("llama.attention.head_count")?),
            Transform::PermuteK => Some(self.head_count_kv()?),
        };
        let mut t = self.dequantize(gguf_name)?;
        if let Some(heads) = heads {
            let cols = t.shape.last().copied().unwrap_or(1);
            let rows = t.data.len() / cols.max(1);
            if heads == 0 || rows % (2 * heads as usize) != 0 {
                return Err(Error::Tensor {
                    path: self.path.display().to_string(),
                    name: gguf_name.to_string(),
                    msg: format!("{rows} rows do not split into {heads} heads of pairs"),
                });
            }
            t.data = names::unpermute_rows(&t.data, heads as usize, cols);
        }
        Ok(t)
    }

    fn head_count_kv(&self) -> Result<u32> {
        match self.content.metadata.get("llama.attention.head_count_kv") {
            Some(_) => self.u32("llama.attention.head_count_kv"),
            // llama.cpp's default: no GQA.
            None => self.u32("llama.attention.head_count"),
        }
    }

    /// Refuse a file that is not a llama text model of `t`'s dimensions with a BPE block of
    /// `t.vocab_size - n_added` tokens, naming the first key that does not fit.
    pub fn check_llama(&self, t: &TextConfig, n_added: usize) -> Result<()> {
        let arch = self.string("general.architecture")?;
        if arch != "llama" {
            return Err(self.key_err(
                "general.architecture",
                format!("{arch:?}, expected \"llama\""),
            ));
        }
        let want_u32 = [
            ("llama.block_count", t.num_hidden_layers),
            ("llama.embedding_length", t.hidden_size),
            ("llama.feed_forward_length", t.intermediate_size),
            ("llama.attention.head_count", t.num_attention_heads),
        ];
        for (key, want) in want_u32 {
            let got = self.u32(key)? as usize;
            if got != want {
                return Err(self.key_err(key, format!("{got}, the preset needs {want}")));
            }
        }
        let kv = self.head_count_kv()? as usize;
        if kv != t.num_kv_heads() {
            return Err(self.key_err(
                "llama.attention.head_count_kv",
                format!("{kv}, the preset needs {}", t.num_kv_heads()),
            ));
        }
        let want_f32 = [
            ("llama.rope.freq_base", t.rope_theta),
            ("llama.attention.layer_norm_rms_epsilon", t.rms_norm_eps),
        ];
        for (key, want) in want_f32 {
            let got = self.f32(key)?;
            if (got as f64 - want).abs() > want.abs() * 1e-6 {
                return Err(self.key_err(key, format!("{got}, the preset needs {want}")));
            }
        }
        let tokens = self.array("tokenizer.ggml.tokens")?.len();
        let bpe = t.vocab_size - n_added;
        if tokens != bpe {
            return Err(self.key_err(
                "tokenizer.ggml.tokens",
                format!("{tokens} tokens, the preset's BPE block has {bpe}"),
            ));
        }
        if let Some(v) = self.content.metadata.get("llama.vocab_size") {
            let got = v
                .to_u32()
                .map_err(|e| self.key_err("llama.vocab_size", e))?;
            if got as usize != bpe {
                return Err(self.key_err("llama.vocab_size", format!("{got}, expected {bpe}")));
            }
        }
        Ok(())
    }

    /// Every text tensor of the HF checkpoint this file holds (the GGUF name table of the
    /// export, read backwards). `lm_head.weight` is absent when the file ties it. `each` is
    /// called before each tensor is read.
    pub fn text_tensors(
        &mut self,
        t: &TextConfig,
        mut each: impl FnMut(&str),
    ) -> Result<Vec<TextTensor>> {
        let mut out = Vec::new();
        for rule in names::RULES.iter().filter(|r| r.part == Part::Text) {
            let layers: Vec<String> = if rule.hf.contains("{N}") {
                (0..t.num_hidden_layers).map(|n| n.to_string()).collect()
            } else {
                vec![String::new()]
            };
            for n in layers {
                let gguf = rule.gguf.replace("{N}", &n);
                let Some(stored) = self.tensor_type(&gguf) else {
                    if rule.hf == "lm_head.weight" {
                        continue;
                    }
                    return Err(Error::Tensor {
                        path: self.path.display().to_string(),
                        name: gguf,
                        msg: "missing".into(),
                    });
                };
                each(&gguf);
                let tensor = self.hf_tensor(&gguf, rule.transform)?;
                out.push(TextTensor {
                    hf: rule.hf.replace("{N}", &n),
                    gguf,
                    stored,
                    tensor,
                });
            }
        }
        Ok(out)
    }
}

/// A text tensor read from a GGUF, in HF's layout.
pub struct TextTensor {
    pub hf: String,
    pub gguf: String,
    /// The type it was stored in.
    pub stored: GgmlDType,
    pub tensor: F32Tensor,
}
