//! llama.cpp's importance-matrix file: the GGUF llama-imatrix writes (`general.type = imatrix`,
//! `imatrix.datasets`, `imatrix.chunk_count`, `imatrix.chunk_size`; per weight `NAME.in_sum2`,
//! ne [n_in, n_mat], and `NAME.counts`, ne [1, n_mat]; tools/imatrix/imatrix.cpp
//! `save_imatrix`), read as common/imatrix-loader.cpp reads it, and its legacy `.dat` form.
//! What the quantizer is handed is stock llama-quantize's `load_imatrix`: in_sum2 / count.

use super::collector::Stat;
use crate::artifact::{FileDigest, ImatrixRef};
use crate::export::gguf::{write, StoreType, TensorHeader};
use crate::export::quantize::Importance;
use crate::{Error, Result};
use candle_core::quantized::gguf_file::Value;
use std::collections::BTreeMap;
use std::io::{Read, Seek};
use std::path::Path;

/// litevla's own metadata keys (calibration provenance) start with this; stock tools skip
/// keys they do not know.
pub const PROVENANCE_PREFIX: &str = "litevla.calibration.";

/// One weight's sums and counts, per matrix (one for a dense weight).
#[derive(Debug, Clone, PartialEq)]
pub struct Entry {
    pub sums: Vec<f32>,
    pub counts: Vec<f32>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Imatrix {
    pub entries: BTreeMap<String, Entry>,
    pub datasets: Vec<String>,
    pub chunk_count: u32,
    pub chunk_size: u32,
    /// `litevla.calibration.*` keys (without the prefix), as strings.
    pub provenance: BTreeMap<String, String>,
    /// Read from a legacy `.dat` file: its sums are means times the call count.
    pub legacy: bool,
}

impl Imatrix {
    /// From collected statistics: `chunk_size` positions per chunk (llama-imatrix: n_ctx).
    pub fn from_stats(
        stats: BTreeMap<String, Stat>,
        datasets: Vec<String>,
        chunk_count: u32,
        chunk_size: u32,
        provenance: BTreeMap<String, String>,
    ) -> Self {
        let entries = stats
            .into_iter()
            .map(|(name, s)| {
                let e = Entry {
                    sums: s.sums.iter().map(|&v| v as f32).collect(),
                    counts: vec![s.rows as f32],
                };
                (name, e)
            })
            .collect();
        Self {
            entries,
            datasets,
            chunk_count,
            chunk_size,
            provenance,
            legacy: false,
        }
    }

    /// Writes the GGUF form (atomically).
    pub fn write(&self, path: &Path) -> Result<()> {
        let bytes = self.to_gguf(&path.display().to_string())?;
        crate::fsutil::write_atomic(path, &bytes)
    }

    /// The GGUF form's bytes (imatrix files are small), tensors in name order as llama-imatrix
    /// writes them; `origin` names the file in errors.
    pub fn to_gguf(&self, origin: &str) -> Result<Vec<u8>> {
        let mut meta = vec![
            ("general.type".to_string(), Value::String("imatrix".into())),
            (
                "imatrix.datasets".to_string(),
                Value::Array(
                    self.datasets
                        .iter()
                        .map(|d| Value::String(d.clone()))
                        .collect(),
                ),
            ),
            (
                "imatrix.chunk_count".to_string(),
                Value::U32(self.chunk_count),
            ),
            (
                "imatrix.chunk_size".to_string(),
                Value::U32(self.chunk_size),
            ),
        ];
        for (k, v) in &self.provenance {
            meta.push((format!("{PROVENANCE_PREFIX}{k}"), Value::String(v.clone())));
        }
        let mut headers = Vec::new();
        let mut data: Vec<&[f32]> = Vec::new();
        for (name, e) in &self.entries {
            let n_mat = e.counts.len();
            headers.push(TensorHeader {
                name: format!("{name}.in_sum2"),
                shape: vec![n_mat, e.sums.len() / n_mat],
                store: StoreType::F32,
            });
            headers.push(TensorHeader {
                name: format!("{name}.counts"),
                shape: vec![n_mat, 1],
                store: StoreType::F32,
            });
            data.push(&e.sums);
            data.push(&e.counts);
        }
        let mut out = std::io::Cursor::new(Vec::new());
        write(&mut out, Path::new(origin), &meta, &headers, |i| {
            Ok(StoreType::F32.encode(data[i]))
        })?;
        Ok(out.into_inner())
    }

    /// Reads either form (GGUF when the file starts with its magic, else legacy `.dat`); every
    /// error names the file, and the tensor where there is one.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// [`Self::read`] on bytes in memory (imatrix files are small); `origin` names them.
    pub fn from_bytes(bytes: &[u8], origin: &str) -> Result<Self> {
        if bytes.starts_with(b"GGUF") {
            read_gguf(&mut std::io::Cursor::new(bytes), bytes.len() as u64, origin)
        } else {
            read_legacy(bytes, origin)
        }
    }

    /// What llama-quantize hands `llama_model_quantize` for each weight: the mean of x^2 per
    /// column (in_sum2 / count, in f32 as stock divides), 1 where a matrix saw no rows.
    pub fn quantizer_weights(&self) -> Vec<(String, Vec<f32>)> {
        self.entries
            .iter()
            .map(|(name, e)| {
                let n_in = e.sums.len() / e.counts.len().max(1);
                let mut out = Vec::with_capacity(e.sums.len());
                for (m, &c) in e.counts.iter().enumerate() {
                    let sums = &e.sums[m * n_in..(m + 1) * n_in];
                    // GGUF counts are rounded to an integer count (imatrix-loader `lround`);
                    // a legacy count is the call count, its sums already means times it.
                    let c = c.round();
                    if c > 0.0 {
                        out.extend(sums.iter().map(|s| s / c));
                    } else if self.legacy {
                        out.extend_from_slice(sums);
                    } else {
                        out.extend(std::iter::repeat_n(1.0, n_in));
                    }
                }
                (name.clone(), out)
            })
            .collect()
    }

    /// The quantizer's input with what the export manifest records of the file, which was read
    /// from `path` (named in the GGUF as given: stock llama-quantize writes the argument).
    pub fn importance(&self, path: &Path, given_as: &str) -> Result<Importance> {
        Ok(Importance {
            given_as: given_as.to_string(),
            weights: self.quantizer_weights(),
            dataset: self.datasets.first().cloned(),
            chunk_count: self.chunk_count,
            record: ImatrixRef {
                file: FileDigest::of(path)?,
                entries: self.entries.len(),
                datasets: self.datasets.clone(),
                chunk_count: self.chunk_count,
                chunk_size: self.chunk_size,
                calibration: self.provenance.clone(),
            },
        })
    }
}

fn read_gguf<R: Read + Seek>(r: &mut R, len: u64, origin: &str) -> Result<Imatrix> {
    let origin = origin.to_string();
    let c = crate::export::read_gguf(r, &origin)?;
    let bad = |msg: String| Error::Weights {
        path: origin.clone(),
        msg,
    };
    let key = |k: &str| c.metadata.get(k);
    let (Some(ds), Some(cc), Some(cs)) = (
        key("imatrix.datasets"),
        key("imatrix.chunk_count"),
        key("imatrix.chunk_size"),
    ) else {
        return Err(bad(
            "not an importance matrix: imatrix.datasets, imatrix.chunk_count and \
             imatrix.chunk_size are required (llama-quantize refuses a file without them)"
                .into(),
        ));
    };
    let datasets = ds
        .to_vec()
        .and_then(|v| v.iter().map(|d| d.to_string().cloned()).collect())
        .map_err(|e| bad(format!("imatrix.datasets: {e}")))?;
    let chunk_count = cc
        .to_u32()
        .map_err(|e| bad(format!("imatrix.chunk_count: {e}")))?;
    let chunk_size = cs
        .to_u32()
        .map_err(|e| bad(format!("imatrix.chunk_size: {e}")))?;
    let provenance = c
        .metadata
        .iter()
        .filter_map(|(k, v)| {
            let k = k.strip_prefix(PROVENANCE_PREFIX)?;
            Some((k.to_string(), v.to_string().ok()?.clone()))
        })
        .collect();
    // Per weight: its sums and its counts, as they turn up.
    type Halves = (Option<Vec<f32>>, Option<Vec<f32>>);
    let mut halves: BTreeMap<String, Halves> = BTreeMap::new();
    for name in c.tensor_infos.keys() {
        let (base, is_sums) = match (name.strip_suffix(".in_sum2"), name.strip_suffix(".counts")) {
            (Some(b), _) => (b, true),
            (_, Some(b)) => (b, false),
            _ => continue,
        };
        let tensor_err = |msg: String| Error::Tensor {
            path: origin.clone(),
            name: name.clone(),
            msg,
        };
        let info = &c.tensor_infos[name];
        if info.ggml_dtype != candle_core::quantized::GgmlDType::F32 {
            return Err(tensor_err(format!(
                "{:?}; sums and counts must be F32",
                info.ggml_dtype
            )));
        }
        if let Some(why) = crate::export::unreadable_tensor(&c, info, len) {
            return Err(tensor_err(why));
        }
        let values = c
            .tensor(r, name, &candle_core::Device::Cpu)
            .and_then(|q| q.dequantize(&candle_core::Device::Cpu))
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| tensor_err(e.to_string()))?;
        let slot = halves.entry(base.to_string()).or_default();
        if is_sums {
            slot.0 = Some(values);
        } else {
            slot.1 = Some(values);
        }
    }
    let mut entries = BTreeMap::new();
    for (name, pair) in halves {
        let (Some(sums), Some(counts)) = pair else {
            return Err(Error::Tensor {
                path: origin.clone(),
                name,
                msg: "has sums without counts or counts without sums".into(),
            });
        };
        if counts.is_empty() || sums.len() % counts.len() != 0 {
            return Err(Error::Tensor {
                path: origin.clone(),
                name,
                msg: format!(
                    "{} sums are not a whole number of rows for {} matrices",
                    sums.len(),
                    counts.len()
                ),
            });
        }
        if sums.iter().chain(&counts).any(|v| !v.is_finite()) {
            return Err(Error::Tensor {
                path: origin.clone(),
                name,
                msg: "holds non-finite values (llama.cpp's quantizer refuses them)".into(),
            });
        }
        entries.insert(name, Entry { sums, counts });
    }
    if entries.is_empty() {
        return Err(bad("no NAME.in_sum2 / NAME.counts tensors".into()));
    }
    Ok(Imatrix {
        entries,
        datasets,
        chunk_count,
        chunk_size,
        provenance,
        legacy: false,
    })
}

/// The legacy layout (imatrix-loader `common_imatrix_load_legacy`): i32 entry count; per
/// entry i32 name length, name, i32 call count, i32 value count, f32 values; then optionally
/// i32 chunk count, i32 dataset name length, dataset name.
fn read_legacy(b: &[u8], origin: &str) -> Result<Imatrix> {
    let bad = |msg: String| Error::Weights {
        path: origin.to_string(),
        msg: format!("not an importance matrix (neither GGUF nor llama.cpp's legacy .dat): {msg}"),
    };
    let mut at = 0usize;
    let i32_at = |at: &mut usize, what: &str| -> Result<i32> {
        let s = b
            .get(*at..*at + 4)
            .ok_or_else(|| bad(format!("ends before {what} at byte {at}")))?;
        *at += 4;
        Ok(i32::from_le_bytes(s.try_into().expect("4 bytes")))
    };
    let n = i32_at(&mut at, "the entry count")?;
    if n < 1 {
        return Err(bad(format!("{n} entries")));
    }
    let mut entries = BTreeMap::new();
    for i in 0..n {
        let len = i32_at(&mut at, "a name length")?;
        let name = usize::try_from(len)
            .ok()
            .and_then(|l| b.get(at..at + l))
            .ok_or_else(|| bad(format!("entry {}: name length {len} past the end", i + 1)))?;
        at += name.len();
        let name = String::from_utf8_lossy(name).into_owned();
        let ncall = i32_at(&mut at, "a call count")?;
        let nval = i32_at(&mut at, "a value count")?;
        let vals = usize::try_from(nval)
            .ok()
            .filter(|&v| v >= 1)
            .and_then(|v| b.get(at..at + 4 * v))
            .ok_or_else(|| bad(format!("{name}: {nval} values past the end")))?;
        at += vals.len();
        let sums: Vec<f32> = vals
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        if sums.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("{name}: non-finite values")));
        }
        entries.insert(
            name,
            Entry {
                sums,
                counts: vec![ncall as f32],
            },
        );
    }
    let mut chunk_count = 0;
    let mut datasets = Vec::new();
    if let Ok(c) = i32_at(&mut at, "the chunk count") {
        chunk_count = c.max(0) as u32;
        if let Ok(len) = i32_at(&mut at, "the dataset length") {
            if let Some(d) = usize::try_from(len).ok().and_then(|l| b.get(at..at + l)) {
                datasets.push(String::from_utf8_lossy(d).into_owned());
            }
        }
    }
    Ok(Imatrix {
        entries,
        datasets,
        chunk_count,
        chunk_size: 0,
        provenance: BTreeMap::new(),
        legacy: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sample() -> Imatrix {
        let mut stats = BTreeMap::new();
        stats.insert(
            "blk.0.attn_q.weight".to_string(),
            Stat {
                sums: vec![2.0, 4.0, 6.0],
                rows: 2,
            },
        );
        stats.insert(
            "blk.0.ffn_down.weight".to_string(),
            Stat {
                sums: vec![1.0, 0.5],
                rows: 0,
            },
        );
        let prov = [("split".to_string(), "train".to_string())].into();
        Imatrix::from_stats(stats, vec!["data/demo".into()], 3, 7, prov)
    }

    #[test]
    fn gguf_round_trips_and_divides_as_llama_quantize() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.imatrix.gguf");
        let m = sample();
        m.write(&p).unwrap();
        assert_eq!(Imatrix::read(&p).unwrap(), m);
        let w: BTreeMap<_, _> = m.quantizer_weights().into_iter().collect();
        assert_eq!(w["blk.0.attn_q.weight"], vec![1.0, 2.0, 3.0]);
        // No rows: stock hands the quantizer ones.
        assert_eq!(w["blk.0.ffn_down.weight"], vec![1.0, 1.0]);
    }

    #[test]
    fn legacy_dat_reads_and_bad_files_name_themselves() {
        let mut b = Vec::new();
        b.extend(1i32.to_le_bytes());
        let name = b"blk.1.ffn_up.weight";
        b.extend((name.len() as i32).to_le_bytes());
        b.extend(name);
        b.extend(4i32.to_le_bytes()); // ncall
        b.extend(2i32.to_le_bytes()); // nval
        b.extend(8.0f32.to_le_bytes());
        b.extend(2.0f32.to_le_bytes());
        b.extend(5i32.to_le_bytes()); // chunk count
        b.extend(4i32.to_le_bytes());
        b.extend(b"wiki");
        let m = read_legacy(&b, "old.dat").unwrap();
        assert_eq!(
            (m.chunk_count, m.datasets.clone()),
            (5, vec!["wiki".to_string()])
        );
        assert_eq!(m.quantizer_weights()[0].1, vec![2.0, 0.5]);
        for cut in [3, 10, b.len() - 20] {
            let e = read_legacy(&b[..cut], "old.dat").unwrap_err().to_string();
            assert!(e.contains("old.dat"), "{e}");
        }
    }

    #[test]
    fn a_truncated_file_names_its_tensor_and_nan_is_refused() {
        let mut m = sample();
        let b = m.to_gguf("m").unwrap();
        let e = Imatrix::from_bytes(&b[..b.len() - 40], "cut.gguf")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cut.gguf") && e.contains("past the end"), "{e}");
        m.entries.get_mut("blk.0.attn_q.weight").unwrap().sums[1] = f32::NAN;
        let e = Imatrix::from_bytes(&m.to_gguf("m").unwrap(), "nan.gguf")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("blk.0.attn_q.weight") && e.contains("non-finite"),
            "{e}"
        );
    }

    /// The fuzzer's find (fuzz/regressions/imatrix_file/): a tensor with a zero dimension, which
    /// candle 0.11.1 reads through a dangling pointer (an abort in debug builds).
    #[test]
    fn a_tensor_without_elements_is_refused_before_candle_reads_it() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/fuzz/regressions/imatrix_file/zero-element-tensor.gguf"
        );
        let e = Imatrix::from_bytes(&std::fs::read(path).unwrap(), "zero.gguf")
            .unwrap_err()
            .to_string();
        assert!(e.contains("zero.gguf") && e.contains("no elements"), "{e}");
    }

    #[test]
    fn a_model_gguf_is_not_an_imatrix() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("model.gguf");
        let t = TensorHeader {
            name: "blk.0.attn_q.weight".into(),
            shape: vec![1, 2],
            store: StoreType::F32,
        };
        crate::export::gguf::write_file(&p, &[], &[t], |_| Ok(StoreType::F32.encode(&[0.0, 1.0])))
            .unwrap();
        let e = Imatrix::read(&p).unwrap_err().to_string();
        assert!(
            e.contains("model.gguf") && e.contains("imatrix.chunk_count"),
            "{e}"
        );
    }

    /// The committed fuzz seeds, damaged: a byte changed and the file cut anywhere. Reading
    /// never panics, and what loads gives the quantizer one weight per column and writes back
    /// to the same matrix (the `imatrix_file` fuzz target's property, on stable).
    fn seeds() -> Vec<Vec<u8>> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/imatrix_file");
        ["stock.imatrix.gguf", "legacy.dat"]
            .iter()
            .map(|f| std::fs::read(dir.join(f)).unwrap())
            .collect()
    }

    proptest! {
        #[test]
        fn damaged_files_are_errors_or_consistent(
            which in 0usize..2,
            at in any::<prop::sample::Index>(),
            byte in any::<u8>(),
            cut in any::<prop::sample::Index>(),
        ) {
            let mut b = seeds()[which].clone();
            let i = at.index(b.len());
            b[i] = byte;
            b.truncate(1 + cut.index(b.len()));
            if let Ok(m) = Imatrix::from_bytes(&b, "damaged") {
                for ((_, w), e) in m.quantizer_weights().iter().zip(m.entries.values()) {
                    prop_assert_eq!(w.len(), e.sums.len());
                }
                if !m.legacy {
                    let back = Imatrix::from_bytes(&m.to_gguf("back").unwrap(), "back").unwrap();
                    prop_assert_eq!(back, m);
                }
            }
        }
    }
}
