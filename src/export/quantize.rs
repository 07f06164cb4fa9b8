//! llama.cpp's own quantizer (`llama_model_quantize`) run on our F32 file, so the per-tensor
//! type choices (Q4_K_M mixture, shape fallbacks) and the bytes are llama.cpp's by
//! construction.

use crate::{Error, Result};
use llama_cpp_sys_2 as sys;
use std::ffi::CString;
use std::path::Path;

/// A `--tensor-type PATTERN=TYPE` override: tensors whose GGUF name matches the regex
/// (searched, as `std::regex_search` does) get `ggml_type`.
#[derive(Debug, Clone)]
pub struct TensorOverride {
    pub pattern: regex::Regex,
    pub type_name: String,
    ggml_type: sys::ggml_type,
}

/// ggml type names accepted by `--tensor-type` (llama-quantize's spelling, lower case).
const TYPES: &[(&str, sys::ggml_type)] = &[
    ("f32", sys::GGML_TYPE_F32),
    ("f16", sys::GGML_TYPE_F16),
    ("bf16", sys::GGML_TYPE_BF16),
    ("q4_0", sys::GGML_TYPE_Q4_0),
    ("q4_1", sys::GGML_TYPE_Q4_1),
    ("q5_0", sys::GGML_TYPE_Q5_0),
    ("q5_1", sys::GGML_TYPE_Q5_1),
    ("q8_0", sys::GGML_TYPE_Q8_0),
    ("q2_k", sys::GGML_TYPE_Q2_K),
    ("q3_k", sys::GGML_TYPE_Q3_K),
    ("q4_k", sys::GGML_TYPE_Q4_K),
    ("q5_k", sys::GGML_TYPE_Q5_K),
    ("q6_k", sys::GGML_TYPE_Q6_K),
];

impl std::str::FromStr for TensorOverride {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let (pat, ty) = s
            .rsplit_once('=')
            .ok_or_else(|| Error::Invalid(format!("--tensor-type {s:?}: expected PATTERN=TYPE")))?;
        let lower = ty.to_ascii_lowercase();
        let ggml_type = TYPES
            .iter()
            .find(|(n, _)| *n == lower)
            .map(|(_, t)| *t)
            .ok_or_else(|| {
                let known: Vec<_> = TYPES.iter().map(|(n, _)| *n).collect();
                Error::Invalid(format!(
                    "--tensor-type {s:?}: unknown type {ty:?} (known: {})",
                    known.join(", ")
                ))
            })?;
        let pattern = regex::Regex::new(pat)
            .map_err(|e| Error::Invalid(format!("--tensor-type {s:?}: bad pattern: {e}")))?;
        Ok(TensorOverride {
            pattern,
            type_name: lower,
            ggml_type,
        })
    }
}

fn cpath(p: &Path) -> Result<CString> {
    CString::new(p.as_os_str().as_encoded_bytes())
        .map_err(|_| Error::Invalid(format!("{}: path contains NUL", p.display())))
}

/// Quantizes GGUF `src` into `dst` (atomically) with llama.cpp ftype `ftype`.
pub fn quantize(
    src: &Path,
    dst: &Path,
    ftype: sys::llama_ftype,
    overrides: &[TensorOverride],
    threads: i32,
) -> Result<()> {
    let tmp = crate::fsutil::temp_sibling(dst);
    let (c_src, c_tmp) = (cpath(src)?, cpath(&tmp)?);
    let pats: Vec<CString> = overrides
        .iter()
        .map(|o| CString::new(o.pattern.as_str()))
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| Error::Invalid("--tensor-type pattern contains NUL".into()))?;
    let mut table: Vec<sys::llama_model_tensor_override> = overrides
        .iter()
        .zip(&pats)
        .map(|(o, p)| sys::llama_model_tensor_override {
            pattern: p.as_ptr(),
            type_: o.ggml_type,
        })
        .collect();
    // The C side reads until a NULL pattern.
    table.push(sys::llama_model_tensor_override {
        pattern: std::ptr::null(),
        type_: sys::GGML_TYPE_COUNT,
    });
    // The quantizer's per-tensor log goes to tracing (visible with -v), not to stderr.
    crate::runtime::llama::init_backend();
    // SAFETY: plain C calls; every pointer (paths, patterns, table) outlives the call, and the
    // params struct comes from llama.cpp's own defaults.
    let rc = unsafe {
        let mut p = sys::llama_model_quantize_default_params();
        p.ftype = ftype;
        p.nthread = threads;
        if !overrides.is_empty() {
            p.tt_overrides = table.as_ptr();
        }
        sys::llama_model_quantize(c_src.as_ptr(), c_tmp.as_ptr(), &p)
    };
    if rc != 0 {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::Invalid(format!(
            "llama_model_quantize {} -> {} failed (rc {rc}; llama.cpp's log above says why)",
            src.display(),
            dst.display()
        )));
    }
    crate::fsutil::persist(&tmp, dst)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_overrides_and_names_bad_ones() {
        let o: TensorOverride = r"ffn_down\.weight=Q8_0".parse().unwrap();
        assert_eq!(
            (o.pattern.as_str(), o.type_name.as_str()),
            (r"ffn_down\.weight", "q8_0")
        );
        let e = "attn_v=q9_k"
            .parse::<TensorOverride>()
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown type \"q9_k\""), "{e}");
        assert!("noequals".parse::<TensorOverride>().is_err());
        assert!("(=q8_0".parse::<TensorOverride>().is_err());
    }
}
