//! What the stages hand each other on disk, named and hashed in one place: the exported
//! file names, streaming sha256 digests, and the export manifest. Export writes these,
//! runtime, demo and release read them; this module depends on neither.

pub mod adapter;
pub mod manifest;

pub use adapter::{QuantizedBase, ADAPTER_BASE_KEY, ADAPTER_MMPROJ_KEY, QUANTIZED_BASE_FILE};
pub use manifest::{ImatrixRef, Manifest, OutputFile, PairCheck, TensorRow};

/// GGUF key holding the whole action contract: export writes it, the runtime reads it.
pub const CONTRACT_KEY: &str = "litevla.contract.json";

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::{Path, PathBuf};

/// Output type of an exported file (`--quant`, `--mmproj-quant`); its suffix names the file.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, clap::ValueEnum, Serialize, Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Quant {
    F32,
    F16,
    #[value(name = "q8_0")]
    Q8_0,
    #[value(name = "q4_k_m")]
    Q4KM,
}

impl Quant {
    pub fn suffix(self) -> &'static str {
        match self {
            Quant::F32 => "f32",
            Quant::F16 => "f16",
            Quant::Q8_0 => "q8_0",
            Quant::Q4KM => "q4_k_m",
        }
    }
}

/// `NAME` of an exported `NAME-<quant>.gguf` (the file stem when there is no quant suffix).
pub fn export_name(text: &Path) -> String {
    use clap::ValueEnum;
    let file = text.file_name().unwrap_or_default().to_string_lossy();
    let stem = file.strip_suffix(".gguf").unwrap_or(&file);
    Quant::value_variants()
        .iter()
        .find_map(|q| stem.strip_suffix(&format!("-{}", q.suffix())))
        .unwrap_or(stem)
        .to_string()
}

/// Where `litevla export` writes the manifest of the text GGUF `text`: `NAME-<quant>.manifest.json`.
pub fn manifest_path(text: &Path) -> PathBuf {
    text.with_extension("manifest.json")
}

/// A file's size and sha256, with the path it was known by.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileDigest {
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
}

impl FileDigest {
    /// Streams `path` through sha256 (1 MiB reads: memory stays flat for any file size).
    pub fn of(path: &Path) -> Result<Self> {
        let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let mut h = Sha256::new();
        let mut buf = vec![0u8; 1 << 20];
        let mut bytes = 0u64;
        loop {
            let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
            if n == 0 {
                break;
            }
            bytes += n as u64;
            h.update(&buf[..n]);
        }
        Ok(FileDigest {
            path: path.display().to_string(),
            bytes,
            sha256: format!("{:x}", h.finalize()),
        })
    }

    /// Whether `other` has the same bytes (size and hash; the paths may differ).
    pub fn same_bytes(&self, other: &FileDigest) -> bool {
        self.bytes == other.bytes && self.sha256 == other.sha256
    }
}

/// sha256 of a file (what `sha256sum FILE` prints), or of a folder: the sha256 of its
/// `sha256sum`-style listing, one `HASH  RELATIVE/PATH\n` line per file, sorted bytewise by
/// path (`find . -type f -printf '%P\n' | LC_ALL=C sort | xargs sha256sum | sha256sum`).
pub fn hash_path(path: &Path) -> Result<String> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.is_file() {
        return Ok(FileDigest::of(path)?.sha256);
    }
    let mut files = Vec::new();
    collect(path, path, &mut files)?;
    files.sort();
    let mut listing = String::new();
    for (rel, p) in files {
        listing.push_str(&format!("{}  {rel}\n", FileDigest::of(&p)?.sha256));
    }
    Ok(sha256_hex(listing.as_bytes()))
}

/// sha256 of the `sha256sum`-style listing (`HASH  IMAGE\n`, paths relative to the dataset
/// folder `root`, in the order given) of a dataset's frames: which frames a verdict was reached
/// on, or an importance matrix calibrated on.
pub fn frames_sha256<'a>(
    root: &Path,
    images: impl IntoIterator<Item = &'a Path>,
) -> Result<String> {
    let mut listing = String::new();
    for image in images {
        let rel = image.strip_prefix(root).unwrap_or(image);
        let sha = FileDigest::of(image)?.sha256;
        listing.push_str(&format!("{sha}  {}\n", rel.display()));
    }
    Ok(sha256_hex(listing.as_bytes()))
}

/// sha256 of `bytes`, lower-case hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    format!("{:x}", Sha256::digest(bytes))
}

fn collect(root: &Path, p: &Path, out: &mut Vec<(String, PathBuf)>) -> Result<()> {
    let meta = std::fs::metadata(p).map_err(|e| Error::io(p, e))?;
    if meta.is_file() {
        let rel = p.strip_prefix(root).unwrap_or(p).to_string_lossy();
        out.push((rel.into_owned(), p.to_path_buf()));
        return Ok(());
    }
    for e in std::fs::read_dir(p).map_err(|e| Error::io(p, e))? {
        let e = e.map_err(|e| Error::io(p, e))?;
        collect(root, &e.path(), out)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_of_exported_files() {
        let t = Path::new("/x/robot-q4_k_m.gguf");
        assert_eq!(export_name(t), "robot");
        assert_eq!(export_name(Path::new("plain.gguf")), "plain");
        assert_eq!(manifest_path(t), Path::new("/x/robot-q4_k_m.manifest.json"));
    }

    /// The folder hash is the `sha256sum` listing recipe in the doc comment, run by coreutils.
    #[test]
    fn folder_hash_is_the_sha256sum_listing() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir_all(d.join("a/b")).unwrap();
        // "a-b" sorts before "a/" bytewise, after it component-wise.
        std::fs::write(d.join("a-b"), b"one").unwrap();
        std::fs::write(d.join("a/b/c.txt"), b"two").unwrap();
        std::fs::write(d.join("z"), b"").unwrap();
        let ours = hash_path(d).unwrap();
        let script = "find . -type f -printf '%P\\n' | LC_ALL=C sort | xargs sha256sum | sha256sum";
        let out = std::process::Command::new("sh")
            .args(["-c", script])
            .current_dir(d)
            .output()
            .unwrap();
        assert!(out.status.success());
        let theirs = String::from_utf8(out.stdout).unwrap();
        assert_eq!(theirs.split_whitespace().next(), Some(ours.as_str()));
        // A file hashes to its plain sha256.
        assert_eq!(
            hash_path(&d.join("a-b")).unwrap(),
            format!("{:x}", Sha256::digest(b"one"))
        );
    }
}
