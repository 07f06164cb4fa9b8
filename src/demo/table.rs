//! The demo's final table (one row per policy: how good, how far from FP32, how it drives,
//! how fast, how big) and the Markdown and HTML pages that show it.

use super::manifest::{read_json, RunManifest, TableRow};
use super::strip::Strip;
use crate::export::Quant;
use crate::report::{arrows, Card, Page, Tone};
use crate::sim::eval::SweepRow;
use crate::validate::Report;
use crate::Result;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub(super) fn table(
    eval: &Path,
    reports: &BTreeMap<Quant, Report>,
    sim: &Path,
    bench: &Path,
    files: &BTreeMap<Quant, (PathBuf, PathBuf)>,
) -> Result<Vec<TableRow>> {
    let e: crate::train::Evaluation = read_json(eval)?;
    let reference = reports.get(&Quant::F32).and_then(|r| r.quality.first());
    let rows: Vec<SweepRow> = read_json(sim)?;
    let b: crate::runtime::bench::Summary = read_json(bench)?;
    let at_0 = |name: &str| {
        rows.iter()
            .find(|r| r.policy.starts_with(name) && r.latency_ms == Some(0))
            .map(|r| r.summary.clone())
    };
    // `sim_success` stays in demo.json for its readers; `sim` holds the counts behind it.
    let success = |name: &str| at_0(name).map(|s| s.success_rate as f64);
    let mut out = vec![
        TableRow {
            policy: "expert".into(),
            token_accuracy: None,
            mae: None,
            baseline_token_accuracy: None,
            baseline_mae: None,
            agreement_with_fp32: None,
            gate: None,
            sim_success: success("expert"),
            sim: at_0("expert"),
            latency_ms: None,
            bytes: None,
        },
        TableRow {
            policy: "constant (train median)".into(),
            token_accuracy: Some(e.baseline_token_accuracy),
            mae: Some(e.baseline_mae),
            baseline_token_accuracy: None,
            baseline_mae: None,
            agreement_with_fp32: None,
            gate: None,
            sim_success: success("constant"),
            sim: at_0("constant"),
            latency_ms: None,
            bytes: None,
        },
        TableRow {
            policy: "fp32 (candle, merged)".into(),
            // Free-running decisions, as every row: the validation reference's.
            token_accuracy: reference.map(|x| x.token_accuracy),
            mae: reference.map(|x| x.mae),
            baseline_token_accuracy: Some(e.baseline_token_accuracy),
            baseline_mae: Some(e.baseline_mae),
            agreement_with_fp32: Some(1.0),
            gate: None,
            sim_success: success("fp32"),
            sim: at_0("fp32"),
            latency_ms: None,
            bytes: None,
        },
    ];
    for (q, rep) in reports {
        let quality = rep.quality.get(1);
        let (t, m) = &files[q];
        let bytes = std::fs::metadata(t).map_or(0, |x| x.len())
            + std::fs::metadata(m).map_or(0, |x| x.len());
        out.push(TableRow {
            policy: format!("{} (llama.cpp)", q.suffix()),
            token_accuracy: quality.map(|x| x.token_accuracy),
            mae: quality.map(|x| x.mae),
            baseline_token_accuracy: None,
            baseline_mae: None,
            agreement_with_fp32: Some(rep.drift.token_agreement),
            gate: Some(rep.verdict.pass),
            sim_success: (*q == Quant::Q4KM).then(|| success("q4_k_m")).flatten(),
            sim: (*q == Quant::Q4KM).then(|| at_0("q4_k_m")).flatten(),
            latency_ms: (*q == Quant::Q4KM).then_some(b.mean_ms),
            bytes: Some(bytes),
        });
    }
    Ok(out)
}

fn opt<T>(v: Option<T>, f: impl Fn(T) -> String) -> String {
    v.map_or("-".into(), f)
}

/// One table row's cells, for the Markdown and the HTML tables.
fn row_cells(r: &TableRow) -> Vec<String> {
    let acc = match (r.token_accuracy, r.baseline_token_accuracy) {
        (Some(a), Some(b)) => format!("{a:.3} ({b:.3})"),
        (Some(a), None) => format!("{a:.3}"),
        _ => "-".into(),
    };
    let mae = match (r.mae, r.baseline_mae) {
        (Some(a), Some(b)) => format!("{:.4} / {:.4} ({:.4} / {:.4})", a[0], a[1], b[0], b[1]),
        (Some(a), None) => format!("{:.4} / {:.4}", a[0], a[1]),
        _ => "-".into(),
    };
    vec![
        r.policy.clone(),
        acc,
        mae,
        opt(r.agreement_with_fp32, |a| format!("{:.1} %", 100.0 * a)),
        opt(r.gate, |g| if g { "pass".into() } else { "fail".into() }),
        opt(r.sim.as_ref(), |s| {
            format!(
                "{:.0} % (go-to {}/{}, stop {}/{})",
                100.0 * s.success_rate,
                s.goto_successes,
                s.goto_episodes,
                s.successes - s.goto_successes,
                s.episodes - s.goto_episodes
            )
        }),
        opt(r.latency_ms, |x| format!("{x:.1} ms")),
        opt(r.bytes, |b| format!("{:.1} MB", b as f64 / 1e6)),
    ]
}

const TABLE_HEAD: [&str; 8] = [
    "policy",
    "token acc (baseline)",
    "MAE linear_x / angular_z (baseline)",
    "agreement with FP32",
    "drift gate",
    "closed loop @ 0 ms",
    "latency (mean)",
    "size",
];

fn verdict_word(m: &RunManifest) -> &'static str {
    match m.verdict {
        Some(true) => "PASS",
        Some(false) => "FAIL",
        None => "not run",
    }
}

pub fn markdown(m: &RunManifest) -> String {
    let mut s = format!(
        "# litevla demo\n\n| {} |\n|{}\n",
        TABLE_HEAD.join(" | "),
        "---|".repeat(TABLE_HEAD.len())
    );
    for r in &m.table {
        s.push_str(&format!("| {} |\n", row_cells(r).join(" | ")));
    }
    s.push_str("\n| stage | seconds | skipped |\n|---|---|---|\n");
    for st in &m.stages {
        s.push_str(&format!(
            "| {} | {:.1} | {} |\n",
            st.name, st.seconds, st.skipped
        ));
    }
    s.push_str(&format!(
        "\nDrift gate (F32 and Q8_0 must pass; Q4_K_M is reported): **{}**\n",
        verdict_word(m)
    ));
    s
}

/// What the page shows above the table: how the policies drive, the closed loop against
/// latency (the sim stage's chart) and the strip of one held-out run.
pub(super) struct Front {
    pub chart_svg: Option<String>,
    pub strip: Option<(Strip, Vec<Card>)>,
}

/// "FP32 reaches 28 of 30 goals (go-to 19 of 21, stop 9 of 9), Q4_K_M 27, the expert 30": the
/// closed loop at 0 ms from the table's rows.
fn driving_sentence(m: &RunManifest) -> Option<String> {
    let sim = |prefix: &str| {
        m.table
            .iter()
            .find(|r| r.policy.starts_with(prefix))
            .and_then(|r| r.sim.clone())
    };
    let (fp32, q4, expert) = (sim("fp32")?, sim("q4_k_m")?, sim("expert")?);
    Some(format!(
        "In closed loop on {} held-out episodes at 0 ms, FP32 reaches {} of {} goals (go-to {} of {}, \
         stop {} of {}), Q4_K_M {} (go-to {}), the expert {} (go-to {}).",
        fp32.episodes,
        fp32.successes,
        fp32.episodes,
        fp32.goto_successes,
        fp32.goto_episodes,
        fp32.successes - fp32.goto_successes,
        fp32.episodes - fp32.goto_episodes,
        q4.successes,
        q4.goto_successes,
        expert.successes,
        expert.goto_successes
    ))
}

/// The demo's page: the gate's verdict and how the policies drive, the closed loop against
/// latency, a strip of one run, the table, the stages' times, and a link to every stage's own
/// page (path, what it shows) that this run has, relative to `out`.
pub(super) fn page(
    m: &RunManifest,
    out: &Path,
    stage_pages: &[(PathBuf, String)],
    front: &Front,
) -> Page {
    let mut page = Page::new("litevla demo");
    let failed: Vec<&str> = m
        .table
        .iter()
        .filter(|r| r.gate == Some(false))
        .map(|r| r.policy.as_str())
        .collect();
    match m.verdict {
        Some(true) => page.verdict(Tone::Pass, "the drift gate passes: F32 and Q8_0 act like the FP32 reference (Q4_K_M is reported, not gated)"),
        Some(false) => page.verdict(Tone::Fail, format!("the drift gate fails for {}", failed.join(", "))),
        None => page.verdict(Tone::Info, "the drift gate did not run"),
    };
    if let Some(sentence) = driving_sentence(m) {
        page.text(&sentence);
    }
    if let Some(svg) = &front.chart_svg {
        page.chart(
            svg,
            "Closed-loop success of every policy at each injected latency (held-out episodes).",
        );
    }
    if let Some((strip, cards)) = &front.strip {
        page.section(&format!(
            "One held-out run: \u{201c}{}\u{201d}, FP32 driving ({})",
            strip.instruction,
            if strip.success {
                "reached the goal"
            } else {
                "did not reach the goal"
            }
        ));
        page.key(&[
            (arrows::TRUTH, "expert"),
            (arrows::REFERENCE, "FP32 (what was done)"),
            (arrows::CANDIDATE, "Q4_K_M on the same frame"),
        ]);
        page.cards(cards);
    }
    page.section("Every policy");
    page.table(
        &TABLE_HEAD,
        &m.table.iter().map(row_cells).collect::<Vec<_>>(),
    );
    let pages: Vec<(String, String, String)> = stage_pages
        .iter()
        .filter(|(path, _)| path.is_file())
        .map(|(path, label)| {
            let rel = path.strip_prefix(out).unwrap_or(path);
            (rel.display().to_string(), label.clone(), String::new())
        })
        .collect();
    page.section("Stages");
    page.links(&pages);
    page.table(
        &["stage", "seconds", "skipped"],
        &m.stages
            .iter()
            .map(|st| {
                vec![
                    st.name.clone(),
                    format!("{:.1}", st.seconds),
                    st.skipped.to_string(),
                ]
            })
            .collect::<Vec<_>>(),
    );
    page
}
