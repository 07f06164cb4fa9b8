//! The seeded weight writer: every tensor drawn from a ChaCha8 stream keyed by (seed, tensor
//! name), block by block, generated as the safetensors writer asks for it.

use super::presets::{tensor_inventory, Init, InitScheme, ScaffoldSpec, TensorSpec, WeightDtype};
use crate::model::config::Idefics3Config;
use crate::{Error, Result};
use indicatif::ProgressBar;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use safetensors::{Dtype, View};
use sha2::{Digest, Sha256};
use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

/// Elements per RNG stream: the unit of parallel work, fixed so results do not depend on the
/// thread count.
const BLOCK: usize = 1 << 16;

fn tensor_key(seed: u64, name: &str) -> [u8; 32] {
    let mut h = Sha256::new();
    h.update(b"litevla-scaffold\0");
    h.update(seed.to_le_bytes());
    h.update(name.as_bytes());
    h.finalize().into()
}

/// A tensor whose bytes are generated when the safetensors writer asks for them, so at most one
/// tensor is in memory at a time.
struct LazyTensor<'a> {
    spec: &'a TensorSpec,
    init: Init,
    key: [u8; 32],
    /// Pretrained values of the leading elements (whole rows); the rest keep their draw.
    given: &'a [f32],
    dtype: WeightDtype,
    progress: &'a ProgressBar,
}

impl LazyTensor<'_> {
    fn fill_block(&self, block: usize, out: &mut [u8]) {
        let mut rng = ChaCha8Rng::from_seed(self.key);
        rng.set_stream(block as u64);
        for chunk in out.chunks_exact_mut(self.dtype.size()) {
            let z: f32 = StandardNormal.sample(&mut rng);
            self.put(chunk, self.init.apply(z));
        }
    }

    fn put(&self, chunk: &mut [u8], x: f32) {
        match self.dtype {
            WeightDtype::F32 => chunk.copy_from_slice(&x.to_le_bytes()),
            WeightDtype::Bf16 => chunk.copy_from_slice(&half::bf16::from_f32(x).to_le_bytes()),
        }
    }
}

impl View for LazyTensor<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype.safetensors()
    }
    fn shape(&self) -> &[usize] {
        &self.spec.shape
    }
    fn data_len(&self) -> usize {
        self.spec.numel() * self.dtype.size()
    }
    fn data(&self) -> Cow<'_, [u8]> {
        let mut buf = vec![0u8; self.data_len()];
        let block_bytes = BLOCK * self.dtype.size();
        // Blocks wholly covered by given values are not drawn.
        let blocks: Vec<(usize, &mut [u8])> = buf
            .chunks_mut(block_bytes)
            .enumerate()
            .filter(|(i, _)| (i + 1) * BLOCK > self.given.len())
            .collect();
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(blocks.len());
        if threads <= 1 {
            for (i, b) in blocks {
                self.fill_block(i, b);
            }
        } else {
            let mut per_thread: Vec<Vec<(usize, &mut [u8])>> =
                (0..threads).map(|_| Vec::new()).collect();
            for (n, item) in blocks.into_iter().enumerate() {
                per_thread[n % threads].push(item);
            }
            std::thread::scope(|s| {
                for work in per_thread {
                    s.spawn(move || {
                        for (i, b) in work {
                            self.fill_block(i, b);
                        }
                    });
                }
            });
        }
        for (chunk, &x) in buf.chunks_exact_mut(self.dtype.size()).zip(self.given) {
            self.put(chunk, x);
        }
        self.progress.inc(self.spec.numel() as u64);
        Cow::Owned(buf)
    }
}

pub(super) fn write_weights(
    cfg: &Idefics3Config,
    path: &Path,
    spec: &ScaffoldSpec<'_>,
) -> Result<()> {
    let (seed, dtype, scheme, progress) = (spec.seed, spec.dtype, spec.init, spec.progress);
    let inventory = tensor_inventory(cfg);
    let by_name: HashMap<&str, &TensorSpec> =
        inventory.iter().map(|s| (s.name.as_str(), s)).collect();
    if let Some(text) = spec.text {
        for (name, values) in text.tensors.iter() {
            let Some(t) = by_name.get(name.as_str()) else {
                return Err(Error::Invalid(format!(
                    "pretrained tensor {name} is not part of the {} checkpoint",
                    cfg.model_type
                )));
            };
            let row: usize = t.shape[1..].iter().product();
            if values.len() > t.numel() || values.len() % row != 0 {
                return Err(Error::Invalid(format!(
                    "pretrained tensor {name}: {} values do not fill whole rows of {:?}",
                    values.len(),
                    t.shape
                )));
            }
        }
        for (name, from) in text.copies.iter() {
            match (by_name.get(name.as_str()), by_name.get(from.as_str())) {
                (Some(a), Some(b)) if a.shape == b.shape => {}
                _ => {
                    return Err(Error::Invalid(format!(
                        "cannot fill {name} from {from}: not two tensors of one shape"
                    )))
                }
            }
        }
    }
    progress.set_length(inventory.iter().map(|s| s.numel() as u64).sum());
    progress.set_position(0);
    progress.set_message(if spec.text.is_some() {
        "weights"
    } else {
        "random weights"
    });
    let tensors = inventory.iter().map(|t| {
        // A copied tensor draws from its source's stream and takes its source's given values.
        let source = spec.text.and_then(|p| p.copies.get(&t.name));
        let from = by_name[source.unwrap_or(&t.name).as_str()];
        let view = LazyTensor {
            spec: t,
            init: scheme.init(from),
            key: tensor_key(seed, &from.name),
            given: spec
                .text
                .and_then(|p| p.tensors.get(&from.name))
                .map_or(&[][..], Vec::as_slice),
            dtype,
            progress,
        };
        (t.name.clone(), view)
    });
    // transformers refuses safetensors without a "format" it knows.
    let mut metadata = HashMap::from([("format".to_string(), "pt".to_string())]);
    // Only a non-default scheme is recorded: HF-init files stay byte-identical to the ones the
    // committed fixtures were made from (their sha256 is checked).
    if scheme != InitScheme::Hf {
        metadata.insert("litevla.init".into(), scheme.name().into());
    }

    safetensors::tensor::serialize_to_file(tensors, Some(metadata.clone()), path).map_err(|e| {
        Error::Tensor {
            path: path.display().to_string(),
            name: "*".into(),
            msg: e.to_string(),
        }
    })?;
    sort_metadata_in_place(path, &metadata)
}

/// safetensors writes `__metadata__` first in the header, in HashMap order, which changes from
/// process to process once there are two keys. Rewrites that object with sorted keys in place:
/// the same pairs reordered have the same length, so the header and every tensor offset stay
/// as they are, and the same scaffold gives the same bytes.
fn sort_metadata_in_place(path: &Path, metadata: &HashMap<String, String>) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom, Write};
    if metadata.len() < 2 {
        return Ok(());
    }
    let sorted: std::collections::BTreeMap<_, _> = metadata.iter().collect();
    let prefix = "{\"__metadata__\":";
    let object = serde_json::to_string(&sorted).expect("a string map serializes");
    let io = |e| Error::io(path, e);
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .map_err(io)?;
    let at = 8 + prefix.len();
    let mut head = vec![0u8; at + object.len() + 1];
    f.read_exact(&mut head).map_err(io)?;
    // What is there must be the same pairs in some order, followed by the tensors.
    let found: Option<HashMap<String, String>> = head[8..]
        .starts_with(prefix.as_bytes())
        .then(|| serde_json::from_slice(&head[at..at + object.len()]).ok())
        .flatten();
    if found.as_ref() != Some(metadata) || !matches!(head[at + object.len()], b',' | b'}') {
        return Err(Error::Tensor {
            path: path.display().to_string(),
            name: "__metadata__".into(),
            msg: "the safetensors header does not start with the metadata written".into(),
        });
    }
    f.seek(SeekFrom::Start(at as u64)).map_err(io)?;
    f.write_all(object.as_bytes()).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_do_not_depend_on_threading() {
        let spec = TensorSpec {
            name: "x".into(),
            shape: vec![3 * BLOCK + 5],
            init: Init::Norm,
        };
        let bar = ProgressBar::hidden();
        let t = LazyTensor {
            spec: &spec,
            init: spec.init,
            key: tensor_key(7, "x"),
            given: &[],
            dtype: WeightDtype::F32,
            progress: &bar,
        };
        let all = t.data().into_owned();
        let mut one = vec![0u8; 5 * 4];
        t.fill_block(3, &mut one);
        assert_eq!(&all[3 * BLOCK * 4..], &one[..]);
        let values: Vec<f32> = all
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let mean = values.iter().sum::<f32>() / values.len() as f32;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / values.len() as f32;
        assert!(
            (mean - 1.0).abs() < 0.01 && (var.sqrt() - 0.1).abs() < 0.01,
            "{mean} {var}"
        );
        assert_eq!(bar.position(), spec.numel() as u64);
    }
}
