//! `litevla verify --release FILE`: is this record a PASS, signed (when a key is given), and
//! are these the files it judged?

use super::{sign, ReleaseRecord};
use crate::artifact::FileDigest;
use crate::Result;
use std::path::{Path, PathBuf};

/// The files a record was checked against.
#[derive(Debug, Clone)]
pub struct Verified {
    pub record: ReleaseRecord,
    pub text: FileDigest,
    pub mmproj: FileDigest,
    pub lora: Option<FileDigest>,
}

/// The record at `path`, its signature checked with `public_key` when one is given, and its
/// verdict a PASS; else an error naming the record or its signature file.
pub fn load_checked(path: &Path, public_key: Option<&Path>) -> Result<ReleaseRecord> {
    // One read: the bytes whose signature is checked are the bytes parsed.
    let bytes = std::fs::read(path).map_err(|e| crate::Error::io(path, e))?;
    if let Some(k) = public_key {
        sign::verify_bytes(path, &bytes, &sign::load_verifying_key(k)?)?;
    }
    let record = ReleaseRecord::from_json_slice(&bytes, &path.display().to_string())?;
    record.ensure_pass(path)?;
    Ok(record)
}

/// Where a recorded file is when not given: beside the record under its recorded name, else
/// at the path it was validated under.
fn resolve(record: &Path, recorded: &str) -> PathBuf {
    let as_recorded = PathBuf::from(recorded);
    if let (Some(dir), Some(name)) = (record.parent(), as_recorded.file_name()) {
        let beside = dir.join(name);
        if beside.is_file() {
            return beside;
        }
    }
    as_recorded
}

/// Checks the record at `path` (see [`load_checked`]) and that `text`, `mmproj` and, for a
/// record of a base + adapter, `lora` (default: resolved from the record; an mmproj or adapter
/// not given sits beside a given `text` under its recorded name) are the bytes it judged.
pub fn verify(
    path: &Path,
    text: Option<&Path>,
    mmproj: Option<&Path>,
    lora: Option<&Path>,
    public_key: Option<&Path>,
) -> Result<Verified> {
    let record = load_checked(path, public_key)?;
    let text = text.map_or_else(|| resolve(path, &record.text.path), Path::to_path_buf);
    let beside_text =
        |given: Option<&Path>, recorded: &str| match (given, Path::new(recorded).file_name()) {
            (Some(m), _) => m.to_path_buf(),
            (None, Some(name)) if text.with_file_name(name).is_file() => text.with_file_name(name),
            (None, _) => resolve(path, recorded),
        };
    let mmproj = beside_text(mmproj, &record.mmproj.path);
    let lora = match (lora, &record.lora) {
        (Some(l), _) => Some(l.to_path_buf()),
        (None, Some(r)) => Some(beside_text(None, &r.path)),
        (None, None) => None,
    };
    let (t, m) = (FileDigest::of(&text)?, FileDigest::of(&mmproj)?);
    let l = lora.as_deref().map(FileDigest::of).transpose()?;
    record.ensure_covers(path, &t, &m, l.as_ref())?;
    Ok(Verified {
        record,
        text: t,
        mmproj: m,
        lora: l,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::release::record::tests::sample;

    #[test]
    fn verifies_files_beside_the_record_or_given() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let (t, m) = (d.join("m-q4_k_m.gguf"), d.join("mmproj-m-f16.gguf"));
        std::fs::write(&t, b"text").unwrap();
        std::fs::write(&m, b"vision").unwrap();
        let mut r = sample();
        r.text = FileDigest::of(&t).unwrap();
        r.mmproj = FileDigest::of(&m).unwrap();
        // As validated from another folder: only the file names are found beside the record.
        r.text.path = "export/m-q4_k_m.gguf".into();
        r.mmproj.path = "export/mmproj-m-f16.gguf".into();
        let rec = d.join("release.json");
        r.save(&rec).unwrap();
        verify(&rec, None, None, None, None).unwrap();
        verify(&rec, Some(&t), None, None, None).unwrap();
        let other = d.join("other.gguf");
        std::fs::write(&other, b"texT").unwrap();
        let e = verify(&rec, Some(&other), None, None, None)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with(&other.display().to_string()), "{e}");
        // A missing signature is refused when a key is given.
        let (k, p) = (d.join("k.pem"), d.join("k.pub.pem"));
        sign::keygen(&k, &p).unwrap();
        let e = verify(&rec, None, None, None, Some(&p))
            .unwrap_err()
            .to_string();
        assert!(e.contains("release.json.sig"), "{e}");
        sign::sign_file(&rec, &sign::load_signing_key(&k).unwrap()).unwrap();
        verify(&rec, None, None, None, Some(&p)).unwrap();
    }
}
