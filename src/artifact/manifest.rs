//! The export manifest `NAME-<quant>.manifest.json`: what `litevla export` made (sha256,
//! size and tensor table of the text GGUF and the mmproj) from which inputs. Loading a GGUF
//! pair checks its bytes against it.

use super::{manifest_path, FileDigest, Quant};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TensorRow {
    pub name: String,
    /// GGUF `ne` order (fastest dim first), as llama.cpp prints it.
    pub ne: Vec<usize>,
    pub ggml_type: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutputFile {
    #[serde(flatten)]
    pub digest: FileDigest,
    pub quant: Quant,
    pub tensors: Vec<TensorRow>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub tool: String,
    pub llama_cpp: String,
    pub source: String,
    pub inputs: Vec<FileDigest>,
    pub text: OutputFile,
    pub mmproj: OutputFile,
    pub overrides: Vec<String>,
    pub contract: Option<String>,
    pub seconds: f64,
    /// The importance matrix the text file was quantized with (`export --imatrix`); absent
    /// from manifests without one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imatrix: Option<ImatrixRef>,
}

/// An importance matrix as the export manifest and the release record name it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImatrixRef {
    /// The file as given to `--imatrix`, its size and sha256.
    pub file: FileDigest,
    /// Weights it holds statistics for.
    pub entries: usize,
    pub datasets: Vec<String>,
    pub chunk_count: u32,
    pub chunk_size: u32,
    /// What `litevla calibrate` recorded of its run (the model's and the frames' sha256, the
    /// split, the answer weight); empty for a stock llama-imatrix file.
    pub calibration: std::collections::BTreeMap<String, String>,
}

/// What [`Manifest::check_pair`] found, for the caller to log or to reuse the digests.
#[derive(Debug, Clone)]
pub enum PairCheck {
    /// The manifest beside the text file names these bytes for both files.
    Matches {
        manifest: PathBuf,
        text: FileDigest,
        mmproj: FileDigest,
    },
    /// The mmproj is another file than the one the manifest pairs with the text file (given
    /// explicitly); only the text file was checked.
    OtherMmproj {
        manifest: PathBuf,
        text: FileDigest,
        mmproj: FileDigest,
    },
    /// No manifest beside the text file: nothing to check against.
    NoManifest,
}

impl Manifest {
    /// Parses a manifest; `origin` names it in the error.
    /// The embedded action contract, when there is one, must be a valid contract too.
    pub fn from_json_slice(bytes: &[u8], origin: &str) -> Result<Self> {
        let m: Manifest = serde_json::from_slice(bytes).map_err(|e| Error::Config {
            path: origin.to_string(),
            msg: format!("not an export manifest: {e}"),
        })?;
        if let Some(c) = &m.contract {
            crate::action::ActionContract::from_json(c, &format!("{origin}: contract"))?;
        }
        Ok(m)
    }

    /// The manifest beside the text GGUF `text`, if there is one; an unreadable one is an
    /// error naming it.
    pub fn beside(text: &Path) -> Result<Option<(PathBuf, Manifest)>> {
        let path = manifest_path(text);
        match std::fs::read(&path) {
            Ok(bytes) => {
                let m = Self::from_json_slice(&bytes, &path.display().to_string())?;
                Ok(Some((path, m)))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&path, e)),
        }
    }

    /// File name of the mmproj export wrote with the text file.
    pub fn mmproj_file_name(&self) -> Option<String> {
        let name = Path::new(&self.mmproj.digest.path).file_name()?;
        Some(name.to_string_lossy().into_owned())
    }

    /// Checks the pair's bytes against the manifest beside `text` (size first, then a
    /// streaming sha256): a difference is an error naming the file. The mmproj is checked
    /// when it has the file name the manifest pairs with the text file, or the same bytes.
    pub fn check_pair(text: &Path, mmproj: &Path) -> Result<PairCheck> {
        let Some((manifest, m)) = Self::beside(text)? else {
            return Ok(PairCheck::NoManifest);
        };
        let mismatch = |file: &Path, want: &FileDigest, got: &FileDigest| Error::Integrity {
            path: file.display().to_string(),
            msg: format!(
                "its bytes are not the ones {} records (sha256 {}, {} bytes; the file has \
                 sha256 {}, {} bytes): the file was changed or damaged after export",
                manifest.display(),
                want.sha256,
                want.bytes,
                got.sha256,
                got.bytes
            ),
        };
        let text_digest = FileDigest::of(text)?;
        if !text_digest.same_bytes(&m.text.digest) {
            return Err(mismatch(text, &m.text.digest, &text_digest));
        }
        let mm_digest = FileDigest::of(mmproj)?;
        if mm_digest.same_bytes(&m.mmproj.digest) {
            return Ok(PairCheck::Matches {
                manifest,
                text: text_digest,
                mmproj: mm_digest,
            });
        }
        let paired = m.mmproj_file_name();
        let name = mmproj.file_name().map(|n| n.to_string_lossy().into_owned());
        if name.is_some() && name == paired {
            return Err(mismatch(mmproj, &m.mmproj.digest, &mm_digest));
        }
        Ok(PairCheck::OtherMmproj {
            manifest,
            text: text_digest,
            mmproj: mm_digest,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn digest(path: &Path) -> FileDigest {
        FileDigest::of(path).unwrap()
    }

    /// A manifest of the two files as they are.
    pub(crate) fn manifest(text: &Path, mmproj: &Path) -> Manifest {
        let out = |p: &Path| OutputFile {
            digest: digest(p),
            quant: Quant::F32,
            tensors: vec![],
        };
        Manifest {
            tool: "t".into(),
            llama_cpp: "l".into(),
            source: "s".into(),
            inputs: vec![],
            text: out(text),
            mmproj: out(mmproj),
            overrides: vec![],
            contract: None,
            seconds: 0.0,
            imatrix: None,
        }
    }

    /// A text file and an mmproj in `dir`.
    fn pair(dir: &Path) -> (PathBuf, PathBuf) {
        let (t, mm) = (dir.join("m-f32.gguf"), dir.join("mmproj-m-f32.gguf"));
        std::fs::write(&t, b"text").unwrap();
        std::fs::write(&mm, b"vision").unwrap();
        (t, mm)
    }

    #[test]
    fn round_trips_and_names_a_bad_file() {
        let dir = tempfile::tempdir().unwrap();
        let (t, mm) = pair(dir.path());
        let m = manifest(&t, &mm);
        let json = serde_json::to_vec(&m).unwrap();
        assert_eq!(Manifest::from_json_slice(&json, "x").unwrap(), m);
        let e = Manifest::from_json_slice(b"{\"tool\": 1}", "the.manifest.json").unwrap_err();
        assert!(e.to_string().starts_with("the.manifest.json: "), "{e}");
    }

    #[test]
    fn check_pair_refuses_changed_bytes_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let (t, mm) = pair(dir.path());
        assert!(matches!(
            Manifest::check_pair(&t, &mm).unwrap(),
            PairCheck::NoManifest
        ));
        let json = serde_json::to_vec(&manifest(&t, &mm)).unwrap();
        std::fs::write(manifest_path(&t), json).unwrap();
        assert!(matches!(
            Manifest::check_pair(&t, &mm).unwrap(),
            PairCheck::Matches { .. }
        ));
        // Same size, one byte different.
        std::fs::write(&mm, b"visioN").unwrap();
        let e = Manifest::check_pair(&t, &mm).unwrap_err().to_string();
        assert!(e.starts_with(&mm.display().to_string()), "{e}");
        // Another mmproj, given explicitly: only the text file is checked.
        let other = dir.path().join("other.gguf");
        std::fs::write(&other, b"x").unwrap();
        assert!(matches!(
            Manifest::check_pair(&t, &other).unwrap(),
            PairCheck::OtherMmproj { .. }
        ));
        std::fs::write(&t, b"texT").unwrap();
        let e = Manifest::check_pair(&t, &other).unwrap_err().to_string();
        assert!(e.starts_with(&t.display().to_string()), "{e}");
        assert!(e.contains("m-f32.manifest.json"), "{e}");
    }
}
