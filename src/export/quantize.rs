//! llama.cpp's own quantizer (`llama_model_quantize`) run on our F32 file, so the per-tensor
//! type choices (Q4_K_M mixture, shape fallbacks) and the bytes are llama.cpp's by
//! construction.

use crate::{Error, Result};
use candle_core::quantized::GgmlDType;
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

/// ggml type names accepted by `--tensor-type` (llama-quantize's spelling, lower case), with
/// the type candle reads back from a GGUF.
const TYPES: &[(&str, sys::ggml_type, GgmlDType)] = &[
    ("f32", sys::GGML_TYPE_F32, GgmlDType::F32),
    ("f16", sys::GGML_TYPE_F16, GgmlDType::F16),
    ("bf16", sys::GGML_TYPE_BF16, GgmlDType::BF16),
    ("q4_0", sys::GGML_TYPE_Q4_0, GgmlDType::Q4_0),
    ("q4_1", sys::GGML_TYPE_Q4_1, GgmlDType::Q4_1),
    ("q5_0", sys::GGML_TYPE_Q5_0, GgmlDType::Q5_0),
    ("q5_1", sys::GGML_TYPE_Q5_1, GgmlDType::Q5_1),
    ("q8_0", sys::GGML_TYPE_Q8_0, GgmlDType::Q8_0),
    ("q2_k", sys::GGML_TYPE_Q2_K, GgmlDType::Q2K),
    ("q3_k", sys::GGML_TYPE_Q3_K, GgmlDType::Q3K),
    ("q4_k", sys::GGML_TYPE_Q4_K, GgmlDType::Q4K),
    ("q5_k", sys::GGML_TYPE_Q5_K, GgmlDType::Q5K),
    ("q6_k", sys::GGML_TYPE_Q6_K, GgmlDType::Q6K),
];

/// The `--tensor-type` name of a type read back from a GGUF, if it is one of [`TYPES`].
pub fn type_name(t: GgmlDType) -> Option<&'static str> {
    TYPES.iter().find(|e| e.2 == t).map(|e| e.0)
}

/// Storage bits per weight of a type (blocks include their scales).
pub fn bits_per_weight(t: GgmlDType) -> f64 {
    8.0 * t.type_size() as f64 / t.block_size() as f64
}

impl TensorOverride {
    /// The override for exactly the tensor `name` (an anchored, escaped pattern).
    pub fn exact(name: &str, type_name: &str) -> Result<Self> {
        format!("^{}$={type_name}", regex::escape(name)).parse()
    }

    /// `PATTERN=TYPE`, as `--tensor-type` and `--tensor-type-file` read it.
    pub fn spec(&self) -> String {
        format!("{}={}", self.pattern.as_str(), self.type_name)
    }

    pub fn dtype(&self) -> GgmlDType {
        TYPES
            .iter()
            .find(|e| e.1 == self.ggml_type)
            .map(|e| e.2)
            .expect("parsed from TYPES")
    }
}

/// A `--tensor-type-file`: one `PATTERN=TYPE` per line, in order (the first pattern that
/// matches a tensor wins); blank lines and `#` comments are skipped.
pub fn read_overrides(path: &Path) -> Result<Vec<TensorOverride>> {
    let text = crate::fsutil::read_text(path)?;
    text.lines()
        .enumerate()
        .map(|(i, l)| (i, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
        .map(|(i, l)| {
            l.parse().map_err(|e: Error| Error::Config {
                path: format!("{}:{}", path.display(), i + 1),
                msg: e.to_string(),
            })
        })
        .collect()
}

impl std::str::FromStr for TensorOverride {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let (pat, ty) = s
            .rsplit_once('=')
            .ok_or_else(|| Error::Invalid(format!("--tensor-type {s:?}: expected PATTERN=TYPE")))?;
        let lower = ty.to_ascii_lowercase();
        let ggml_type = TYPES
            .iter()
            .find(|e| e.0 == lower)
            .map(|e| e.1)
            .ok_or_else(|| {
                let known: Vec<_> = TYPES.iter().map(|e| e.0).collect();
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

/// An importance matrix as the quantizer takes it: per weight, the mean of x^2 per input
/// column (`calibrate::Imatrix::importance` makes one from a file).
#[derive(Debug, Clone)]
pub struct Importance {
    /// The `--imatrix` argument as typed: stock llama-quantize writes it into the file
    /// (`quantize.imatrix.file`), so the same string gives the same bytes.
    pub given_as: String,
    pub weights: Vec<(String, Vec<f32>)>,
    /// The first calibration dataset (`quantize.imatrix.dataset`).
    pub dataset: Option<String>,
    pub chunk_count: u32,
    /// What the export manifest records of it.
    pub record: crate::artifact::ImatrixRef,
}

/// A `llama_model_kv_override` (key and value cut to 127 bytes, as llama-quantize's strncpy).
fn kv_override(key: &str, value: KvValue) -> sys::llama_model_kv_override {
    fn fill(dst: &mut [std::ffi::c_char; 128], s: &str) {
        for (d, b) in dst.iter_mut().zip(s.bytes().take(127)) {
            *d = b as std::ffi::c_char;
        }
    }
    // SAFETY: plain data; all-zero is an empty key and value.
    let mut o: sys::llama_model_kv_override = unsafe { std::mem::zeroed() };
    fill(&mut o.key, key);
    match value {
        KvValue::Int(v) => {
            o.tag = sys::LLAMA_KV_OVERRIDE_TYPE_INT;
            o.__bindgen_anon_1.val_i64 = v;
        }
        KvValue::Str(v) => {
            o.tag = sys::LLAMA_KV_OVERRIDE_TYPE_STR;
            // SAFETY: writing the union's string member of a zeroed value.
            fill(unsafe { &mut o.__bindgen_anon_1.val_str }, v);
        }
    }
    o
}

enum KvValue<'a> {
    Int(i64),
    Str(&'a str),
}

/// The metadata llama-quantize adds for an imatrix (tools/quantize/quantize.cpp, in its order).
fn imatrix_overrides(im: &Importance) -> Vec<sys::llama_model_kv_override> {
    let mut kv = vec![kv_override(
        "quantize.imatrix.file",
        KvValue::Str(&im.given_as),
    )];
    if let Some(d) = &im.dataset {
        kv.push(kv_override("quantize.imatrix.dataset", KvValue::Str(d)));
    }
    kv.push(kv_override(
        "quantize.imatrix.entries_count",
        KvValue::Int(im.weights.len() as i64),
    ));
    if im.chunk_count > 0 {
        kv.push(kv_override(
            "quantize.imatrix.chunks_count",
            KvValue::Int(im.chunk_count as i64),
        ));
    }
    // The C side reads until an empty key.
    kv.push(kv_override("", KvValue::Int(0)));
    kv
}

fn cpath(p: &Path) -> Result<CString> {
    CString::new(p.as_os_str().as_encoded_bytes())
        .map_err(|_| Error::Invalid(format!("{}: path contains NUL", p.display())))
}

/// Quantizes GGUF `src` into `dst` (atomically) with llama.cpp ftype `ftype`, weighting the
/// rounding by `imatrix` when given.
pub fn quantize(
    src: &Path,
    dst: &Path,
    ftype: sys::llama_ftype,
    overrides: &[TensorOverride],
    imatrix: Option<&Importance>,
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
    let names: Vec<CString> = imatrix
        .iter()
        .flat_map(|im| &im.weights)
        .map(|(n, _)| CString::new(n.as_str()))
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| Error::Invalid("imatrix tensor name contains NUL".into()))?;
    let mut im_table: Vec<sys::llama_model_imatrix_data> = imatrix
        .iter()
        .flat_map(|im| &im.weights)
        .zip(&names)
        .map(|((_, v), n)| sys::llama_model_imatrix_data {
            name: n.as_ptr(),
            data: v.as_ptr(),
            size: v.len(),
        })
        .collect();
    // The C side reads until a NULL name.
    im_table.push(sys::llama_model_imatrix_data {
        name: std::ptr::null(),
        data: std::ptr::null(),
        size: 0,
    });
    let kv = imatrix.map(imatrix_overrides);
    // The quantizer's per-tensor log goes to tracing (visible with -v), not to stderr; its shape
    // fallbacks (one warning per tensor: hundreds on the 256M) go at debug level, leaving its
    // own summary line ("N of M tensor(s) required fallback quantization").
    // SAFETY: plain C calls; every pointer (paths, patterns, tables, names, importance values,
    // metadata overrides) outlives the call, and the
    // params struct comes from llama.cpp's own defaults.
    let rc = crate::llama_backend::with_llama_warnings_joined(is_fallback, || unsafe {
        let mut p = sys::llama_model_quantize_default_params();
        p.ftype = ftype;
        p.nthread = threads;
        if !overrides.is_empty() {
            p.tt_overrides = table.as_ptr();
        }
        if let Some(kv) = &kv {
            p.imatrix = im_table.as_ptr();
            p.kv_overrides = kv.as_ptr();
        }
        sys::llama_model_quantize(c_src.as_ptr(), c_tmp.as_ptr(), &p)
    });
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

/// llama.cpp's per-tensor shape-fallback warning ("... (required for type q4_K) -> falling back
/// to q5_0", llama-quant.cpp `tensor_type_fallback`).
fn is_fallback(line: &str) -> bool {
    line.contains("-> falling back to")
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

    #[test]
    fn exact_overrides_match_one_name_and_files_name_their_bad_line() {
        let o = TensorOverride::exact("blk.1.attn_q.weight", "q8_0").unwrap();
        assert_eq!(o.spec(), r"^blk\.1\.attn_q\.weight$=q8_0");
        assert!(o.pattern.is_match("blk.1.attn_q.weight"));
        for other in [
            "blk.11.attn_q.weight",
            "v.blk.1.attn_q.weight",
            "blkx1.attn_q.weight",
        ] {
            assert!(!o.pattern.is_match(other), "{other}");
        }
        assert_eq!(o.dtype(), GgmlDType::Q8_0);
        assert_eq!(type_name(GgmlDType::Q4K), Some("q4_k"));
        assert_eq!(bits_per_weight(GgmlDType::Q8_0), 8.5);
        assert_eq!(bits_per_weight(GgmlDType::Q4K), 4.5);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("overrides.txt");
        std::fs::write(&p, "# promoted\n\n^output\\.weight$=q8_0\n.*=q4_k\n").unwrap();
        let got: Vec<String> = read_overrides(&p)
            .unwrap()
            .iter()
            .map(|o| o.spec())
            .collect();
        assert_eq!(got, [r"^output\.weight$=q8_0", ".*=q4_k"]);
        std::fs::write(&p, "a=q8_0\nb=q9\n").unwrap();
        let e = read_overrides(&p).unwrap_err().to_string();
        assert!(e.contains("overrides.txt:2") && e.contains("q9"), "{e}");
    }
}
