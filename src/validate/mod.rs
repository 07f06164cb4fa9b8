//! The action-drift gate: run a reference and a candidate policy on the same held-out frames
//! and measure how differently they drive, next to how well each drives, against thresholds.

pub mod fidelity;
mod release;
mod report;
pub mod sensitivity;

pub use crate::thresholds::Thresholds;
pub use release::{release_record, Judged};
pub use report::write_report;

use crate::action::{Action, ActionCodec, ActionContract, DIMS};
use crate::data::{Dataset, Split};
use crate::policy::{Decision, Policy};
use crate::runtime::{open_policy, PolicySpec};
use crate::{Error, Result};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// One held-out frame with its demonstrated action.
#[derive(Debug, Clone)]
pub struct ValFrame {
    pub image: PathBuf,
    pub instruction: String,
    pub truth: Action,
}

/// The frames of `split`, every `stride`-th one (1 = all), at most `max` (0 = no limit).
pub fn frames(ds: &Dataset, split: Split, stride: usize, max: usize) -> Result<Vec<ValFrame>> {
    let mut out = Vec::new();
    for (i, row) in ds.rows(split)?.enumerate() {
        let row = row?;
        if i % stride.max(1) != 0 {
            continue;
        }
        out.push(ValFrame {
            image: ds.image_path(&row),
            instruction: row.record.instruction.clone(),
            truth: row.record.action,
        });
        if max > 0 && out.len() == max {
            break;
        }
    }
    if out.is_empty() {
        return Err(Error::Dataset {
            location: ds.root().display().to_string(),
            msg: format!("the {split:?} split has no frames to validate on"),
        });
    }
    Ok(out)
}

/// Difference statistics of one dimension between two policies.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DimDrift {
    pub name: String,
    pub unit: String,
    pub mean_abs: f64,
    pub p99_abs: f64,
    pub max_abs: f64,
    /// The same in codec steps (bins; the text codec's last decimal).
    pub mean_bins: f64,
    pub p99_bins: f64,
    pub max_bins: f64,
    /// Frames by distance in codec steps: 0, 1, .., 7, and 8 or more.
    pub bin_histogram: Vec<u64>,
}

/// How differently policy `b` acts from policy `a` on the same frames.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Drift {
    pub a: String,
    pub b: String,
    pub frames: usize,
    /// Fraction of frames whose generated action tokens are identical.
    pub token_agreement: f64,
    pub dims: Vec<DimDrift>,
}

const HIST_BUCKETS: usize = 9;

/// Decisions of two policies on the same frames, compared.
pub fn drift(a: (&str, &[Decision]), b: (&str, &[Decision]), codec: &dyn ActionCodec) -> Drift {
    let res = codec.contract().resolution();
    let n = a.1.len().min(b.1.len());
    let agree = (0..n).filter(|&i| a.1[i].tokens == b.1[i].tokens).count();
    let dims = (0..DIMS)
        .map(|d| {
            let mut err: Vec<f64> = (0..n)
                .map(|i| (a.1[i].action.to_array()[d] - b.1[i].action.to_array()[d]).abs() as f64)
                .collect();
            err.sort_by(f64::total_cmp);
            let step = res[d] as f64;
            let mut hist = vec![0u64; HIST_BUCKETS];
            for e in &err {
                // Decoded values sit on the codec's grid; round off float noise.
                let k = ((e / step) + 1e-3).floor() as usize;
                hist[k.min(HIST_BUCKETS - 1)] += 1;
            }
            let mean = err.iter().sum::<f64>() / n.max(1) as f64;
            let p99 = crate::stats::nearest_rank(&err, 0.99);
            let max = err.last().copied().unwrap_or(0.0);
            DimDrift {
                name: Action::NAMES[d].into(),
                unit: Action::UNITS[d].into(),
                mean_abs: mean,
                p99_abs: p99,
                max_abs: max,
                mean_bins: mean / step,
                p99_bins: p99 / step,
                max_bins: max / step,
                bin_histogram: hist,
            }
        })
        .collect();
    Drift {
        a: a.0.into(),
        b: b.0.into(),
        frames: n,
        token_agreement: agree as f64 / n.max(1) as f64,
        dims,
    }
}

/// How well one policy matches the demonstrations.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Quality {
    pub name: String,
    /// Fraction of frames whose action tokens all equal the demonstration's.
    pub action_accuracy: f64,
    /// Fraction of action tokens (end token excluded) equal to the demonstration's.
    pub token_accuracy: f64,
    /// Mean absolute error against the demonstrated action, per dimension.
    pub mae: [f64; DIMS],
    pub refusals: usize,
}

pub fn quality(
    name: &str,
    decisions: &[Decision],
    frames: &[ValFrame],
    codec: &dyn ActionCodec,
) -> Quality {
    let (mut exact, mut hit, mut count) = (0usize, 0usize, 0usize);
    let mut mae = [0.0f64; DIMS];
    for (dec, f) in decisions.iter().zip(frames) {
        let want = codec.encode(f.truth);
        let body = &want[..want.len() - 1];
        let all_match = dec.refused.is_none() && dec.tokens.get(..body.len()) == Some(body);
        exact += all_match as usize;
        for (p, &t) in body.iter().enumerate() {
            hit += (dec.tokens.get(p) == Some(&t)) as usize;
            count += 1;
        }
        let (a, t) = (dec.action.to_array(), f.truth.to_array());
        for d in 0..DIMS {
            mae[d] += (a[d] - t[d]).abs() as f64;
        }
    }
    let n = decisions.len().max(1) as f64;
    Quality {
        name: name.into(),
        action_accuracy: exact as f64 / n,
        token_accuracy: hit as f64 / count.max(1) as f64,
        mae: mae.map(|m| m / n),
        refusals: decisions.iter().filter(|d| d.refused.is_some()).count(),
    }
}

/// Every policy's answer on every frame, with the image loaded once per frame.
pub fn run_policies(
    policies: &mut [(&str, &mut dyn Policy)],
    frames: &[ValFrame],
    bar: &ProgressBar,
) -> Result<Vec<Vec<Decision>>> {
    let mut out: Vec<Vec<Decision>> = policies.iter().map(|_| Vec::new()).collect();
    if policies.is_empty() {
        return Ok(out);
    }
    bar.set_length(frames.len() as u64);
    each_frame(frames, |img, f, _| {
        for ((name, p), decs) in policies.iter_mut().zip(out.iter_mut()) {
            let d = p
                .act(img, &f.instruction)
                .map_err(|e| Error::Invalid(format!("{name} on {}: {e}", f.image.display())))?;
            decs.push(d);
        }
        bar.inc(1);
        Ok(())
    })?;
    Ok(out)
}

/// `f(image, frame, index)` for each frame, its image loaded once.
pub(crate) fn each_frame<T>(
    frames: &[ValFrame],
    mut f: impl FnMut(&image::RgbImage, &ValFrame, usize) -> Result<T>,
) -> Result<Vec<T>> {
    frames
        .iter()
        .enumerate()
        .map(|(i, v)| f(&crate::model::image::load_frame(&v.image)?, v, i))
        .collect()
}

/// The gate's answer.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Verdict {
    pub pass: bool,
    /// Every threshold that failed, in words.
    pub failures: Vec<String>,
}

pub fn verdict(d: &Drift, reference: &Quality, candidate: &Quality, t: &Thresholds) -> Verdict {
    let mut failures = Vec::new();
    let disagreement = 1.0 - d.token_agreement;
    if disagreement > t.max_disagreement {
        failures.push(format!(
            "{:.1} % of frames act differently from the reference (limit {:.1} %)",
            100.0 * disagreement,
            100.0 * t.max_disagreement
        ));
    }
    for dim in &d.dims {
        if let Some(&lim) = t.max_abs_error.get(&dim.name) {
            if dim.p99_abs > lim {
                failures.push(format!(
                    "{} p99 error {:.4} {} exceeds {lim} {}",
                    dim.name, dim.p99_abs, dim.unit, dim.unit
                ));
            }
        }
    }
    let extra =
        candidate.refusals.saturating_sub(reference.refusals) as f64 / d.frames.max(1) as f64;
    if extra > t.max_extra_refusals {
        failures.push(format!(
            "the candidate refuses {} frames the reference does not ({:.1} %, limit {:.1} %)",
            candidate.refusals.saturating_sub(reference.refusals),
            100.0 * extra,
            100.0 * t.max_extra_refusals
        ));
    }
    Verdict {
        pass: failures.is_empty(),
        failures,
    }
}

/// A frame where the candidate strays furthest, for the report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct WorstFrame {
    pub image: PathBuf,
    /// The copy in the report folder.
    pub copy: String,
    pub instruction: String,
    pub truth: Action,
    pub reference: Action,
    pub candidate: Action,
    pub reference_tokens: Vec<u32>,
    pub candidate_tokens: Vec<u32>,
    /// Sum over dimensions of the difference in codec steps.
    pub distance_bins: f64,
}

/// The `k` frames with the largest reference/candidate distance (non-zero only).
pub fn worst_frames(
    reference: &[Decision],
    candidate: &[Decision],
    frames: &[ValFrame],
    codec: &dyn ActionCodec,
    k: usize,
) -> Vec<WorstFrame> {
    let res = codec.contract().resolution();
    let mut scored: Vec<(f64, usize)> = (0..frames.len().min(reference.len()).min(candidate.len()))
        .map(|i| {
            let (a, b) = (
                reference[i].action.to_array(),
                candidate[i].action.to_array(),
            );
            let dist = (0..DIMS)
                .map(|d| ((a[d] - b[d]).abs() / res[d]) as f64)
                .sum::<f64>();
            (dist, i)
        })
        .filter(|&(d, i)| d > 1e-6 || reference[i].tokens != candidate[i].tokens)
        .collect();
    scored.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
    scored
        .into_iter()
        .take(k)
        .enumerate()
        .map(|(rank, (dist, i))| WorstFrame {
            image: frames[i].image.clone(),
            copy: format!(
                "worst/{rank:02}_{}",
                frames[i]
                    .image
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            ),
            instruction: frames[i].instruction.clone(),
            truth: frames[i].truth,
            reference: reference[i].action,
            candidate: candidate[i].action,
            reference_tokens: reference[i].tokens.clone(),
            candidate_tokens: candidate[i].tokens.clone(),
            distance_bins: dist,
        })
        .collect()
}

/// Everything `litevla validate` found.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Report {
    pub tool_version: String,
    pub reference: String,
    pub candidate: String,
    pub data: String,
    pub split: String,
    pub frames: usize,
    pub thresholds: Thresholds,
    /// sha256 of the action contract both policies use (its canonical JSON); none when
    /// validation could not run.
    pub contract_sha256: Option<String>,
    /// Reference against candidate: what the gate judges.
    pub drift: Drift,
    /// Stage attribution, when an F32 GGUF of the same model was given: reference against
    /// it (conversion and preprocessing error, should be zero) and it against the candidate
    /// (quantization error).
    pub conversion: Option<Drift>,
    pub quantization: Option<Drift>,
    /// The candidate against the paper route's FP32 merged model (`--reference-fp32`), when the
    /// gate's reference is another (a dequantized base + adapter): how far from full precision.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub full_precision: Option<Drift>,
    /// Each policy against the demonstrations.
    pub quality: Vec<Quality>,
    pub worst: Vec<WorstFrame>,
    pub verdict: Verdict,
    /// Set when validation could not run (exit code 2); the other fields are then empty.
    pub error: Option<String>,
}

impl Report {
    /// The report of a validation that could not run (a policy failed to load, e.g. its
    /// action contract differs): exit code 2, with the reason.
    pub fn could_not_run(
        reference: &str,
        candidate: &str,
        data: (&str, Split),
        thresholds: &Thresholds,
        error: String,
    ) -> Self {
        Report {
            tool_version: env!("CARGO_PKG_VERSION").into(),
            reference: reference.into(),
            candidate: candidate.into(),
            data: data.0.into(),
            split: format!("{:?}", data.1).to_lowercase(),
            frames: 0,
            thresholds: thresholds.clone(),
            contract_sha256: None,
            drift: Drift::default(),
            conversion: None,
            quantization: None,
            full_precision: None,
            quality: Vec::new(),
            worst: Vec::new(),
            verdict: Verdict {
                pass: false,
                failures: vec![error.clone()],
            },
            error: Some(error),
        }
    }
}

/// Opens `spec` through [`open_policy`] with its action contract; given `reference`, the
/// contract must equal that one (else nothing could be compared).
pub fn open_checked(
    spec: &PolicySpec,
    reference: Option<&ActionContract>,
) -> Result<(Box<dyn Policy + Send>, ActionContract)> {
    let p =
        open_policy(spec).map_err(|e| Error::Invalid(format!("loading {}: {e}", spec.model)))?;
    let c = p
        .contract()
        .cloned()
        .ok_or_else(|| Error::Contract(format!("{} has no action contract", spec.model)))?;
    if let Some(r) = reference {
        r.ensure_same(&c, &spec.model)?;
    }
    Ok((p, c))
}

/// What one validation runs, each loaded through [`open_policy`].
pub struct Specs {
    pub reference: PolicySpec,
    pub candidate: PolicySpec,
    /// The F32 GGUF of the same model, for stage attribution.
    pub f32_gguf: Option<PolicySpec>,
    /// A full-precision model to report the candidate against too (not judged).
    pub fp32: Option<PolicySpec>,
}

/// The reference's and the candidate's decisions, frame by frame.
pub type Pair = (Vec<Decision>, Vec<Decision>);

/// Answers already computed on one frame list, by policy (the whole spec, so another mmproj,
/// adapter or engine setting is another policy): validations of several candidates against one
/// reference (the demo's three exports) run the reference and the F32 GGUF once. Only valid
/// for the frames it was filled on.
pub type Answers = std::collections::HashMap<String, Vec<Decision>>;

/// Loads the policies (every one must use the reference's action contract, else nothing is
/// compared), runs on `frames` those `answers` does not already hold (and adds them), and
/// judges the candidate; also returns the decisions.
pub fn validate(
    specs: &Specs,
    frames: &[ValFrame],
    thresholds: &Thresholds,
    data: (&str, Split),
    bar: &ProgressBar,
    answers: &mut Answers,
) -> Result<(Report, Pair)> {
    let (reference, contract) = open_checked(&specs.reference, None)?;
    let mut policies = vec![reference];
    let all: Vec<&PolicySpec> = [&specs.reference, &specs.candidate]
        .into_iter()
        .chain(&specs.f32_gguf)
        .chain(&specs.fp32)
        .collect();
    for s in &all[1..] {
        policies.push(open_checked(s, Some(&contract))?.0);
    }
    let names: Vec<&str> = all.iter().map(|s| s.model.as_str()).collect();
    let codec = contract.codec()?;
    let codec = codec.as_ref();
    let (rn, cn) = (names[0].to_string(), names[1].to_string());
    let fname = specs.f32_gguf.as_ref().map(|s| s.model.clone());
    let keys: Vec<String> = all.iter().map(|s| format!("{s:?}")).collect();
    let known = |k: &String| answers.get(k).is_some_and(|d| d.len() == frames.len());
    let (mut list, run): (Vec<(&str, &mut dyn Policy)>, Vec<&String>) = names
        .iter()
        .copied()
        .zip(policies.iter_mut().map(|p| p.as_mut() as &mut dyn Policy))
        .zip(&keys)
        .filter(|(_, k)| !known(k))
        .unzip();
    let fresh = run_policies(&mut list, frames, bar)?;
    drop(list);
    answers.extend(run.into_iter().cloned().zip(fresh));
    let mut decisions: Vec<Vec<Decision>> = keys.iter().map(|k| answers[k].clone()).collect();
    let (r, c) = (&decisions[0], &decisions[1]);
    let d = drift((&rn, r), (&cn, c), codec);
    let mut quality_rows = vec![
        quality(&rn, r, frames, codec),
        quality(&cn, c, frames, codec),
    ];
    let (conversion, quantization) = match (&fname, decisions.get(2)) {
        (Some(f), Some(fd)) => {
            quality_rows.push(quality(f, fd, frames, codec));
            (
                Some(drift((&rn, r), (f, fd), codec)),
                Some(drift((f, fd), (&cn, c), codec)),
            )
        }
        _ => (None, None),
    };
    let full_precision = specs.fp32.as_ref().map(|fp| {
        let fd = decisions.last().expect("the fp32 model's decisions");
        quality_rows.push(quality(&fp.model, fd, frames, codec));
        drift((&fp.model, fd), (&cn, c), codec)
    });
    let verdict = verdict(&d, &quality_rows[0], &quality_rows[1], thresholds);
    let report = Report {
        tool_version: env!("CARGO_PKG_VERSION").into(),
        reference: rn,
        candidate: cn,
        data: data.0.into(),
        split: format!("{:?}", data.1).to_lowercase(),
        frames: frames.len(),
        thresholds: thresholds.clone(),
        contract_sha256: Some(crate::artifact::sha256_hex(contract.to_json().as_bytes())),
        drift: d,
        conversion,
        quantization,
        full_precision,
        quality: quality_rows,
        worst: worst_frames(r, c, frames, codec, 8),
        verdict,
        error: None,
    };
    decisions.truncate(2);
    let c = decisions.pop().expect("candidate");
    let r = decisions.pop().expect("reference");
    Ok((report, (r, c)))
}

#[cfg(test)]
mod tests;
