//! `litevla demo`: the whole path on the embedded default, stage by stage, each stage
//! recorded with the hashes of what it consumed and produced, and skipped on a re-run when
//! its inputs did not change.
//!
//! `plan` settles everything before a stage runs (paths, recipes, world, disjoint seeds);
//! `stages` lists the stages as data and `runner` walks them; `table` turns what they wrote
//! into the final table and pages.

mod manifest;
mod plan;
mod runner;
mod stages;
mod strip;
mod table;

pub use manifest::{DemoOptions, RunManifest, SeedSet, StageRecord, TableRow};
pub use plan::DEMO_WORLD;
pub use table::markdown;
use table::page;

use crate::export::Quant;
use crate::{Error, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use manifest::read_json;
use plan::Plan;
use runner::Runner;
use stages::{export_files, Judging, JUDGING_STAGES, QUANTS};
use std::collections::BTreeMap;

/// Runs the demo into `opts.out`; returns the manifest with the final table.
pub fn run_demo(opts: &DemoOptions, multi: &MultiProgress) -> Result<RunManifest> {
    let out = &opts.out;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let previous = read_json::<RunManifest>(&out.join("demo.json"))
        .map(|m| m.stages)
        .unwrap_or_default();
    let plan = Plan::new(opts)?;
    let files = export_files(&plan);
    let making = stages::making(&plan, &files, multi);
    // The terminal's stage bar; off a terminal the multi hides it and the runner prints a
    // line as each stage starts and ends instead.
    let bar = multi.add(ProgressBar::new((making.len() + JUDGING_STAGES) as u64));
    bar.set_style(
        ProgressStyle::with_template("demo [{elapsed_precise}] {bar:30} {pos}/{len} stages: {msg}")
            .expect("static template"),
    );
    let mut r = Runner {
        out,
        force: opts.force,
        previous,
        manifest: plan.manifest(),
        bar: &bar,
    };
    r.walk(making)?;
    let judging = Judging::new(&plan)?;
    r.walk(judging.stages(&plan, &files, multi)?)?;
    bar.finish_and_clear();

    let p = &plan.paths;
    let reports = QUANTS
        .iter()
        .map(|&q| {
            Ok((
                q,
                read_json(&Judging::report_dir(&plan, q).join("report.json"))?,
            ))
        })
        .collect::<Result<BTreeMap<Quant, crate::validate::Report>>>()?;
    let sim_dir = p.reports.join("sim");
    r.manifest.table = table::table(
        &p.run.join("eval.json"),
        &reports,
        &sim_dir.join("sim.json"),
        &p.reports.join("bench.json"),
        &files,
    )?;
    // The gate's verdict is on F32 and Q8_0; Q4_K_M is reported, not gated.
    r.manifest.verdict = Some(
        [Quant::F32, Quant::Q8_0]
            .iter()
            .all(|q| reports[q].verdict.pass),
    );
    r.save()?;
    crate::fsutil::write_atomic(&out.join("demo.md"), markdown(&r.manifest).as_bytes())?;
    let mut stage_pages = vec![
        (
            p.pre_run.join("report.html"),
            "pretraining: loss and held-out answers".to_string(),
        ),
        (
            p.run.join("report.html"),
            "LoRA fine-tune: loss, eval loss and token accuracy".to_string(),
        ),
    ];
    stage_pages.extend(QUANTS.iter().map(|&q| {
        (
            Judging::report_dir(&plan, q).join("report.html"),
            format!(
                "drift of the {} export against the FP32 reference",
                q.suffix()
            ),
        )
    }));
    stage_pages.push((
        sim_dir.join("sim.html"),
        "closed loop: success against latency".into(),
    ));
    stage_pages.push((
        p.reports.join("bench.html"),
        "bench: latency of the Q4_K_M policy".into(),
    ));
    let front = table::Front {
        chart_svg: std::fs::read_to_string(sim_dir.join("success_vs_latency.svg")).ok(),
        strip: strip::cards(&sim_dir)?,
    };
    page(&r.manifest, out, &stage_pages, &front).write(&out.join("demo.html"))?;
    Ok(r.manifest)
}
