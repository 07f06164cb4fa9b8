//! The release record of one validation: the verdict bound to the bytes it judged.

use super::{Report, Specs, ValFrame};
use crate::artifact::{hash_path, FileDigest};
use crate::data::{FRAMES_FILE, MANIFEST_FILE, SPLITS_FILE};
use crate::release::record::SCHEMA_VERSION;
use crate::release::{
    record::ReferenceAdapter, DataRef, Figures, ReferenceRef, ReleaseRecord, Verdict,
};
use crate::{Error, Result};
use std::path::Path;

/// What was judged besides the policies: the frames and how they were chosen.
pub struct Judged<'a> {
    pub frames: &'a [ValFrame],
    pub data: &'a Path,
    pub stride: usize,
    pub max_frames: usize,
}

/// sha256 of a reference given as a path, or as a Hub id (its resolved snapshot folder).
fn hash_model(model: &str) -> Result<String> {
    let p = Path::new(model);
    if p.exists() {
        return hash_path(p);
    }
    hash_path(&crate::model::hub::resolve(model)?.dir)
}

/// The record of `report` (a verdict, not a could-not-run): the candidate pair's digests,
/// the contract, thresholds, data and reference, and the headline figures.
pub fn release_record(report: &Report, specs: &Specs, judged: &Judged) -> Result<ReleaseRecord> {
    let text = Path::new(&specs.candidate.model);
    let contract_sha256 = report.contract_sha256.clone().ok_or_else(|| {
        Error::Invalid("a release record needs the action contract the gate used".into())
    })?;
    let files = [MANIFEST_FILE, SPLITS_FILE, FRAMES_FILE]
        .iter()
        .map(|f| Ok((f.to_string(), hash_path(&judged.data.join(f))?)))
        .collect::<Result<_>>()?;
    let per_dim = |v: fn(&super::DimDrift) -> f64| {
        report
            .drift
            .dims
            .iter()
            .map(|d| (d.name.clone(), v(d)))
            .collect()
    };
    let refusals = |i: usize| report.quality.get(i).map_or(0, |q| q.refusals);
    let reference = &specs.reference;
    Ok(ReleaseRecord {
        schema_version: SCHEMA_VERSION,
        tool: format!("litevla {}", env!("CARGO_PKG_VERSION")),
        verdict: if report.verdict.pass {
            Verdict::Pass
        } else {
            Verdict::Fail
        },
        failures: report.verdict.failures.clone(),
        text: FileDigest::of(text)?,
        mmproj: FileDigest::of(&specs.candidate.mmproj_path()?)?,
        lora: specs
            .candidate
            .engine
            .lora
            .as_ref()
            .map(|l| FileDigest::of(&l.path))
            .transpose()?,
        contract_sha256,
        thresholds: serde_json::to_value(&report.thresholds).expect("thresholds serialize"),
        data: DataRef {
            path: judged.data.display().to_string(),
            split: report.split.clone(),
            stride: judged.stride,
            max_frames: judged.max_frames,
            frames: judged.frames.len(),
            files,
            frames_sha256: crate::artifact::frames_sha256(
                judged.data,
                judged.frames.iter().map(|f| f.image.as_path()),
            )?,
        },
        reference: ReferenceRef {
            path: reference.model.clone(),
            sha256: hash_model(&reference.model)?,
            adapter: reference
                .adapter
                .as_ref()
                .map(|a| {
                    Ok::<_, Error>(ReferenceAdapter {
                        path: a.display().to_string(),
                        sha256: hash_path(a)?,
                    })
                })
                .transpose()?,
        },
        figures: Figures {
            token_agreement: report.drift.token_agreement,
            p99_abs: per_dim(|d| d.p99_abs),
            max_abs: per_dim(|d| d.max_abs),
            reference_refusals: refusals(0),
            candidate_refusals: refusals(1),
        },
        imatrix: candidate_imatrix(text)?,
    })
}

/// What the export manifest beside `text` says of its importance matrix, when that manifest
/// describes these very bytes (a manifest of an earlier export says nothing of this file).
fn candidate_imatrix(text: &Path) -> Result<Option<crate::artifact::ImatrixRef>> {
    let Some((_, m)) = crate::artifact::Manifest::beside(text)? else {
        return Ok(None);
    };
    let same = m.text.digest.same_bytes(&FileDigest::of(text)?);
    Ok(if same { m.imatrix } else { None })
}
