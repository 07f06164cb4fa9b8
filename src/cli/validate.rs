//! `litevla validate`: the action-drift gate between an FP32 reference and a candidate.
//! Exit code 0 pass, 1 fail, 2 could not run; a report is written in every case.

use super::policy_args::EngineArgs;
use crate::data::{Dataset, Split};
use crate::runtime::{EngineOptions, PolicySpec};
use crate::validate::sensitivity::GroupBy;
use crate::validate::{
    frames, release_record, validate, write_report, Judged, Report, Specs, Thresholds, ValFrame,
};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

mod sensitivity;

#[derive(Debug, Args)]
pub struct ValidateArgs {
    /// The FP32 reference: a (merged) checkpoint folder or hub id, or a GGUF.
    #[arg(long)]
    pub reference: String,
    /// A PEFT adapter applied to the reference checkpoint.
    #[arg(long)]
    pub reference_adapter: Option<PathBuf>,
    /// Also report the candidate against this full-precision model (the paper route's FP32
    /// merged checkpoint), when the reference is another: e.g. a quantized-base adapter judged
    /// against its dequantized base, and shown against FP32. Not judged.
    #[arg(long, value_name = "CKPT")]
    pub reference_fp32: Option<String>,
    /// The candidate: an exported text GGUF (or any policy `--reference` accepts).
    #[arg(long, required_unless_present = "sensitivity")]
    pub candidate: Option<String>,
    /// The candidate's mmproj (default: the one export wrote beside it); with
    /// `--sensitivity`, the F32 file's.
    #[arg(long)]
    pub mmproj: Option<PathBuf>,
    /// An F32 GGUF of the same model, for stage attribution (conversion vs quantization).
    /// Default: `NAME-f32.gguf` beside the candidate, when it exists and is not the candidate.
    /// With `--sensitivity`: the quantizer's input (required; its mmproj beside it).
    #[arg(long, required_if_eq("sensitivity", "true"))]
    pub f32: Option<PathBuf>,
    /// Quantize one tensor at a time (the rest F32), rank the tensors by the drift each
    /// causes, and write the `--tensor-type` overrides that bring a Q4_K_M export under the
    /// thresholds at the smallest size (overrides.txt, sensitivity.md/json, the GGUF pair).
    #[arg(long, conflicts_with_all = ["candidate", "lora"])]
    pub sensitivity: bool,
    /// With `--sensitivity`: the type of every tensor in the sweep and in the base the
    /// promotions start from (q2_k, q4_k, ...); default: its type in llama.cpp's Q4_K_M mix.
    #[arg(long = "type", requires = "sensitivity")]
    pub group_type: Option<String>,
    /// With `--sensitivity`: quantize one tensor at a time, or one layer's tensors together
    /// (a sixth of the passes on SmolVLM-256M: 45 groups instead of 285).
    #[arg(long, value_enum, default_value = "tensor", requires = "sensitivity")]
    pub group_by: GroupBy,
    /// With `--sensitivity`: quantize the text file with this importance matrix (`litevla
    /// calibrate`) in every run, so the search starts from the calibrated Q4_K_M.
    #[arg(long, requires = "sensitivity")]
    pub imatrix: Option<PathBuf>,
    /// Skip stage attribution even when an F32 GGUF is beside the candidate.
    #[arg(long)]
    pub no_f32: bool,
    /// Dataset with the held-out frames.
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_enum, default_value = "val")]
    pub split: SplitArg,
    /// Use every N-th frame of the split.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// At most this many frames (0: all).
    #[arg(long, default_value_t = 0)]
    pub max_frames: usize,
    /// Thresholds file (TOML: max_disagreement, [max_abs_error], max_extra_refusals), or a
    /// recipe whose `[validate]` table holds them.
    #[arg(long)]
    pub thresholds: Option<PathBuf>,
    /// Largest fraction of frames whose action tokens may differ.
    #[arg(long)]
    pub max_disagreement: Option<f64>,
    /// Largest p99 error of one dimension, `DIM=VALUE` in its unit (repeatable).
    #[arg(long)]
    pub max_abs_error: Vec<String>,
    /// Report folder (report.json, report.md, report.html, charts, worst frames, and on every verdict
    /// release.json, the record binding it to the candidate's bytes); default
    /// reports/validate, or reports/sensitivity with `--sensitivity`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Sign release.json with this ed25519 private key (PKCS#8 PEM, e.g. from `litevla
    /// release keygen`): writes release.json.sig.
    #[arg(long, conflicts_with = "sensitivity")]
    pub sign_key: Option<PathBuf>,
    #[command(flatten)]
    pub engine: EngineArgs,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SplitArg {
    Train,
    Val,
}

impl From<SplitArg> for Split {
    fn from(s: SplitArg) -> Split {
        match s {
            SplitArg::Train => Split::Train,
            SplitArg::Val => Split::Val,
        }
    }
}

fn thresholds(a: &ValidateArgs) -> anyhow::Result<Thresholds> {
    let mut t = match &a.thresholds {
        Some(p) => Thresholds::load(p)?,
        None => Thresholds::default(),
    };
    if let Some(p) = a.max_disagreement {
        t.max_disagreement = p;
    }
    for spec in &a.max_abs_error {
        t.set_abs_error(spec)?;
    }
    t.validate().map_err(anyhow::Error::msg)?;
    Ok(t)
}

/// The F32 GGUF to attribute stages with, if any.
fn f32_path(a: &ValidateArgs) -> Option<PathBuf> {
    if a.no_f32 {
        return None;
    }
    if let Some(p) = &a.f32 {
        return Some(p.clone());
    }
    let cand = Path::new(a.candidate.as_deref()?);
    cand.extension()
        .filter(|e| e.eq_ignore_ascii_case("gguf"))?;
    let base = crate::artifact::export_name(cand);
    let f = cand.with_file_name(format!("{base}-f32.gguf"));
    (f.is_file() && f != cand).then_some(f)
}

pub fn run(a: ValidateArgs) -> anyhow::Result<ExitCode> {
    let t = thresholds(&a)?;
    let split: Split = a.split.into();
    if a.sensitivity {
        return sensitivity::run(&a, t, split);
    }
    let out = a.out.clone().unwrap_or_else(|| "reports/validate".into());
    let candidate = a.candidate.clone().expect("clap requires --candidate");
    let data = a.data.display().to_string();
    match gate(&a, &candidate, &t, split) {
        Ok((report, decisions, record, key)) => {
            write_report(
                &out,
                &report,
                Some((decisions.0.as_slice(), decisions.1.as_slice())),
            )?;
            print_summary(&report, &out);
            match record {
                Some(record) => {
                    let (path, sig) = crate::release::write(&record, &out, key.as_ref())?;
                    println!("release record: {}", path.display());
                    if let Some(s) = sig {
                        println!("signature: {}", s.display());
                    }
                }
                None => {
                    crate::release::clear(&out)?;
                    println!("no release record: the candidate is a checkpoint, not a GGUF pair");
                }
            }
            Ok(if report.verdict.pass {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(super::exit::FAIL)
            })
        }
        Err(e) => {
            let msg = format!("{e:#}");
            let report =
                Report::could_not_run(&a.reference, &candidate, (&data, split), &t, msg.clone());
            write_report(&out, &report, None)?;
            crate::release::clear(&out)?;
            eprintln!("error: validation could not run: {msg}");
            eprintln!("report: {}", out.join("report.md").display());
            Ok(ExitCode::from(super::exit::COULD_NOT_RUN))
        }
    }
}

/// The held-out frames, and a progress bar called `what` counting `unit`s (frames until the
/// caller sets another length), drawn with `template`.
fn frames_and_bar(
    a: &ValidateArgs,
    split: Split,
    (what, unit): (&str, &str),
    template: &str,
) -> anyhow::Result<(Vec<ValFrame>, ProgressBar)> {
    let ds = Dataset::open(&a.data)?;
    let frames = frames(&ds, split, a.stride, a.max_frames)?;
    let bar = crate::progress::bar(frames.len() as u64, what, unit)
        .with_style(ProgressStyle::with_template(template).expect("static template"));
    Ok((frames, bar))
}

/// A verdict: the report, both policies' decisions, the release record (GGUF candidates only),
/// the signing key.
type Gated = (
    Report,
    crate::validate::Pair,
    Option<crate::release::ReleaseRecord>,
    Option<ed25519_dalek::SigningKey>,
);

fn gate(a: &ValidateArgs, candidate: &str, t: &Thresholds, split: Split) -> anyhow::Result<Gated> {
    // A bad key fails before any frame is run.
    let key = a
        .sign_key
        .as_deref()
        .map(crate::release::sign::load_signing_key)
        .transpose()?;
    // `--lora` is the candidate's: the reference is what it was trained to compute (candle on
    // the dequantized base + the PEFT adapter), and an F32 file of the base is another model.
    let candidate_engine = a.engine.options();
    let engine = EngineOptions {
        lora: None,
        ..candidate_engine.clone()
    };
    let spec = |model: String, adapter: Option<PathBuf>, mmproj: Option<PathBuf>| PolicySpec {
        model,
        adapter,
        mmproj,
        engine: engine.clone(),
        ..Default::default()
    };
    let mut candidate = spec(candidate.to_string(), None, a.mmproj.clone());
    candidate.engine = candidate_engine;
    let f32_gguf = match candidate.engine.lora {
        None => f32_path(a).map(|p| spec(p.display().to_string(), None, None)),
        Some(_) => None,
    };
    let specs = Specs {
        reference: spec(a.reference.clone(), a.reference_adapter.clone(), None),
        candidate,
        f32_gguf,
        fp32: a.reference_fp32.clone().map(|m| spec(m, None, None)),
    };
    let (frames, bar) = frames_and_bar(
        a,
        split,
        ("validate", "frames"),
        "validate {bar:40} {pos}/{len} frames {elapsed} (eta {eta})",
    )?;
    let data = a.data.display().to_string();
    let out = validate(
        &specs,
        &frames,
        t,
        (&data, split),
        &bar,
        &mut Default::default(),
    )?;
    bar.finish_and_clear();
    let judged = Judged {
        frames: &frames,
        data: &a.data,
        stride: a.stride,
        max_frames: a.max_frames,
    };
    // A record binds a verdict to the GGUF pair that ships; a checkpoint candidate has none.
    let record = if specs.candidate.is_gguf() {
        Some(release_record(&out.0, &specs, &judged)?)
    } else {
        None
    };
    Ok((out.0, out.1, record, key))
}

fn print_summary(r: &Report, out: &Path) {
    let d = &r.drift;
    println!(
        "{} vs {}: {} frames, token agreement {:.2} %",
        r.candidate,
        r.reference,
        r.frames,
        100.0 * d.token_agreement
    );
    for dim in &d.dims {
        println!(
            "  {:<10} mean {:.4} p99 {:.4} max {:.4} {} ({:.2} / {:.2} / {:.2} bins)",
            dim.name,
            dim.mean_abs,
            dim.p99_abs,
            dim.max_abs,
            dim.unit,
            dim.mean_bins,
            dim.p99_bins,
            dim.max_bins
        );
    }
    if let (Some(c), Some(q)) = (&r.conversion, &r.quantization) {
        println!(
            "  stages: conversion agreement {:.2} %, quantization agreement {:.2} %",
            100.0 * c.token_agreement,
            100.0 * q.token_agreement
        );
    }
    if let Some(f) = &r.full_precision {
        println!(
            "  against full precision ({}): token agreement {:.2} %",
            f.a,
            100.0 * f.token_agreement
        );
    }
    for q in &r.quality {
        println!(
            "  vs demonstrations: {:<40} token acc {:.3}, MAE {:.4} m/s {:.4} rad/s, {} refusals",
            q.name, q.token_accuracy, q.mae[0], q.mae[1], q.refusals
        );
    }
    if r.verdict.pass {
        println!("PASS");
    } else {
        println!("FAIL");
        for f in &r.verdict.failures {
            println!("  - {f}");
        }
    }
    println!("report: {}", out.join("report.md").display());
}
