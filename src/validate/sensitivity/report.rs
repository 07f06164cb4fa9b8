//! The sensitivity search's report: `sensitivity.json`, `sensitivity.md`, the HTML page with
//! its charts, and the `overrides.txt` that `litevla export --tensor-type-file` reads.

use super::{Candidate, Group, Part, Sensitivity};
use crate::artifact::export_name;
use crate::report::{chart, write_chart, Axis, Bars, LineChart, Marker, Page, Series, Tone};
use crate::{Error, Result};
use std::fmt::Write;
use std::path::Path;

/// The command that reproduces the recommended pair from the checkpoint.
pub fn reproduce_command(s: &Sensitivity, out: &Path) -> String {
    let name = export_name(Path::new(&s.f32_text));
    let imatrix = s
        .imatrix
        .as_ref()
        .map(|f| format!(" --imatrix {f}"))
        .unwrap_or_default();
    format!(
        "litevla export --model <the checkpoint the F32 pair came from> --name {name} --quant q4_k_m --mmproj-quant q4_k_m{imatrix} --tensor-type-file {}",
        out.join("overrides.txt").display()
    )
}

/// Writes `sensitivity.json`, `sensitivity.md` and (when a candidate passed) `overrides.txt`
/// into `dir`, each atomically.
pub fn write_sensitivity(dir: &Path, s: &Sensitivity) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let json = serde_json::to_string_pretty(s).expect("report serializes");
    crate::fsutil::write_atomic(&dir.join("sensitivity.json"), json.as_bytes())?;
    crate::fsutil::write_atomic(&dir.join("sensitivity.md"), markdown(s, dir).as_bytes())?;
    page(s, dir)?.write(&dir.join("sensitivity.html"))?;
    if let Some(r) = &s.recommended {
        let mut text = format!(
            "# litevla validate --sensitivity: {} at the gate's thresholds ({} frames)\n# reproduce: {}\n",
            r.name,
            s.frames,
            reproduce_command(s, dir)
        );
        for o in &r.overrides {
            text.push_str(o);
            text.push('\n');
        }
        crate::fsutil::write_atomic(&dir.join("overrides.txt"), text.as_bytes())?;
    }
    Ok(())
}

/// The HTML page: the recommendation first, the most sensitive tensors as bars, every file
/// judged as size against disagreement; both charts also as SVG + PNG in `dir`.
fn page(s: &Sensitivity, dir: &Path) -> Result<Page> {
    let mut page = Page::new(format!("Quantization sensitivity of {}", s.f32_text));
    match &s.recommended {
        Some(r) => page.verdict(
            Tone::Pass,
            format!(
                "{} passes the gate at {:.2} MiB with {} override(s) in overrides.txt ({:.1} % of {} frames act differently)",
                r.name,
                mib(r.bytes()),
                r.overrides.len(),
                100.0 * r.moved.disagreement,
                s.frames
            ),
        ),
        None => page.verdict(
            Tone::Fail,
            "no candidate passed the thresholds, not even every tensor promoted to f16",
        ),
    };
    page.text(&format!(
        "Reference {}; data {} ({} split, {} frames).",
        s.reference, s.data, s.split, s.frames
    ));
    if s.recommended.is_some() {
        page.code(&reproduce_command(s, dir));
    }
    const TOP: usize = 25;
    let top: Vec<&Group> = s.groups.iter().take(TOP).collect();
    let gate_pct = 100.0 * s.thresholds.max_disagreement;
    let gate = (format!("gate {gate_pct:.1} %"), gate_pct);
    let bars = chart::bars(&Bars {
        title: format!(
            "the {} most sensitive {}, each alone at its {} type",
            top.len(),
            s.group_by.plural(),
            s.group_type
        ),
        x: Axis::new("frames acting differently from the reference (%)"),
        labels: top.iter().map(|g| g.group.clone()).collect(),
        values: top.iter().map(|g| 100.0 * g.moved.disagreement).collect(),
        threshold: Some(gate.clone()),
    })?;
    write_chart(&dir.join("sensitivity_groups.svg"), &bars)?;
    let plural = s.group_by.plural();
    page.section(s.group_by.heading());
    page.chart(
        &bars,
        &format!("Each of the {plural} quantized alone, everything else F32."),
    );
    let kl = chart::bars(&Bars {
        title: format!("the same {plural}: how far the action tokens' distribution moved"),
        x: Axis::new("mean KL from the F32 pair over the allowed tokens (nats)"),
        labels: top.iter().map(|g| g.group.clone()).collect(),
        values: top.iter().map(|g| g.moved.mean_kl).collect(),
        threshold: None,
    })?;
    write_chart(&dir.join("sensitivity_kl.svg"), &kl)?;
    page.chart(
        &kl,
        "Below the decision boundary: a group that flips no frame can still move the scores the next token is chosen from. Ranks ties in disagreement.",
    );
    let candidates: Vec<&Candidate> = s.files.iter().chain(&s.search).collect();
    let point = |c: &&Candidate| (mib(c.bytes()), 100.0 * c.moved.disagreement);
    let sizes = chart::line_chart(&LineChart {
        title: "size against drift, every file judged".into(),
        x: Axis::new("text + mmproj (MiB)"),
        y: Axis::new("frames acting differently (%)"),
        y2: None,
        series: vec![
            Series::points(
                "stock files",
                s.files.iter().map(|c| point(&c)).collect(),
                Marker::Circle,
            ),
            Series::points(
                "promotion search",
                s.search.iter().map(|c| point(&c)).collect(),
                Marker::Triangle,
            ),
            Series::points(
                "recommended",
                s.recommended.iter().map(|c| point(&c)).collect(),
                Marker::Square,
            ),
        ],
        hlines: vec![gate],
    })?;
    write_chart(&dir.join("sensitivity_sizes.svg"), &sizes)?;
    page.section("Files");
    page.chart(&sizes, "Smaller is to the left, closer to the reference is lower; below the dashed line passes on disagreement.");
    let rows: Vec<Vec<String>> = candidates
        .iter()
        .map(|c| {
            vec![
                c.name.clone(),
                format!("{:.2}", mib(c.bytes())),
                format!("{:.1} %", 100.0 * c.moved.disagreement),
                format!("{:.3e}", c.moved.mean_kl),
                format!("{:.4}", c.moved.p99_abs[0]),
                format!("{:.4}", c.moved.p99_abs[1]),
                c.overrides.len().to_string(),
                if c.pass {
                    "PASS".into()
                } else {
                    format!("FAIL: {}", c.failures.join("; "))
                },
            ]
        })
        .collect();
    page.table(
        &[
            "file",
            "total MiB",
            "disagreement",
            "mean KL",
            "p99 linear_x (m/s)",
            "p99 angular_z (rad/s)",
            "overrides",
            "gate",
        ],
        &rows,
    );
    let rows: Vec<Vec<String>> = s
        .groups
        .iter()
        .enumerate()
        .map(|(i, g)| {
            vec![
                (i + 1).to_string(),
                g.group.clone(),
                g.types(),
                g.bytes_saved.to_string(),
                format!("{:.1} %", 100.0 * g.moved.disagreement),
                format!("{:.3}", g.moved.mean_bins),
                format!("{:.3e}", g.moved.mean_kl),
            ]
        })
        .collect();
    page.section(&format!("Every one of the {plural}"));
    page.table(
        &[
            "rank",
            "group",
            "type",
            "bytes saved",
            "disagreement",
            "mean steps",
            "mean KL",
        ],
        &rows,
    );
    Ok(page)
}

fn mib(b: u64) -> f64 {
    b as f64 / (1u64 << 20) as f64
}

fn candidate_row(out: &mut String, c: &Candidate) {
    let _ = writeln!(
        out,
        "| {} | {:.2} | {:.2} | {:.2} | {:.1} % | {:.3e} | {:.4} | {:.4} | {} | {} |",
        c.name,
        mib(c.text_bytes),
        mib(c.mmproj_bytes),
        mib(c.bytes()),
        100.0 * c.moved.disagreement,
        c.moved.mean_kl,
        c.moved.p99_abs[0],
        c.moved.p99_abs[1],
        c.overrides.len(),
        if c.pass {
            "PASS".into()
        } else {
            format!("FAIL: {}", c.failures.join("; "))
        }
    );
}

const CANDIDATE_HEADER: &str = "| file | text MiB | mmproj MiB | total MiB | disagreement | mean KL | p99 linear_x (m/s) | p99 angular_z (rad/s) | overrides | gate |\n|---|---|---|---|---|---|---|---|---|---|\n";

fn markdown(s: &Sensitivity, dir: &Path) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "# Quantization sensitivity of {}\n", s.f32_text);
    let _ = writeln!(
        out,
        "Reference {}; data {} ({} split, {} frames). Thresholds: disagreement <= {:.1} %, p99 error {:?}, extra refusals <= {:.1} %.\n",
        s.reference,
        s.data,
        s.split,
        s.frames,
        100.0 * s.thresholds.max_disagreement,
        s.thresholds.max_abs_error,
        100.0 * s.thresholds.max_extra_refusals
    );
    match &s.recommended {
        Some(r) => {
            let _ = writeln!(
                out,
                "**Recommended: {}** ({:.2} MiB, {} overrides in `overrides.txt`){}\n\nReproduce: `{}`\n",
                r.name,
                mib(r.bytes()),
                r.overrides.len(),
                if r.overrides.is_empty() && s.search.is_empty() {
                    "; the base already passes, nothing to promote"
                } else {
                    ""
                },
                reproduce_command(s, dir)
            );
        }
        None => out.push_str(
            "**No candidate passed the thresholds**, not even every tensor promoted to f16.\n\n",
        ),
    }
    // With a harsh `--type` base the promotions can end above a stock file that passes.
    if let Some(r) = &s.recommended {
        for f in s.files.iter().filter(|f| f.pass && f.bytes() < r.bytes()) {
            let _ = writeln!(
                out,
                "Note: plain {} also passes and is smaller ({:.2} MiB).\n",
                f.name,
                mib(f.bytes())
            );
        }
    }
    out.push_str("## Files\n\nEach made by llama.cpp's quantizer from the F32 pair (both files at the same ftype).\n\n");
    out.push_str(CANDIDATE_HEADER);
    // The recommendation, unless it is one of these files.
    let promoted = s.recommended.iter().filter(|_| !s.search.is_empty());
    for c in s.files.iter().chain(promoted) {
        candidate_row(&mut out, c);
    }
    if !s.search.is_empty() {
        let _ = write!(
            out,
            "\n## Promotion search\n\nThe most sensitive {} first; doubling, then bisection.\n\n",
            s.group_by.plural()
        );
        out.push_str(CANDIDATE_HEADER);
        for c in &s.search {
            candidate_row(&mut out, c);
        }
    }
    let _ = writeln!(
        out,
        "\n## {}\n\nEach quantized alone to its type in the {} base, everything else F32.\n\n| rank | group | file | type | bytes saved | disagreement | p99 linear_x (m/s) | p99 angular_z (rad/s) | mean steps | mean KL |\n|---|---|---|---|---|---|---|---|---|---|",
        s.group_by.heading(),
        s.group_type
    );
    for (i, g) in s.groups.iter().enumerate() {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {:.1} % | {:.4} | {:.4} | {:.3} | {:.3e} |",
            i + 1,
            g.group,
            match g.part {
                Part::Text => "text",
                Part::Mmproj => "mmproj",
            },
            g.types(),
            g.bytes_saved,
            100.0 * g.moved.disagreement,
            g.moved.p99_abs[0],
            g.moved.p99_abs[1],
            g.moved.mean_bins,
            g.moved.mean_kl
        );
    }
    out
}
