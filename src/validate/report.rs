//! The validation report folder: `report.json` for machines, `report.md` for terminals,
//! `report.html` for people (verdict, tables, charts, the worst frames with both policies'
//! actions drawn on them), each chart as SVG + PNG, and the worst frames (as given and drawn).

use super::{Drift, Report, WorstFrame};
use crate::action::{Action, DIMS};
use crate::policy::Decision;
use crate::report::arrows::{self, Scale};
use crate::report::{chart, write_chart, Axis, Card, Histogram, Page, Tone};
use crate::{Error, Result};
use std::fmt::Write;
use std::path::Path;

/// Writes the report into `dir` (created if needed); each file atomically. `decisions` are
/// the reference's and the candidate's, for the heat maps (none when validation could not
/// run).
pub fn write_report(
    dir: &Path,
    report: &Report,
    decisions: Option<(&[Decision], &[Decision])>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let json = serde_json::to_string_pretty(report).expect("report serializes");
    crate::fsutil::write_atomic(&dir.join("report.json"), json.as_bytes())?;
    crate::fsutil::write_atomic(&dir.join("report.md"), markdown(report).as_bytes())?;
    let mut page = Page::new(format!(
        "Action drift: {} vs {}",
        report.candidate, report.reference
    ));
    if let Some(e) = &report.error {
        page.verdict(
            Tone::Fail,
            format!("validation could not run (exit code 2): {e}"),
        );
        return page.write(&dir.join("report.html"));
    }
    page.verdict(
        if report.verdict.pass {
            Tone::Pass
        } else {
            Tone::Fail
        },
        verdict_sentence(report),
    );
    page.text(&format!(
        "Data: {} ({} split, {} frames). Thresholds: disagreement <= {:.1} %, p99 error {}, extra refusals <= {:.1} %.",
        report.data,
        report.split,
        report.frames,
        100.0 * report.thresholds.max_disagreement,
        report
            .thresholds
            .max_abs_error
            .iter()
            .map(|(k, v)| format!("{k} <= {v}"))
            .collect::<Vec<_>>()
            .join(", "),
        100.0 * report.thresholds.max_extra_refusals
    ));
    page.section("Drift");
    drift_html(&mut page, &report.drift);
    if let (Some(c), Some(q)) = (&report.conversion, &report.quantization) {
        page.section("Stage attribution");
        page.text(
            "Conversion and preprocessing (the F32 GGUF against the reference; should be zero):",
        );
        drift_html(&mut page, c);
        page.text("Quantization (the candidate against the F32 GGUF):");
        drift_html(&mut page, q);
    }
    if let Some(f) = &report.full_precision {
        page.section("Against full precision");
        page.text("The candidate against the FP32 merged model (reported, not judged):");
        drift_html(&mut page, f);
    }
    page.section("Against the demonstrations");
    let rows: Vec<Vec<String>> = report
        .quality
        .iter()
        .map(|q| {
            vec![
                q.name.clone(),
                format!("{:.3}", q.action_accuracy),
                format!("{:.3}", q.token_accuracy),
                format!("{:.4}", q.mae[0]),
                format!("{:.4}", q.mae[1]),
                q.refusals.to_string(),
            ]
        })
        .collect();
    page.table(
        &[
            "policy",
            "action accuracy",
            "token accuracy",
            "MAE linear_x (m/s)",
            "MAE angular_z (rad/s)",
            "refusals",
        ],
        &rows,
    );
    page.section("Charts");
    if let Some((r, c)) = decisions {
        for (d, (name, unit)) in Action::NAMES
            .iter()
            .zip(Action::UNITS)
            .enumerate()
            .take(DIMS)
        {
            let pairs: Vec<(f64, f64)> = r
                .iter()
                .zip(c)
                .map(|(a, b)| (a.action.to_array()[d] as f64, b.action.to_array()[d] as f64))
                .collect();
            let svg = chart::heatmap(
                &format!("{name}: reference vs candidate, {} frames", pairs.len()),
                &Axis::new(format!("reference {name} ({unit})")),
                &Axis::new(format!("candidate {name} ({unit})")),
                &pairs,
            )?;
            write_chart(&dir.join(format!("heatmap_{name}.svg")), &svg)?;
            page.chart(
                &svg,
                &format!("Frames by (reference, candidate) {name}: on the dashed diagonal both act alike; the count is in each cell."),
            );
        }
    }
    let hist = chart::histogram(&Histogram {
        title: "reference vs candidate: distance in codec steps".into(),
        x: Axis::new("codec steps apart (last bar: 8 or more)").integer(),
        lo: -0.5,
        width: 1.0,
        series: report
            .drift
            .dims
            .iter()
            .map(|d| (d.name.clone(), d.bin_histogram.clone()))
            .collect(),
        marks: Vec::new(),
    })?;
    write_chart(&dir.join("error_histogram.svg"), &hist)?;
    page.chart(&hist, "Frames by how many codec steps the candidate's action is from the reference's, per dimension.");
    if !report.worst.is_empty() {
        std::fs::create_dir_all(dir.join("worst")).map_err(|e| Error::io(dir, e))?;
        page.section("Worst frames");
        page.key(&[
            (arrows::TRUTH, "demonstration"),
            (arrows::REFERENCE, "reference"),
            (arrows::CANDIDATE, "candidate"),
        ]);
        page.text("Seen from above the camera, forward is up: an arrow's length is the forward speed and its bend the turn rate (a turn in place is an arc around the robot, a stop a ring); the longest arrow on this page is the fastest command among these frames.");
        page.cards(&worst_cards(dir, &report.worst)?);
    } else {
        page.section("Worst frames");
        page.text("None to draw: every frame's candidate action is the reference's.");
    }
    page.write(&dir.join("report.html"))
}

/// Pass or fail and why, in one sentence.
fn verdict_sentence(r: &Report) -> String {
    if !r.verdict.failures.is_empty() {
        return r.verdict.failures.join("; ");
    }
    let p99 = r
        .drift
        .dims
        .iter()
        .map(|d| format!("p99 {} {:.4} {}", d.name, d.p99_abs, d.unit))
        .collect::<Vec<_>>()
        .join(", ");
    format!(
        "the candidate acts like the reference on {:.1} % of {} frames ({p99}), within every threshold",
        100.0 * r.drift.token_agreement,
        r.drift.frames
    )
}

fn drift_html(page: &mut Page, d: &Drift) {
    page.text(&format!(
        "{} vs {}: {} frames, token agreement {:.2} %",
        d.a,
        d.b,
        d.frames,
        100.0 * d.token_agreement
    ));
    let rows: Vec<Vec<String>> = d
        .dims
        .iter()
        .map(|dim| {
            vec![
                format!("{} ({})", dim.name, dim.unit),
                format!("{:.4}", dim.mean_abs),
                format!("{:.4}", dim.p99_abs),
                format!("{:.4}", dim.max_abs),
                format!("{:.2}", dim.mean_bins),
                format!("{:.2}", dim.p99_bins),
                format!("{:.2}", dim.max_bins),
            ]
        })
        .collect();
    page.table(
        &[
            "dimension",
            "mean abs",
            "p99 abs",
            "max abs",
            "mean steps",
            "p99 steps",
            "max steps",
        ],
        &rows,
    );
}

/// Copies each worst frame into `worst/`, draws the three actions on it beside the copy, and
/// returns the page's cards.
fn worst_cards(dir: &Path, worst: &[WorstFrame]) -> Result<Vec<Card>> {
    let scale = Scale::covering(
        worst
            .iter()
            .flat_map(|w| [&w.truth, &w.reference, &w.candidate]),
    );
    let fmt = arrows::describe;
    worst
        .iter()
        .map(|w| {
            let bytes = std::fs::read(&w.image).map_err(|e| Error::io(&w.image, e))?;
            crate::fsutil::write_atomic(&dir.join(&w.copy), &bytes)?;
            let frame = image::load_from_memory(&bytes)
                .map_err(|e| Error::Image {
                    path: w.image.display().to_string(),
                    msg: e.to_string(),
                })?
                .to_rgb8();
            let drawn = arrows::draw_actions(
                &frame,
                &arrows::compared(w.truth, w.reference, w.candidate),
                scale,
                300,
            )?;
            let stem = Path::new(&w.copy).with_extension("");
            crate::fsutil::write_atomic(
                &dir.join(format!("{}-actions.png", stem.display())),
                &drawn,
            )?;
            Ok(Card {
                png: drawn,
                alt: w.copy.clone(),
                lines: vec![
                    format!(
                        "\u{201c}{}\u{201d}, {:.1} steps apart",
                        w.instruction, w.distance_bins
                    ),
                    format!("demonstration: {}", fmt(&w.truth)),
                    format!("reference: {}", fmt(&w.reference)),
                    format!("candidate: {}", fmt(&w.candidate)),
                ],
            })
        })
        .collect()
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
    if let Some(f) = &r.full_precision {
        out.push_str(
            "## Against full precision\n\nThe candidate against the FP32 merged model (reported, not judged):\n\n",
        );
        drift_table(&mut out, f);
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
        "\nPlots (SVG and PNG): `error_histogram`, `heatmap_linear_x`, `heatmap_angular_z`; the page with all of it: `report.html`.\n",
    );
    out
}
