//! The release record: `release.json`, written by `litevla validate` beside its report, binds
//! the gate's verdict to the bytes it judged (sha256 of the text GGUF and the mmproj, the
//! action contract, thresholds, data, reference). `litevla verify`, and `run`/`bench` with
//! `--release`/`--require-release`, refuse files the record does not cover. Optional ed25519
//! signature beside it (`release.json.sig`). See docs/validate.md.

pub mod record;
pub mod sign;
pub mod verify;

pub use record::{DataRef, Figures, ReferenceRef, ReleaseRecord, Verdict, RELEASE_FILE};
pub use verify::{verify, Verified};

use crate::Result;
use std::path::{Path, PathBuf};

/// Writes `record` as `dir/release.json` and, with `key` ([`sign::load_signing_key`]), its
/// signature `release.json.sig`; a signature left by an earlier run is removed when not
/// signing. Returns the record's path and the signature's.
pub fn write(
    record: &ReleaseRecord,
    dir: &Path,
    key: Option<&ed25519_dalek::SigningKey>,
) -> Result<(PathBuf, Option<PathBuf>)> {
    let path = dir.join(RELEASE_FILE);
    record.save(&path)?;
    let sig = match key {
        Some(k) => Some(sign::sign_file(&path, k)?),
        None => {
            remove_if_present(&sign::sig_path(&path))?;
            None
        }
    };
    Ok((path, sig))
}

/// Removes a release record (and its signature) an earlier run left in `dir`: a validation
/// that could not run reaches no verdict, so no record may stand for it.
pub fn clear(dir: &Path) -> Result<()> {
    let path = dir.join(RELEASE_FILE);
    remove_if_present(&path)?;
    remove_if_present(&sign::sig_path(&path))
}

fn remove_if_present(path: &Path) -> Result<()> {
    match std::fs::remove_file(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(crate::Error::io(path, e)),
        _ => Ok(()),
    }
}
