//! `litevla validate --sensitivity`: the per-tensor quantization sweep and the `--tensor-type`
//! overrides it recommends. Exit code 0 when a candidate passes, 1 when none does, 2 when the
//! sweep could not run.

use super::{frames_and_bar, ValidateArgs};
use crate::data::Split;
use crate::export::TensorOverride;
use crate::runtime::PolicySpec;
use crate::validate::sensitivity::{
    reproduce_command, sensitivity, write_sensitivity, Sensitivity, SensitivityOptions,
};
use crate::validate::Thresholds;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

pub fn run(a: &ValidateArgs, t: Thresholds, split: Split) -> anyhow::Result<ExitCode> {
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("reports/sensitivity"));
    match sweep(a, t, split, &out) {
        Ok(s) => {
            write_sensitivity(&out, &s)?;
            print_summary(&s, &out);
            Ok(if s.recommended.is_some() {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(crate::cli::exit::FAIL)
            })
        }
        Err(e) => {
            eprintln!("error: the sensitivity sweep could not run: {e:#}");
            Ok(ExitCode::from(crate::cli::exit::COULD_NOT_RUN))
        }
    }
}

fn sweep(a: &ValidateArgs, t: Thresholds, split: Split, out: &Path) -> anyhow::Result<Sensitivity> {
    if let Some(ty) = &a.group_type {
        // Named now rather than after the reference pass.
        format!(".*={ty}")
            .parse::<TensorOverride>()
            .map_err(|e| anyhow::anyhow!("--type {ty}: {e}"))?;
    }
    let f32_text = a
        .f32
        .clone()
        .expect("clap requires --f32 with --sensitivity");
    let engine = a.engine.options();
    let f32_mmproj = PolicySpec {
        model: f32_text.display().to_string(),
        mmproj: a.mmproj.clone(),
        ..Default::default()
    }
    .mmproj_path()?;
    let opts = SensitivityOptions {
        reference: PolicySpec {
            model: a.reference.clone(),
            adapter: a.reference_adapter.clone(),
            engine: engine.clone(),
            ..Default::default()
        },
        f32_text,
        f32_mmproj,
        group_type: a.group_type.clone(),
        group_by: a.group_by,
        thresholds: t,
        engine,
        out: out.to_path_buf(),
        imatrix: a
            .imatrix
            .as_ref()
            .map(|p| crate::calibrate::Imatrix::read(p)?.importance(p, &p.display().to_string()))
            .transpose()?,
    };
    let (frames, bar) = frames_and_bar(
        a,
        split,
        ("sensitivity", a.group_by.plural()),
        &format!(
            "sensitivity {{bar:40}} {{pos}}/{{len}} {} {{elapsed}} (eta {{eta}}) {{msg}}",
            a.group_by.plural()
        ),
    )?;
    let data = a.data.display().to_string();
    let s = sensitivity(&opts, &frames, (&data, split), &bar);
    bar.finish_and_clear();
    Ok(s?)
}

fn print_summary(s: &Sensitivity, out: &Path) {
    println!(
        "{} {} swept on {} frames ({} base); most sensitive:",
        s.groups.len(),
        s.group_by.plural(),
        s.frames,
        s.group_type
    );
    for g in s.groups.iter().take(5) {
        println!(
            "  {:<28} {:<5} disagreement {:5.1} %, mean KL {:.3e}, p99 {:.4} m/s {:.4} rad/s",
            g.group,
            g.types(),
            100.0 * g.moved.disagreement,
            g.moved.mean_kl,
            g.moved.p99_abs[0],
            g.moved.p99_abs[1]
        );
    }
    for c in s.files.iter().chain(&s.search) {
        println!(
            "  {:<24} {:8.2} MiB, disagreement {:5.1} %, mean KL {:.3e}, p99 {:.4} / {:.4}: {}",
            c.name,
            c.bytes() as f64 / (1u64 << 20) as f64,
            100.0 * c.moved.disagreement,
            c.moved.mean_kl,
            c.moved.p99_abs[0],
            c.moved.p99_abs[1],
            if c.pass { "pass" } else { "fail" }
        );
    }
    match &s.recommended {
        Some(r) => {
            println!(
                "recommended: {} ({} overrides): {}",
                r.name,
                r.overrides.len(),
                s.outputs.join(", ")
            );
            println!("reproduce: {}", reproduce_command(s, out));
        }
        None => println!("no candidate passed the thresholds"),
    }
    println!("report: {}", out.join("sensitivity.md").display());
}
