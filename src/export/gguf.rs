//! A streaming GGUF v3 writer. candle's `gguf_file::write` writes v2 and needs every tensor in
//! memory as a `QTensor`; this one takes tensor bytes one at a time, so the 256M model's F32
//! file never sits in memory whole. Metadata values reuse candle's `gguf_file::Value`, and
//! files are read back with candle's reader.

use crate::{Error, Result};
use candle_core::quantized::gguf_file::Value;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

const MAGIC: &[u8; 4] = b"GGUF";
const VERSION: u32 = 3;
/// GGUF's default alignment; `general.alignment` is written only when it differs.
pub const ALIGNMENT: u64 = 32;

/// The storage types this writer produces itself (quantized types come from llama.cpp's
/// quantizer, which rewrites an F32 file).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum StoreType {
    F32,
    F16,
}

impl StoreType {
    /// `ggml_type` id.
    fn ggml_id(self) -> u32 {
        match self {
            StoreType::F32 => 0,
            StoreType::F16 => 1,
        }
    }
    fn elem_bytes(self) -> u64 {
        match self {
            StoreType::F32 => 4,
            StoreType::F16 => 2,
        }
    }
    /// Row-major f32 values to little-endian bytes (f16 rounds to nearest even, as numpy's
    /// `astype(float16)` in convert_hf_to_gguf.py does).
    pub fn encode(self, values: &[f32]) -> Vec<u8> {
        match self {
            StoreType::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            StoreType::F16 => values
                .iter()
                .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                .collect(),
        }
    }
}

/// One tensor's header entry. `shape` is in PyTorch order; GGUF lists it reversed (ne0 = last).
#[derive(Debug, Clone)]
pub struct TensorHeader {
    pub name: String,
    pub shape: Vec<usize>,
    pub store: StoreType,
}

impl TensorHeader {
    pub fn n_bytes(&self) -> u64 {
        self.shape.iter().product::<usize>() as u64 * self.store.elem_bytes()
    }
}

fn padding(pos: u64) -> u64 {
    (ALIGNMENT - pos % ALIGNMENT) % ALIGNMENT
}

fn put_str<W: Write>(w: &mut W, s: &str) -> std::io::Result<()> {
    w.write_all(&(s.len() as u64).to_le_bytes())?;
    w.write_all(s.as_bytes())
}

/// GGUF value type id (`gguf_type`).
fn type_id(v: &Value) -> u32 {
    match v {
        Value::U8(_) => 0,
        Value::I8(_) => 1,
        Value::U16(_) => 2,
        Value::I16(_) => 3,
        Value::U32(_) => 4,
        Value::I32(_) => 5,
        Value::F32(_) => 6,
        Value::Bool(_) => 7,
        Value::String(_) => 8,
        Value::Array(_) => 9,
        Value::U64(_) => 10,
        Value::I64(_) => 11,
        Value::F64(_) => 12,
    }
}

fn put_value<W: Write>(w: &mut W, v: &Value) -> Result<()> {
    let io = |e: std::io::Error| Error::Invalid(format!("gguf write: {e}"));
    match v {
        Value::U8(x) => w.write_all(&x.to_le_bytes()),
        Value::I8(x) => w.write_all(&x.to_le_bytes()),
        Value::U16(x) => w.write_all(&x.to_le_bytes()),
        Value::I16(x) => w.write_all(&x.to_le_bytes()),
        Value::U32(x) => w.write_all(&x.to_le_bytes()),
        Value::I32(x) => w.write_all(&x.to_le_bytes()),
        Value::U64(x) => w.write_all(&x.to_le_bytes()),
        Value::I64(x) => w.write_all(&x.to_le_bytes()),
        Value::F32(x) => w.write_all(&x.to_le_bytes()),
        Value::F64(x) => w.write_all(&x.to_le_bytes()),
        Value::Bool(x) => w.write_all(&[u8::from(*x)]),
        Value::String(s) => put_str(w, s),
        Value::Array(items) => {
            let t = items
                .first()
                .map(type_id)
                .unwrap_or(type_id(&Value::U32(0)));
            if items.iter().any(|i| type_id(i) != t) {
                return Err(Error::Invalid("gguf array with mixed value types".into()));
            }
            w.write_all(&t.to_le_bytes()).map_err(io)?;
            w.write_all(&(items.len() as u64).to_le_bytes())
                .map_err(io)?;
            for i in items {
                put_value(w, i)?;
            }
            Ok(())
        }
    }
    .map_err(io)
}

/// Writes a GGUF v3 file at `path` atomically. `data(i)` returns tensor `i`'s bytes (in the
/// header's store type); it is called once per tensor, in order.
pub fn write_file(
    path: &Path,
    metadata: &[(String, Value)],
    tensors: &[TensorHeader],
    data: impl FnMut(usize) -> Result<Vec<u8>>,
) -> Result<()> {
    let tmp = crate::fsutil::temp_sibling(path);
    let result = (|| -> Result<()> {
        let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        let mut w = BufWriter::new(file);
        write(&mut w, path, metadata, tensors, data)?;
        let io = |e: std::io::Error| Error::io(path, e);
        let file = w.into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        std::fs::rename(&tmp, path).map_err(io)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// The GGUF bytes [`write_file`] writes, into any seekable writer (the `gguf_metadata` fuzz
/// target writes into memory); `path` names the file in errors.
pub fn write<W: Write + Seek>(
    w: &mut W,
    path: &Path,
    metadata: &[(String, Value)],
    tensors: &[TensorHeader],
    mut data: impl FnMut(usize) -> Result<Vec<u8>>,
) -> Result<()> {
    let io = |e: std::io::Error| Error::io(path, e);
    w.write_all(MAGIC).map_err(io)?;
    w.write_all(&VERSION.to_le_bytes()).map_err(io)?;
    w.write_all(&(tensors.len() as u64).to_le_bytes())
        .map_err(io)?;
    w.write_all(&(metadata.len() as u64).to_le_bytes())
        .map_err(io)?;
    for (key, value) in metadata {
        put_str(w, key).map_err(io)?;
        w.write_all(&type_id(value).to_le_bytes()).map_err(io)?;
        put_value(w, value)?;
    }
    let mut offset = 0u64;
    for t in tensors {
        put_str(w, &t.name).map_err(io)?;
        w.write_all(&(t.shape.len() as u32).to_le_bytes())
            .map_err(io)?;
        for d in t.shape.iter().rev() {
            w.write_all(&(*d as u64).to_le_bytes()).map_err(io)?;
        }
        w.write_all(&t.store.ggml_id().to_le_bytes()).map_err(io)?;
        w.write_all(&offset.to_le_bytes()).map_err(io)?;
        offset += t.n_bytes() + padding(t.n_bytes());
    }
    let pos = w.stream_position().map_err(io)?;
    w.write_all(&vec![0u8; padding(pos) as usize]).map_err(io)?;
    for (i, t) in tensors.iter().enumerate() {
        let bytes = data(i)?;
        if bytes.len() as u64 != t.n_bytes() {
            return Err(Error::Tensor {
                path: path.display().to_string(),
                name: t.name.clone(),
                msg: format!("{} data bytes, header says {}", bytes.len(), t.n_bytes()),
            });
        }
        w.write_all(&bytes).map_err(io)?;
        w.write_all(&vec![0u8; padding(t.n_bytes()) as usize])
            .map_err(io)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::quantized::gguf_file::Content;

    #[test]
    fn round_trips_through_candles_reader() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.gguf");
        let meta = vec![
            ("a.u32".to_string(), Value::U32(7)),
            ("a.f32".to_string(), Value::F32(0.5)),
            ("a.bool".to_string(), Value::Bool(true)),
            (
                "a.strs".to_string(),
                Value::Array(vec![Value::String("x".into()), Value::String("yz".into())]),
            ),
        ];
        let tensors = vec![
            TensorHeader {
                name: "w".into(),
                shape: vec![3, 2],
                store: StoreType::F32,
            },
            TensorHeader {
                name: "h".into(),
                shape: vec![5],
                store: StoreType::F16,
            },
        ];
        let values: [Vec<f32>; 2] = [vec![1., 2., 3., 4., 5., 6.], vec![0.5, -1., 2., 3., 4.]];
        write_file(&path, &meta, &tensors, |i| {
            Ok(tensors[i].store.encode(&values[i]))
        })
        .unwrap();
        let mut f = std::fs::File::open(&path).unwrap();
        let c = Content::read(&mut f).unwrap();
        assert_eq!(c.metadata["a.u32"].to_u32().unwrap(), 7);
        assert_eq!(c.metadata["a.f32"].to_f32().unwrap(), 0.5);
        assert!(c.metadata["a.bool"].to_bool().unwrap());
        assert_eq!(c.metadata["a.strs"].to_vec().unwrap().len(), 2);
        assert_eq!(c.tensor_infos["w"].shape.dims(), &[3, 2]);
        let dev = candle_core::Device::Cpu;
        let w = c
            .tensor(&mut f, "w", &dev)
            .unwrap()
            .dequantize(&dev)
            .unwrap();
        assert_eq!(
            w.to_vec2::<f32>().unwrap(),
            vec![vec![1., 2.], vec![3., 4.], vec![5., 6.]]
        );
        let h = c
            .tensor(&mut f, "h", &dev)
            .unwrap()
            .dequantize(&dev)
            .unwrap();
        assert_eq!(h.to_vec1::<f32>().unwrap(), values[1]);
        assert_eq!(std::fs::read(&path).unwrap()[4..8], 3u32.to_le_bytes());
    }

    #[test]
    fn failed_write_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.gguf");
        let tensors = vec![TensorHeader {
            name: "w".into(),
            shape: vec![2],
            store: StoreType::F32,
        }];
        let e = write_file(&path, &[], &tensors, |_| Ok(vec![0u8; 3])).unwrap_err();
        assert!(e.to_string().contains("tensor w"), "{e}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
