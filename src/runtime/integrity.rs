//! The load-time byte checks of a GGUF pair, in the one loader: against its export manifest
//! (always, when there is one) and against a release record (`--release FILE`, or
//! `--require-release`: the record beside the text file). See docs/runtime.md.

use crate::artifact::{FileDigest, Manifest, PairCheck, ADAPTER_BASE_KEY, ADAPTER_MMPROJ_KEY};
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

/// Checks the pair, and `lora`, the adapter applied over its text file, before llama.cpp reads
/// them: a mismatch with the export manifest, with the base the adapter was trained over, or
/// with the release record the gate asks for (which must name the adapter too) is an error
/// naming the file. Each file is hashed once for all three checks.
pub(crate) fn check_pair(
    text: &Path,
    mmproj: &Path,
    lora: Option<&Path>,
    gate: &ReleaseGate,
) -> Result<()> {
    let t0 = std::time::Instant::now();
    let mut digests = match Manifest::check_pair(text, mmproj)? {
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
    if let Some(l) = lora {
        check_binding(l, text, mmproj, &mut digests)?;
    }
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
    let (t, m) = pair_digests(&mut digests, text, mmproj)?.clone();
    let l = lora.map(FileDigest::of).transpose()?;
    r.ensure_covers(&record, &t, &m, l.as_ref())?;
    tracing::info!("{} covers {} and {}", record.display(), t.path, m.path);
    Ok(())
}

/// The pair's digests, hashed now unless an earlier check already did.
fn pair_digests<'a>(
    known: &'a mut Option<(FileDigest, FileDigest)>,
    text: &Path,
    mmproj: &Path,
) -> Result<&'a (FileDigest, FileDigest)> {
    if known.is_none() {
        *known = Some((FileDigest::of(text)?, FileDigest::of(mmproj)?));
    }
    Ok(known.as_ref().expect("just set"))
}

/// An adapter trained over a dequantized pair names that pair's sha256
/// (`litevla.adapter.base_sha256` / `mmproj_sha256`); those must be the files being loaded.
fn check_binding(
    lora: &Path,
    text: &Path,
    mmproj: &Path,
    known: &mut Option<(FileDigest, FileDigest)>,
) -> Result<()> {
    if !lora.is_file() {
        return Err(Error::ModelNotFound(format!(
            "LoRA adapter {}: no such file",
            lora.display()
        )));
    }
    let mut f = std::fs::File::open(lora).map_err(|e| Error::io(lora, e))?;
    let header = crate::export::read_gguf(&mut f, &lora.display().to_string())?;
    let bound = |key: &str| {
        header
            .metadata
            .get(key)
            .and_then(|v| v.to_string().ok())
            .cloned()
    };
    let wants = [
        (ADAPTER_BASE_KEY, bound(ADAPTER_BASE_KEY)),
        (ADAPTER_MMPROJ_KEY, bound(ADAPTER_MMPROJ_KEY)),
    ];
    if wants.iter().all(|(_, w)| w.is_none()) {
        return Ok(());
    }
    let (t, m) = pair_digests(known, text, mmproj)?;
    for ((key, want), (what, got)) in wants.iter().zip([("text file", t), ("mmproj", m)]) {
        if let Some(want) = want.as_ref().filter(|w| **w != got.sha256) {
            return Err(Error::Integrity {
                path: lora.display().to_string(),
                msg: format!(
                    "this adapter was trained over a base whose {what} has sha256 {want} \
                     ({key}); {} has sha256 {}: pass the pair it was trained on",
                    got.path, got.sha256
                ),
            });
        }
    }
    Ok(())
}
