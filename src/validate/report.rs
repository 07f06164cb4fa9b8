//! The validation report folder: `report.json` for machines, `report.md` and SVG plots for
//! people, and copies of the worst frames.

use super::{Drift, Report};
use crate::action::DIMS;
use crate::plot::{histogram, scatter, Series};
use crate::policy::Decision;
use crate::{Error, Result};
use std::fmt::Write;
use std::path::Path;

/// Writes the report into `dir` (created if needed); each file atomically. `decisions` are
/// the reference's and the candidate's, for the scatter plots (empty when validation could
/// not run).
pub fn write_report(
    dir: &Path,
    report: &Report,
    decisions: Option<(&[Decision], &[Decision])>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let json = serde_json::to_string_pretty(report).expect("report serializes");
    crate::fsutil::write_atomic(&dir.join("report.json"), json.as_bytes())?;
    crate::fsutil::write_atomic(&dir.join("report.md"), markdown(report).as_bytes())?;
    if report.error.is_some() {
        return Ok(());
    }
    let series: Vec<(&str, Vec<u64>)> = report
        .drift
        .dims
        .iter()
        .map(|d| (d.name.as_str(), d.bin_histogram.clone()))
        .collect();
    let hist = histogram(
        "reference vs candidate: distance in codec steps (last bar: 8 or more)",
        "codec steps",
        0.0,
        1.0,
        &series,
    );
    crate::fsutil::write_atomic(&dir.join("error_histogram.svg"), hist.as_bytes())?;
    if let Some((r, c)) = decisions {
        for (d, name) in crate::action::Action::NAMES.iter().enumerate().take(DIMS) {
            let points = r
                .iter()
                .zip(c)
                .map(|(a, b)| (a.action.to_array()[d] as f64, b.action.to_array()[d] as f64))
                .collect();
            let svg = scatter(
                &format!("{name}: reference vs candidate"),
                &format!("reference {name}"),
                &format!("candidate {name}"),
                &[Series { name, points }],
            );
            crate::fsutil::write_atomic(&dir.join(format!("scatter_{name}.svg")), svg.as_bytes())?;
        }
    }
    if !report.worst.is_empty() {
        std::fs::create_dir_all(dir.join("worst")).map_err(|e| Error::io(dir, e))?;
    }
    for w in &report.worst {
        let bytes = std::fs::read(&w.image).map_err(|e| Error::io(&w.image, e))?;
        crate::fsutil::write_atomic(&dir.join(&w.copy), &bytes)?;
    }
    Ok(())
}

fn drift_table(out: &mut String, d: &Drift) {
    let _ = writeln!(
        out,
        "{} vs {}: {} frames, token agreement {:.2} %\n",
        d.a,
        d.b,
        d.frames,
        100.0 * d.token_agreement
    );
    out.push_str("| dimension | mean abs | p99 abs | max abs | mean bins | p99 bins | max bins |\n|---|---|---|---|---|---|---|\n");
    for dim in &d.dims {
        let _ = writeln!(
            out,
            "| {} ({}) | {:.4} | {:.4} | {:.4} | {:.2} | {:.2} | {:.2} |",
            dim.name,
            dim.unit,
            dim.mean_abs,
            dim.p99_abs,
            dim.max_abs,
            dim.mean_bins,
            dim.p99_bins,
            dim.max_bins
        );
    }
    out.push('\n');
}

fn markdown(r: &Report) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "# Action drift: {} vs {}\n", r.candidate, r.reference);
    if let Some(e) = &r.error {
        let _ = writeln!(out, "**Could not run** (exit code 2): {e}");
        return out;
    }
    let _ = writeln!(
        out,
        "**Verdict: {}**{}\n",
        if r.verdict.pass { "PASS" } else { "FAIL" },
        if r.verdict.failures.is_empty() {
            String::new()
        } else {
            format!(
                "\n\n{}",
                r.verdict
                    .failures
                    .iter()
                    .map(|f| format!("- {f}"))
                    .collect::<Vec<_>>()
                    .join("\n")
            )
        }
    );
    let _ = writeln!(
        out,
        "Data: {} ({} split, {} frames). Thresholds: disagreement <= {:.1} %, p99 error {:?}, extra refusals <= {:.1} %.\n",
        r.data,
        r.split,
        r.frames,
        100.0 * r.thresholds.max_disagreement,
        r.thresholds.max_abs_error,
        100.0 * r.thresholds.max_extra_refusals
    );
    out.push_str("## Drift\n\n");
    drift_table(&mut out, &r.drift);
    if let (Some(c), Some(q)) = (&r.conversion, &r.quantization) {
        out.push_str("## Stage attribution\n\nConversion and preprocessing (should be zero):\n\n");
        drift_table(&mut out, c);
        out.push_str("Quantization:\n\n");
        drift_table(&mut out, q);
    }
    out.push_str("## Against the demonstrations\n\n| policy | action accuracy | token accuracy | MAE linear_x (m/s) | MAE angular_z (rad/s) | refusals |\n|---|---|---|---|---|---|\n");
    for q in &r.quality {
        let _ = writeln!(
            out,
            "| {} | {:.3} | {:.3} | {:.4} | {:.4} | {} |",
            q.name, q.action_accuracy, q.token_accuracy, q.mae[0], q.mae[1], q.refusals
        );
    }
    if !r.worst.is_empty() {
        out.push_str("\n## Worst frames\n\n| frame | instruction | truth | reference | candidate | steps apart |\n|---|---|---|---|---|---|\n");
        for w in &r.worst {
            let _ = writeln!(
                out,
                "| ![]({}) | {} | {:.3}, {:.3} | {:.3}, {:.3} | {:.3}, {:.3} | {:.1} |",
                w.copy,
                w.instruction,
                w.truth.linear_x,
                w.truth.angular_z,
                w.reference.linear_x,
                w.reference.angular_z,
                w.candidate.linear_x,
                w.candidate.angular_z,
                w.distance_bins
            );
        }
    }
    out.push_str(
        "\nPlots: `error_histogram.svg`, `scatter_linear_x.svg`, `scatter_angular_z.svg`.\n",
    );
    out
}
