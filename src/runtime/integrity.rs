//! The load-time byte checks of a GGUF pair, in the one loader: against its export manifest
//! (always, when there is one) and against a release record (`--release FILE`, or
//! `--require-release`: the record beside the text file). See docs/runtime.md.

use crate::artifact::{FileDigest, Manifest, PairCheck};
use crate::release::verify::load_checked;
use crate::release::RELEASE_FILE;
use crate::{Error, Result};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// Which release record, if any, a GGUF pair must be covered by before it loads.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReleaseGate {
    /// This record must be a PASS for the pair being loaded.
    pub record: Option<PathBuf>,
    /// Refuse a pair without a record beside it ([`release_beside`]).
    pub require: bool,
    /// Check the record's ed25519 signature (`RECORD.sig`) with this public key.
    pub public_key: Option<PathBuf>,
}

impl ReleaseGate {
    pub fn is_set(&self) -> bool {
        self.record.is_some() || self.require
    }
}

/// Where `--require-release` looks for the record of `text` (`NAME-<quant>.gguf`), beside
/// it: `NAME-<quant>.release.json`, else `release.json`.
pub fn release_beside(text: &Path) -> Option<PathBuf> {
    [
        text.with_extension(RELEASE_FILE),
        text.with_file_name(RELEASE_FILE),
    ]
    .into_iter()
    .find(|p| p.is_file())
}

/// Warns once per process per message: a sweep that reloads the same work file (validate
/// --sensitivity) says it once.
fn warn_once(msg: String) {
    static SAID: std::sync::Mutex<BTreeSet<String>> = std::sync::Mutex::new(BTreeSet::new());
    let mut said = SAID.lock().unwrap_or_else(|e| e.into_inner());
    if said.insert(msg.clone()) {
        tracing::warn!("{msg}");
    }
}

/// Checks the pair before llama.cpp reads it: a mismatch with its manifest or with the
/// release record the gate asks for is an error naming the file.
/// `lora` is the adapter applied over the text file, which the record must name too.
pub(crate) fn check_pair(
    text: &Path,
    mmproj: &Path,
    lora: Option<&Path>,
    gate: &ReleaseGate,
) -> Result<()> {
    let t0 = std::time::Instant::now();
    let digests = match Manifest::check_pair(text, mmproj)? {
        PairCheck::Matches {
            manifest,
            text,
            mmproj,
        } => {
            tracing::info!(
                "{} and {} match {} ({:.1} MB hashed in {:.0} ms)",
                text.path,
                mmproj.path,
                manifest.display(),
                (text.bytes + mmproj.bytes) as f64 / 1e6,
                t0.elapsed().as_secs_f64() * 1e3
            );
            Some((text, mmproj))
        }
        PairCheck::OtherMmproj {
            manifest,
            text,
            mmproj,
        } => {
            warn_once(format!(
                "{} is not the mmproj {} pairs with {}; only the text file was checked",
                mmproj.path,
                manifest.display(),
                text.path
            ));
            Some((text, mmproj))
        }
        PairCheck::NoManifest => {
            warn_once(format!(
                "no export manifest {} beside {}: its bytes are not checked",
                crate::artifact::manifest_path(text).display(),
                text.display()
            ));
            None
        }
    };
    let record = match (&gate.record, gate.require) {
        (Some(r), _) => r.clone(),
        (None, true) => release_beside(text).ok_or_else(|| Error::Integrity {
            path: text.display().to_string(),
            msg: format!(
                "no release record beside it ({} or {}): --require-release refuses it; copy \
                 the release.json `litevla validate` wrote for it next to it",
                text.with_extension(RELEASE_FILE).display(),
                text.with_file_name(RELEASE_FILE).display()
            ),
        })?,
        (None, false) => return Ok(()),
    };
    let r = load_checked(&record, gate.public_key.as_deref())?;
    let (t, m) = match digests {
        Some(d) => d,
        None => (FileDigest::of(text)?, FileDigest::of(mmproj)?),
    };
    let l = lora.map(FileDigest::of).transpose()?;
    r.ensure_covers(&record, &t, &m, l.as_ref())?;
    tracing::info!("{} covers {} and {}", record.display(), t.path, m.path);
    Ok(())
}
