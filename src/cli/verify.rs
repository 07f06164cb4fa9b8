//! `litevla verify`: exit 0 only for a PASS release record whose hashes match the files.

use crate::release::verify;
use anyhow::{Context, Result};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    /// The release record (release.json) `litevla validate` wrote.
    #[arg(long = "release", value_name = "FILE")]
    pub record: PathBuf,
    /// The text GGUF to check (default: the record's file, beside the record, else at the
    /// path it was validated under).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// The mmproj to check (default: the record's file, beside --model, beside the record,
    /// else at the path it was validated under).
    #[arg(long)]
    pub mmproj: Option<PathBuf>,
    /// The LoRA adapter GGUF to check, for a record of a base + adapter (default: the record's
    /// file, beside --model, beside the record, else at the path it was validated under).
    #[arg(long)]
    pub lora: Option<PathBuf>,
    /// Require a valid ed25519 signature (FILE.sig) under this public key (PEM).
    #[arg(long)]
    pub public_key: Option<PathBuf>,
}

pub fn run(a: VerifyArgs) -> Result<ExitCode> {
    let v = match verify(
        &a.record,
        a.model.as_deref(),
        a.mmproj.as_deref(),
        a.lora.as_deref(),
        a.public_key.as_deref(),
    ) {
        Ok(v) => v,
        // The judged "no": a FAIL record, files it does not cover, a bad signature.
        Err(e @ crate::Error::Integrity { .. }) => {
            eprintln!("FAIL: verify {}: {e}", a.record.display());
            return Ok(ExitCode::from(super::exit::FAIL));
        }
        Err(e) => return Err(e).with_context(|| format!("verify {}", a.record.display())),
    };
    let signed = if a.public_key.is_some() {
        ", signature valid"
    } else {
        ""
    };
    println!(
        "PASS{signed}: {} ({} bytes, sha256 {}) and {} ({} bytes, sha256 {}) are the files {} judged",
        v.text.path,
        v.text.bytes,
        v.text.sha256,
        v.mmproj.path,
        v.mmproj.bytes,
        v.mmproj.sha256,
        a.record.display()
    );
    if let Some(l) = &v.lora {
        println!(
            "  with the LoRA adapter {} ({} bytes, sha256 {})",
            l.path, l.bytes, l.sha256
        );
    }
    Ok(ExitCode::SUCCESS)
}
