//! The demo's stages, in order. The making stages (scaffold, pretrain, synthesize, fine-tune,
//! merge, a DAgger round and its fine-tune and merge as asked, an export per quant) need only
//! the plan; the judging stages (a validate per quant, the closed loop, the bench) read the
//! dataset the making stages wrote, so they are listed once it exists.

use super::plan::{Plan, Round, DAGGER_RUN_S, DAGGER_SEED, SIM_SEED};
use super::runner::Stage;
use super::strip::write_strip;
use crate::data::{Dataset, Split};
use crate::export::{export, ExportOptions, Quant};
use crate::model::merge::{merge, MergeOptions};
use crate::model::scaffold::{write_scaffold_with, InitScheme, Preset, WeightDtype};
use crate::model::DeviceChoice;
use crate::pretrain::pretrain;
use crate::runtime::{open_policy, PolicySpec};
use crate::sim::dagger::{aggregate, DaggerOptions};
use crate::sim::eval::Sweep;
use crate::sim::synth::{synthesize, SynthOptions};
use crate::sim::{ConstantPolicy, ExpertPolicy};
use crate::train::fine_tune;
use crate::validate::{self, ValFrame};
use crate::{Error, Result};
use indicatif::{MultiProgress, ProgressBar};
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub(super) const QUANTS: [Quant; 3] = [Quant::F32, Quant::Q8_0, Quant::Q4KM];

/// The closed loop's rows for the learned policies (the expert's is "expert").
const FP32_ROW: &str = "fp32 (candle)";
const Q4_ROW: &str = "q4_k_m (llama.cpp)";

/// The judging stages: a validate per quant, the closed loop and the bench.
pub(super) const JUDGING_STAGES: usize = QUANTS.len() + 2;

/// Each quant's exported (text, mmproj) pair.
pub(super) fn export_files(plan: &Plan<'_>) -> BTreeMap<Quant, (PathBuf, PathBuf)> {
    QUANTS
        .iter()
        .map(|&q| {
            let exports = &plan.paths.exports;
            let text = exports.join(format!("demo-{}.gguf", q.suffix()));
            let mmproj = exports.join(format!("mmproj-demo-{}.gguf", mmproj_quant(q).suffix()));
            (q, (text, mmproj))
        })
        .collect()
}

/// The vision tower stays F16 under every quantized text file (F32 beside F32).
fn mmproj_quant(q: Quant) -> Quant {
    if q == Quant::F32 {
        Quant::F32
    } else {
        Quant::F16
    }
}

/// The stages that make the policy and its exports.
pub(super) fn making<'a>(
    plan: &'a Plan<'a>,
    files: &'a BTreeMap<Quant, (PathBuf, PathBuf)>,
    multi: &'a MultiProgress,
) -> Vec<Stage<'a>> {
    let (opts, p) = (plan.opts, &plan.paths);
    let hidden = ProgressBar::hidden;
    let mut stages = Vec::new();
    if plan.given.is_none() {
        stages.push(Stage::new(
            "scaffold",
            "tiny seed 0 f32 fan-in",
            &[],
            &[&p.base],
            move || {
                write_scaffold_with(
                    Preset::Tiny,
                    &p.base,
                    0,
                    WeightDtype::F32,
                    InitScheme::FanIn,
                    &hidden(),
                    true,
                )
            },
        ));
    }
    if opts.pretrain_steps > 0 {
        let pre_run = &p.pre_run;
        stages.push(Stage::new(
            "pretrain",
            toml::to_string(&plan.pre_recipe).expect("recipe serializes"),
            &[&p.base],
            &[&plan.pretrained, &pre_run.join("summary.json")],
            move || {
                if pre_run.exists() {
                    std::fs::remove_dir_all(pre_run).map_err(|e| Error::io(pre_run, e))?;
                }
                // The demo trains where `--device auto` would: a GPU when the build has one.
                let dev = DeviceChoice::Auto.open()?;
                pretrain(&plan.pre_recipe, false, true, &dev).map(|_| ())
            },
        ));
    }
    stages.push(Stage::new(
        "synthesize",
        format!(
            "{} episodes seed 0 val 0.2\n{}",
            opts.episodes,
            plan.world.to_toml()
        ),
        &[],
        &[&p.data],
        move || {
            let o = SynthOptions {
                episodes: opts.episodes,
                seed: 0,
                sim: plan.world.clone(),
                writer: crate::data::WriterOptions {
                    split_seed: 0,
                    val_fraction: 0.2,
                    overwrite: true,
                    ..Default::default()
                },
            };
            let sbar = multi.add(crate::progress::bar(
                opts.episodes,
                "synthesize",
                "episodes",
            ));
            synthesize(&p.data, &o, &sbar).map(|_| ())
        },
    ));
    for (k, round) in plan.rounds.iter().enumerate() {
        // The last round's stages keep the plain names (and paths) the rest of the demo reads.
        let suffix = if k + 1 == plan.rounds.len() {
            String::new()
        } else {
            format!(" round {k}")
        };
        if k > 0 {
            stages.push(dagger(plan, k, multi));
        }
        stages.extend(fine_tune_and_merge(plan, round, &suffix));
    }
    for q in QUANTS {
        let (text, mmproj) = &files[&q];
        stages.push(Stage::new(
            format!("export {}", q.suffix()),
            q.suffix(),
            &[&p.merged],
            &[text, mmproj],
            move || {
                export(
                    &ExportOptions {
                        model: p.merged.clone(),
                        out_dir: p.exports.clone(),
                        name: Some("demo".into()),
                        quant: q,
                        mmproj_quant: Some(mmproj_quant(q)),
                        overrides: Vec::new(),
                        contract: None,
                        threads: 0,
                        imatrix: None,
                    },
                    &hidden(),
                )
                .map(|_| ())
            },
        ));
    }
    stages
}

/// DAgger round `k`: round k - 1's merged policy drives new worlds, and its runs, labelled by
/// the expert, join round k - 1's data as round k's.
fn dagger<'a>(plan: &'a Plan<'a>, k: usize, multi: &'a MultiProgress) -> Stage<'a> {
    let (prev, round) = (&plan.rounds[k - 1], &plan.rounds[k]);
    let opts = DaggerOptions {
        episodes: plan.opts.dagger_runs,
        seed: DAGGER_SEED + k as u64,
        sim: plan.world.clone(),
        max_run_s: Some(DAGGER_RUN_S),
        overwrite: true,
    };
    Stage::new(
        format!("dagger round {k}"),
        format!(
            "{} runs of at most {DAGGER_RUN_S} s seed {}\n{}",
            opts.episodes,
            opts.seed,
            plan.world.to_toml()
        ),
        &[&prev.merged, &prev.data],
        &[&round.data],
        move || {
            let mut policy = open_policy(&PolicySpec {
                model: prev.merged.display().to_string(),
                ..Default::default()
            })?;
            let dbar = multi.add(crate::progress::bar(opts.episodes, "dagger", "runs"));
            aggregate(&prev.data, &round.data, policy.as_mut(), &opts, &dbar)?;
            dbar.finish_and_clear();
            Ok(())
        },
    )
}

/// One round's fine-tune from the base and the merge of its adapter.
fn fine_tune_and_merge<'a>(plan: &'a Plan<'a>, round: &'a Round, suffix: &str) -> [Stage<'a>; 2] {
    let run = &round.run;
    let (adapter, contract, eval_file) = (
        run.join("adapter"),
        run.join("contract.json"),
        run.join("eval.json"),
    );
    [
        Stage::new(
            format!("fine-tune{suffix}"),
            toml::to_string(&round.recipe).expect("recipe serializes"),
            &[&plan.pretrained, &round.data],
            &[&adapter, &contract, &eval_file.clone()],
            move || {
                if run.exists() {
                    std::fs::remove_dir_all(run).map_err(|e| Error::io(run, e))?;
                }
                let s = fine_tune(&round.recipe, false, true, &DeviceChoice::Auto.open()?)?;
                let json = serde_json::to_string_pretty(&s.eval).expect("eval serializes");
                crate::fsutil::write_atomic(&eval_file, json.as_bytes())
            },
        ),
        Stage::new(
            format!("merge{suffix}"),
            "",
            &[&plan.pretrained, &adapter.clone(), &contract.clone()],
            &[&round.merged],
            move || {
                merge(
                    &MergeOptions {
                        base: plan.pretrained.display().to_string(),
                        adapter,
                        out: round.merged.clone(),
                        contract: Some(contract),
                        no_contract: false,
                        force: true,
                    },
                    &ProgressBar::hidden(),
                )
                .map(|_| ())
            },
        ),
    ]
}

/// What the judging stages share: the held-out frames, the FP32 reference, and its answers
/// (computed once, reused by every validate).
pub(super) struct Judging {
    pub ds: Dataset,
    pub frames: Vec<ValFrame>,
    /// The F32 reference is the merged checkpoint in candle.
    pub reference: PolicySpec,
    answers: RefCell<validate::Answers>,
}

impl Judging {
    pub fn new(plan: &Plan<'_>) -> Result<Self> {
        let ds = Dataset::open(&plan.paths.data)?;
        let frames = validate::frames(&ds, Split::Val, 1, 0)?;
        Ok(Judging {
            ds,
            frames,
            reference: PolicySpec {
                model: plan.paths.merged.display().to_string(),
                ..Default::default()
            },
            answers: RefCell::new(validate::Answers::new()),
        })
    }

    /// Each quant's validate report folder.
    pub fn report_dir(plan: &Plan<'_>, q: Quant) -> PathBuf {
        plan.paths.reports.join(format!("validate-{}", q.suffix()))
    }

    /// The stages that judge the exports: drift per quant, closed loop, bench.
    pub fn stages<'a>(
        &'a self,
        plan: &'a Plan<'a>,
        files: &'a BTreeMap<Quant, (PathBuf, PathBuf)>,
        multi: &'a MultiProgress,
    ) -> Result<Vec<Stage<'a>>> {
        let p = &plan.paths;
        let mut stages = Vec::new();
        for q in QUANTS {
            let (text, mmproj) = &files[&q];
            let dir = Self::report_dir(plan, q);
            let report = dir.join("report.json");
            let f32_text = &files[&Quant::F32].0;
            let thresholds = &plan.thresholds;
            stages.push(Stage::new(
                format!("validate {}", q.suffix()),
                format!("{thresholds:?} all val frames"),
                &[&p.merged, text, mmproj, &p.data],
                &[&report],
                move || {
                    let specs = validate::Specs {
                        reference: self.reference.clone(),
                        candidate: PolicySpec {
                            model: text.display().to_string(),
                            mmproj: Some(mmproj.clone()),
                            ..Default::default()
                        },
                        f32_gguf: (q != Quant::F32).then(|| PolicySpec {
                            model: f32_text.display().to_string(),
                            ..Default::default()
                        }),
                        fp32: None,
                    };
                    let vbar = multi.add(crate::progress::bar(
                        self.frames.len() as u64,
                        &format!("validate {}", q.suffix()),
                        "frames",
                    ));
                    let (report, (rd, cd)) = validate::validate(
                        &specs,
                        &self.frames,
                        thresholds,
                        (&p.data.display().to_string(), Split::Val),
                        &vbar,
                        &mut self.answers.borrow_mut(),
                    )?;
                    vbar.finish_and_clear();
                    validate::write_report(&dir, &report, Some((&rd, &cd)))
                },
            ));
        }
        stages.push(self.sim(plan, files, multi)?);
        stages.push(self.bench(plan, files, multi));
        Ok(stages)
    }

    /// Closed loop: expert, the constant baseline, FP32 and Q4_K_M, on the demo world,
    /// held-out seeds.
    fn sim<'a>(
        &'a self,
        plan: &'a Plan<'a>,
        files: &'a BTreeMap<Quant, (PathBuf, PathBuf)>,
        multi: &'a MultiProgress,
    ) -> Result<Stage<'a>> {
        let (opts, p) = (plan.opts, &plan.paths);
        let (q4_text, q4_mmproj) = &files[&Quant::Q4KM];
        // The constant baseline's command is part of the key (exactly, via Debug): it is all
        // the stage reads of the dataset, so a changed val frame does not rerun the sim.
        let (constant_name, mut constant) = ConstantPolicy::train_median(&self.ds)?;
        let params = format!(
            "{} episodes {:?} seed {SIM_SEED} {constant:?}",
            opts.sim_episodes, opts.sim_latencies_ms
        );
        let sim_dir = p.reports.join("sim");
        Ok(Stage::new(
            "sim",
            params,
            &[&p.merged, q4_text, q4_mmproj],
            &[&sim_dir.join("sim.json"), &sim_dir.join("strip.json")],
            move || {
                let world = &plan.world;
                let sweep = Sweep {
                    cfg: world,
                    seed: SIM_SEED,
                    episodes: opts.sim_episodes,
                    latencies: opts.sim_latencies_ms.iter().map(|&ms| Some(ms)).collect(),
                };
                let sbar = multi.add(crate::progress::bar(
                    4 * opts.sim_episodes * opts.sim_latencies_ms.len() as u64,
                    "sim",
                    "episodes",
                ));
                let mut rows = Vec::new();
                sweep.run("expert", &mut ExpertPolicy::new(world), &sbar, &mut rows)?;
                sweep.run(&constant_name, &mut constant, &sbar, &mut rows)?;
                let fp32_runs = sweep.run(
                    FP32_ROW,
                    open_policy(&self.reference)?.as_mut(),
                    &sbar,
                    &mut rows,
                )?;
                let mut q4 = open_policy(&q4_spec(q4_text, q4_mmproj))?;
                sweep.run(Q4_ROW, q4.as_mut(), &sbar, &mut rows)?;
                sbar.finish_and_clear();
                sweep.write(&sim_dir, &rows)?;
                // The strip shows one of the sweep's 0 ms runs (both sizes sweep 0 ms): no
                // episode is driven again for it.
                let at_0 = sweep.latencies.iter().position(|&l| l == Some(0));
                let runs = at_0.map_or(&[][..], |i| &fp32_runs[i][..]);
                write_strip(&sim_dir, world, SIM_SEED, runs, q4.as_mut()).map(|_| ())
            },
        ))
    }

    /// End-to-end latency of the Q4_K_M policy on the first held-out frames.
    fn bench<'a>(
        &'a self,
        plan: &'a Plan<'a>,
        files: &'a BTreeMap<Quant, (PathBuf, PathBuf)>,
        multi: &'a MultiProgress,
    ) -> Stage<'a> {
        let (opts, p) = (plan.opts, &plan.paths);
        let (q4_text, q4_mmproj) = &files[&Quant::Q4KM];
        let bench_file = p.reports.join("bench.json");
        Stage::new(
            "bench",
            format!("{} runs", opts.bench_runs),
            &[q4_text, q4_mmproj, &p.data],
            &[&bench_file.clone()],
            move || {
                let mut policy = open_policy(&q4_spec(q4_text, q4_mmproj))?;
                let frames = &self.frames;
                let imgs: Vec<PathBuf> = frames.iter().take(8).map(|f| f.image.clone()).collect();
                let bbar = multi.add(crate::progress::bar(
                    opts.bench_runs as u64,
                    "bench",
                    "runs",
                ));
                let samples = crate::runtime::bench::measure(
                    policy.as_mut(),
                    &imgs,
                    &frames[0].instruction,
                    2,
                    opts.bench_runs,
                    &bbar,
                )?;
                bbar.finish_and_clear();
                let ms: Vec<f64> = samples
                    .iter()
                    .map(|s| s.total.as_secs_f64() * 1e3)
                    .collect();
                let summary = crate::runtime::bench::Summary::of(&ms)?;
                crate::runtime::bench::page("Q4_K_M policy: end-to-end latency", &ms, None)?
                    .write(&p.reports.join("bench.html"))?;
                crate::fsutil::write_atomic(
                    &bench_file,
                    serde_json::to_string_pretty(&summary)
                        .expect("summary serializes")
                        .as_bytes(),
                )
            },
        )
    }
}

fn q4_spec(text: &Path, mmproj: &Path) -> PolicySpec {
    PolicySpec {
        model: text.display().to_string(),
        mmproj: Some(mmproj.to_path_buf()),
        ..Default::default()
    }
}
