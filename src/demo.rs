//! `litevla demo`: the whole path on the embedded default, stage by stage, each stage
//! recorded with the hashes of what it consumed and produced, and skipped on a re-run when
//! its inputs did not change.

use crate::artifact::hash_path;
use crate::export::{export, ExportOptions, Quant};
use crate::model::merge::{merge, MergeOptions};
use crate::model::scaffold::{write_scaffold_with, InitScheme, Preset, WeightDtype};
use crate::pretrain::{pretrain, PretrainRecipe, RunRecord, MODEL_DIR};
use crate::report::{Page, Tone};
use crate::runtime::{open_policy, PolicySpec};
use crate::sim::eval::{Sweep, SweepRow};
use crate::sim::synth::{synthesize, SynthOptions};
use crate::sim::{episode_seed, ConstantPolicy, ExpertPolicy, SimConfig};
use crate::train::{fine_tune, Recipe};
use crate::validate::{self, Report};
use crate::{Error, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The world the demo's demonstrations come from: one object per room, a neutral look, a
/// third of the tasks "stop" (see docs/demo.md for why).
pub const DEMO_WORLD: &str = include_str!("../recipes/demo-world.toml");

/// Sizes of one demo run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DemoOptions {
    pub out: PathBuf,
    pub quick: bool,
    pub force: bool,
    pub episodes: u64,
    /// Optimizer steps of the base's pretraining (embedded recipes/pretrain-tiny.toml); 0:
    /// no pretraining, the fine-tune starts from the scaffold. Off by default: a base that
    /// steers takes 1800 steps (16 minutes on 2 cores), more than the demo's budgets hold, so
    /// `base` takes one pretrained once instead (docs/demo.md, "The steering route").
    #[serde(default)]
    pub pretrain_steps: u64,
    /// A base checkpoint (folder or Hub id) the fine-tune starts from, in place of the
    /// scaffold and its pretraining: a `litevla pretrain` output, or the real SmolVLM.
    #[serde(default)]
    pub base: Option<String>,
    /// A fine-tuning recipe in place of the embedded recipes/demo.toml (its paths and step
    /// counts are the demo's).
    #[serde(default)]
    pub recipe: Option<PathBuf>,
    /// A world in place of the embedded recipes/demo-world.toml.
    #[serde(default)]
    pub world: Option<PathBuf>,
    pub train_steps: u64,
    pub sim_episodes: u64,
    pub sim_latencies_ms: Vec<u64>,
    pub bench_runs: usize,
}

impl DemoOptions {
    pub fn new(out: PathBuf, quick: bool, force: bool) -> Self {
        if quick {
            DemoOptions {
                out,
                quick,
                force,
                episodes: 16,
                pretrain_steps: 0,
                base: None,
                recipe: None,
                world: None,
                train_steps: 80,
                sim_episodes: 2,
                sim_latencies_ms: vec![0, 500],
                bench_runs: 5,
            }
        } else {
            DemoOptions {
                out,
                quick,
                force,
                episodes: 40,
                pretrain_steps: 0,
                base: None,
                recipe: None,
                world: None,
                train_steps: 200,
                sim_episodes: 10,
                sim_latencies_ms: vec![0, 150, 500, 1000],
                bench_runs: 30,
            }
        }
    }
}

/// One stage as the run manifest records it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StageRecord {
    pub name: String,
    /// sha256 over the stage's parameters and its inputs' hashes: equal means "same work".
    pub key: String,
    pub inputs: BTreeMap<String, String>,
    pub outputs: BTreeMap<String, String>,
    pub seconds: f64,
    pub skipped: bool,
}

/// `demo.json`: every stage, with hashes, so a shipped GGUF traces back to data and recipe.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RunManifest {
    pub tool_version: String,
    pub machine: String,
    pub recipe: String,
    /// The pretraining recipe of the base, as run.
    #[serde(default)]
    pub pretrain_recipe: String,
    pub world: String,
    /// Master seeds and counts of every seeded set of worlds, checked disjoint.
    #[serde(default)]
    pub seeds: BTreeMap<String, SeedSet>,
    pub options: Option<DemoOptions>,
    pub stages: Vec<StageRecord>,
    pub table: Vec<TableRow>,
    pub verdict: Option<bool>,
}

/// Episodes (or scenes) `episode_seed(master, i)` for i in 0..count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeedSet {
    pub master: u64,
    pub count: u64,
}

impl SeedSet {
    fn seeds(self) -> impl Iterator<Item = u64> {
        (0..self.count).map(move |i| episode_seed(self.master, i))
    }
}

/// The record of a given base made by `litevla pretrain` (`summary.json` beside its model
/// folder); `None` for any other checkpoint (the real SmolVLM, a scaffold).
fn given_base_record(model: &Path) -> Result<Option<RunRecord>> {
    match model.parent().map(|run| run.join("summary.json")) {
        Some(f) if model.ends_with(MODEL_DIR) && f.is_file() => read_json(&f).map(Some),
        _ => Ok(None),
    }
}

/// Refuses seed sets that share a world: pretraining scenes, demonstrations and held-out
/// closed-loop episodes must be disjoint.
fn check_disjoint(sets: &BTreeMap<String, SeedSet>) -> Result<()> {
    let mut owner: std::collections::HashMap<u64, &str> = std::collections::HashMap::new();
    for (name, set) in sets {
        for seed in set.seeds() {
            if let Some(other) = owner.insert(seed, name) {
                if other != name {
                    return Err(Error::Invalid(format!(
                        "demo seeds: {name} and {other} share the world of seed {seed}"
                    )));
                }
            }
        }
    }
    Ok(())
}

/// One row of the final table: a policy, how good, how far from FP32, how it drives, how fast.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TableRow {
    pub policy: String,
    pub token_accuracy: Option<f64>,
    pub mae: Option<[f64; 2]>,
    pub baseline_token_accuracy: Option<f64>,
    pub baseline_mae: Option<[f64; 2]>,
    pub agreement_with_fp32: Option<f64>,
    pub gate: Option<bool>,
    /// Success at 0 ms injected latency in closed loop.
    pub sim_success: Option<f64>,
    pub latency_ms: Option<f64>,
    pub bytes: Option<u64>,
}

struct Runner<'a> {
    opts: &'a DemoOptions,
    previous: Vec<StageRecord>,
    manifest: RunManifest,
    bar: &'a ProgressBar,
}

impl Runner<'_> {
    /// Runs `work` unless the last run recorded the same key and its outputs are unchanged.
    fn stage(
        &mut self,
        name: &str,
        params: &str,
        inputs: &[&Path],
        outputs: &[PathBuf],
        work: impl FnOnce() -> Result<()>,
    ) -> Result<bool> {
        self.bar.set_message(name.to_string());
        // Off a terminal the bar draws nothing; these lines say what it would.
        let which = format!(
            "demo: stage {}/{} {name}",
            self.bar.position() + 1,
            self.bar.length().unwrap_or(0)
        );
        crate::progress::note(format_args!("{which} started"));
        let mut h = Sha256::new();
        h.update(name.as_bytes());
        h.update(params.as_bytes());
        let mut ins = BTreeMap::new();
        for i in inputs {
            let d = hash_path(i)?;
            h.update(d.as_bytes());
            ins.insert(self.rel(i), d);
        }
        let key = format!("{:x}", h.finalize());
        let t0 = Instant::now();
        let prev = self
            .previous
            .iter()
            .find(|s| s.name == name && s.key == key);
        let unchanged = !self.opts.force
            && prev.is_some_and(|p| {
                outputs.iter().all(|o| {
                    p.outputs
                        .get(&self.rel(o))
                        .is_some_and(|want| hash_path(o).is_ok_and(|got| &got == want))
                })
            });
        if !unchanged {
            work()?;
        }
        let mut outs = BTreeMap::new();
        for o in outputs {
            outs.insert(self.rel(o), hash_path(o)?);
        }
        let took = t0.elapsed();
        if unchanged {
            crate::progress::note(format_args!("{which} skipped: unchanged"));
        } else {
            crate::progress::note(format_args!(
                "{which} done in {}",
                crate::progress::clock(took)
            ));
        }
        self.manifest.stages.push(StageRecord {
            name: name.into(),
            key,
            inputs: ins,
            outputs: outs,
            seconds: took.as_secs_f64(),
            skipped: unchanged,
        });
        self.save()?;
        self.bar.inc(1);
        Ok(!unchanged)
    }

    fn rel(&self, p: &Path) -> String {
        p.strip_prefix(&self.opts.out)
            .unwrap_or(p)
            .to_string_lossy()
            .into_owned()
    }

    fn save(&self) -> Result<()> {
        let json = serde_json::to_string_pretty(&self.manifest).expect("manifest serializes");
        crate::fsutil::write_atomic(&self.opts.out.join("demo.json"), json.as_bytes())
    }
}

fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!(
        "{} {} ({cores} cores)",
        std::env::consts::OS,
        std::env::consts::ARCH
    )
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Invalid(format!("{}: {e}", path.display())))
}

/// Closed-loop worlds: not the demonstrations' (synthesized with seed 0).
const SIM_SEED: u64 = 1000;

const QUANTS: [Quant; 3] = [Quant::F32, Quant::Q8_0, Quant::Q4KM];

/// Runs the demo into `opts.out`; returns the manifest with the final table.
pub fn run_demo(opts: &DemoOptions, multi: &MultiProgress) -> Result<RunManifest> {
    let out = &opts.out;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let previous = read_json::<RunManifest>(&out.join("demo.json"))
        .map(|m| m.stages)
        .unwrap_or_default();
    let (base, pre_run, data, run, merged, exports, reports) = (
        out.join("checkpoints/tiny-base"),
        out.join("checkpoints/tiny-pretrain"),
        out.join("data/demo"),
        out.join("checkpoints/demo"),
        out.join("checkpoints/demo-merged"),
        out.join("export"),
        out.join("reports"),
    );
    if opts.base.is_some() && opts.pretrain_steps > 0 {
        return Err(Error::Invalid(
            "demo: a given base is not pretrained again (--base or --pretrain-steps)".into(),
        ));
    }
    // The fine-tune's base: a given checkpoint, the pretrained scaffold, or the scaffold itself.
    let given = opts
        .base
        .as_deref()
        .map(crate::model::hub::resolve)
        .transpose()?;
    let pretrained = match &given {
        Some(files) => files.dir.clone(),
        None if opts.pretrain_steps > 0 => pre_run.join(MODEL_DIR),
        None => base.clone(),
    };
    let pre_sets = vec![
        format!("base_model={:?}", base.display().to_string()),
        format!("output={:?}", pre_run.display().to_string()),
        format!("train.max_steps={}", opts.pretrain_steps.max(1)),
        format!("train.eval_every={}", opts.pretrain_steps),
        format!("train.checkpoint_every={}", opts.pretrain_steps),
    ];
    let pre_recipe = PretrainRecipe::parse(
        crate::pretrain::recipe::TINY,
        "embedded pretrain recipe",
        &pre_sets,
    )?;
    let sets = vec![
        format!("base_model={:?}", pretrained.display().to_string()),
        format!("dataset={:?}", data.display().to_string()),
        format!("output={:?}", run.display().to_string()),
        format!("train.max_steps={}", opts.train_steps),
        format!("train.eval_every={}", opts.train_steps),
        format!("train.checkpoint_every={}", opts.train_steps),
    ];
    let (recipe_text, recipe_origin) = crate::fsutil::text_or_embedded(
        opts.recipe.as_deref(),
        crate::train::recipe::DEMO,
        "embedded demo recipe",
    )?;
    let recipe = Recipe::parse(&recipe_text, &recipe_origin, &sets)?;
    let (world_text, world_origin) =
        crate::fsutil::text_or_embedded(opts.world.as_deref(), DEMO_WORLD, "embedded demo world")?;
    let world: SimConfig =
        toml::from_str(&world_text).map_err(|e| Error::Invalid(format!("{world_origin}: {e}")))?;
    let thresholds = recipe.validate.clone().unwrap_or_default();
    // synthesize, fine-tune, merge, sim, bench; scaffold, pretrain; an export and a validate
    // per quant.
    let stages =
        5 + given.is_none() as u64 + (opts.pretrain_steps > 0) as u64 + 2 * QUANTS.len() as u64;
    let mut seeds = BTreeMap::from([
        (
            // Every attempt synthesize may make (it skips episodes the expert fails).
            "demonstrations".to_string(),
            SeedSet {
                master: 0,
                count: opts.episodes * 2 + 16,
            },
        ),
        (
            "closed-loop episodes".to_string(),
            SeedSet {
                master: SIM_SEED,
                count: opts.sim_episodes,
            },
        ),
    ]);
    // A given base made by `litevla pretrain` says which scenes it saw (summary.json beside
    // its model folder); the fine-tune's and closed loop's worlds must not be among them.
    let pretrain_sets = match &given {
        Some(files) => given_base_record(&files.dir)?.map(|r| {
            (
                SeedSet {
                    master: r.scene_seed,
                    count: r.scenes,
                },
                SeedSet {
                    master: r.eval_seed,
                    count: r.eval_scenes as u64,
                },
            )
        }),
        None if opts.pretrain_steps > 0 => Some((
            SeedSet {
                master: pre_recipe.scene_seed,
                count: pre_recipe.train.max_steps * pre_recipe.train.batch_size as u64,
            },
            SeedSet {
                master: pre_recipe.eval_seed,
                count: pre_recipe.qa.eval_scenes as u64,
            },
        )),
        None => None,
    };
    if let Some((scenes, held_out)) = pretrain_sets {
        seeds.extend([
            ("pretrain scenes".to_string(), scenes),
            ("pretrain held-out scenes".to_string(), held_out),
        ]);
    }
    check_disjoint(&seeds)?;
    // The terminal's stage bar; off a terminal the multi hides it and `Runner::stage` prints
    // a line as each stage starts and ends instead.
    let bar = multi.add(ProgressBar::new(stages));
    bar.set_style(
        ProgressStyle::with_template("demo [{elapsed_precise}] {bar:30} {pos}/{len} stages: {msg}")
            .expect("static template"),
    );
    let mut r = Runner {
        opts,
        previous,
        manifest: RunManifest {
            tool_version: env!("CARGO_PKG_VERSION").into(),
            machine: machine(),
            recipe: toml::to_string(&recipe).expect("recipe serializes"),
            pretrain_recipe: if opts.pretrain_steps > 0 {
                toml::to_string(&pre_recipe).expect("recipe serializes")
            } else {
                String::new()
            },
            world: world.to_toml(),
            seeds,
            options: Some(opts.clone()),
            ..Default::default()
        },
        bar: &bar,
    };
    let hidden = ProgressBar::hidden;

    if given.is_none() {
        r.stage(
            "scaffold",
            "tiny seed 0 f32 fan-in",
            &[],
            std::slice::from_ref(&base),
            || {
                write_scaffold_with(
                    Preset::Tiny,
                    &base,
                    0,
                    WeightDtype::F32,
                    InitScheme::FanIn,
                    &hidden(),
                    true,
                )
            },
        )?;
    }
    if opts.pretrain_steps > 0 {
        r.stage(
            "pretrain",
            &r.manifest.pretrain_recipe.clone(),
            &[&base],
            &[pretrained.clone(), pre_run.join("summary.json")],
            || {
                if pre_run.exists() {
                    std::fs::remove_dir_all(&pre_run).map_err(|e| Error::io(&pre_run, e))?;
                }
                pretrain(&pre_recipe, false, true).map(|_| ())
            },
        )?;
    }
    let synth_params = format!(
        "{} episodes seed 0 val 0.2\n{}",
        opts.episodes,
        world.to_toml()
    );
    r.stage(
        "synthesize",
        &synth_params,
        &[],
        std::slice::from_ref(&data),
        || {
            let o = SynthOptions {
                episodes: opts.episodes,
                seed: 0,
                sim: world.clone(),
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
            synthesize(&data, &o, &sbar).map(|_| ())
        },
    )?;
    let adapter = run.join("adapter");
    let eval_file = run.join("eval.json");
    r.stage(
        "fine-tune",
        &r.manifest.recipe.clone(),
        &[&pretrained, &data],
        &[
            adapter.clone(),
            run.join("contract.json"),
            eval_file.clone(),
        ],
        || {
            if run.exists() {
                std::fs::remove_dir_all(&run).map_err(|e| Error::io(&run, e))?;
            }
            let s = fine_tune(&recipe, false, true)?;
            let json = serde_json::to_string_pretty(&s.eval).expect("eval serializes");
            crate::fsutil::write_atomic(&eval_file, json.as_bytes())
        },
    )?;
    r.stage(
        "merge",
        "",
        &[
            &pretrained,
            &run.join("adapter"),
            &run.join("contract.json"),
        ],
        std::slice::from_ref(&merged),
        || {
            merge(
                &MergeOptions {
                    base: pretrained.display().to_string(),
                    adapter: adapter.clone(),
                    out: merged.clone(),
                    contract: Some(run.join("contract.json")),
                    no_contract: false,
                    force: true,
                },
                &hidden(),
            )
            .map(|_| ())
        },
    )?;
    let mut files = BTreeMap::new();
    for q in QUANTS {
        let text = exports.join(format!("demo-{}.gguf", q.suffix()));
        let mmproj_q = if q == Quant::F32 {
            Quant::F32
        } else {
            Quant::F16
        };
        let mmproj = exports.join(format!("mmproj-demo-{}.gguf", mmproj_q.suffix()));
        r.stage(
            &format!("export {}", q.suffix()),
            q.suffix(),
            &[&merged],
            &[text.clone(), mmproj.clone()],
            || {
                export(
                    &ExportOptions {
                        model: merged.clone(),
                        out_dir: exports.clone(),
                        name: Some("demo".into()),
                        quant: q,
                        mmproj_quant: Some(mmproj_q),
                        overrides: Vec::new(),
                        contract: None,
                        threads: 0,
                        imatrix: None,
                    },
                    &hidden(),
                )
                .map(|_| ())
            },
        )?;
        files.insert(q, (text, mmproj));
    }
    // The F32 reference is the merged checkpoint in candle.
    let reference_spec = PolicySpec {
        model: merged.display().to_string(),
        ..Default::default()
    };
    let ds = crate::data::Dataset::open(&data)?;
    let frames = validate::frames(&ds, crate::data::Split::Val, 1, 0)?;
    let mut reports_by_quant = BTreeMap::new();
    let mut answers = validate::Answers::new();
    for q in QUANTS {
        let (text, mmproj) = files[&q].clone();
        let dir = reports.join(format!("validate-{}", q.suffix()));
        let params = format!("{thresholds:?} all val frames");
        let f32_text = files[&Quant::F32].0.clone();
        let inputs: Vec<&Path> = vec![&merged, &text, &mmproj, &data];
        r.stage(
            &format!("validate {}", q.suffix()),
            &params,
            &inputs,
            &[dir.join("report.json")],
            || {
                let specs = validate::Specs {
                    reference: reference_spec.clone(),
                    candidate: PolicySpec {
                        model: text.display().to_string(),
                        mmproj: Some(mmproj.clone()),
                        ..Default::default()
                    },
                    f32_gguf: (q != Quant::F32).then(|| PolicySpec {
                        model: f32_text.display().to_string(),
                        ..Default::default()
                    }),
                };
                let vbar = multi.add(crate::progress::bar(
                    frames.len() as u64,
                    &format!("validate {}", q.suffix()),
                    "frames",
                ));
                let (report, (rd, cd)) = validate::validate(
                    &specs,
                    &frames,
                    &thresholds,
                    (&data.display().to_string(), crate::data::Split::Val),
                    &vbar,
                    &mut answers,
                )?;
                vbar.finish_and_clear();
                validate::write_report(&dir, &report, Some((&rd, &cd)))
            },
        )?;
        reports_by_quant.insert(q, read_json::<Report>(&dir.join("report.json"))?);
    }
    // Closed loop: expert, the constant baseline, FP32 and Q4_K_M, on the demo world,
    // held-out seeds.
    let sim_dir = reports.join("sim");
    let (q4_text, q4_mmproj) = files[&Quant::Q4KM].clone();
    // The constant baseline's command is part of the key (exactly, via Debug): it is all the
    // stage reads of the dataset, so a changed val frame does not rerun the sim.
    let (constant_name, mut constant) = ConstantPolicy::train_median(&ds)?;
    let sim_params = format!(
        "{} episodes {:?} seed {SIM_SEED} {constant:?}",
        opts.sim_episodes, opts.sim_latencies_ms
    );
    r.stage(
        "sim",
        &sim_params,
        &[&merged, &q4_text, &q4_mmproj],
        &[sim_dir.join("sim.json")],
        || {
            let sweep = Sweep {
                cfg: &world,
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
            sweep.run("expert", &mut ExpertPolicy::new(&world), &sbar, &mut rows)?;
            sweep.run(&constant_name, &mut constant, &sbar, &mut rows)?;
            sweep.run(
                "fp32 (candle)",
                open_policy(&reference_spec)?.as_mut(),
                &sbar,
                &mut rows,
            )?;
            let q4 = PolicySpec {
                model: q4_text.display().to_string(),
                mmproj: Some(q4_mmproj.clone()),
                ..Default::default()
            };
            sweep.run(
                "q4_k_m (llama.cpp)",
                open_policy(&q4)?.as_mut(),
                &sbar,
                &mut rows,
            )?;
            sbar.finish_and_clear();
            sweep.write(&sim_dir, &rows).map(|_| ())
        },
    )?;
    let bench_file = reports.join("bench.json");
    r.stage(
        "bench",
        &format!("{} runs", opts.bench_runs),
        &[&q4_text, &q4_mmproj, &data],
        std::slice::from_ref(&bench_file),
        || {
            let mut p = open_policy(&PolicySpec {
                model: q4_text.display().to_string(),
                mmproj: Some(q4_mmproj.clone()),
                ..Default::default()
            })?;
            let imgs: Vec<PathBuf> = frames.iter().take(8).map(|f| f.image.clone()).collect();
            let bbar = multi.add(crate::progress::bar(
                opts.bench_runs as u64,
                "bench",
                "runs",
            ));
            let samples = crate::runtime::bench::measure(
                p.as_mut(),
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
                .write(&reports.join("bench.html"))?;
            crate::fsutil::write_atomic(
                &bench_file,
                serde_json::to_string_pretty(&summary)
                    .expect("summary serializes")
                    .as_bytes(),
            )
        },
    )?;
    bar.finish_and_clear();
    r.manifest.table = table(
        &run.join("eval.json"),
        &reports_by_quant,
        &sim_dir.join("sim.json"),
        &bench_file,
        &files,
    )?;
    // The gate's verdict is on F32 and Q8_0; Q4_K_M is reported, not gated.
    r.manifest.verdict = Some(
        [Quant::F32, Quant::Q8_0]
            .iter()
            .all(|q| reports_by_quant[q].verdict.pass),
    );
    r.save()?;
    crate::fsutil::write_atomic(&out.join("demo.md"), markdown(&r.manifest).as_bytes())?;
    let mut stage_pages = vec![
        (
            pre_run.join("report.html"),
            "pretraining: loss and held-out answers".to_string(),
        ),
        (
            run.join("report.html"),
            "LoRA fine-tune: loss, eval loss and token accuracy".to_string(),
        ),
    ];
    stage_pages.extend(QUANTS.iter().map(|q| {
        (
            reports
                .join(format!("validate-{}", q.suffix()))
                .join("report.html"),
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
        reports.join("bench.html"),
        "bench: latency of the Q4_K_M policy".into(),
    ));
    page(&r.manifest, out, &stage_pages).write(&out.join("demo.html"))?;
    Ok(r.manifest)
}

fn table(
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
    let success = |name: &str| {
        rows.iter()
            .find(|r| r.policy.starts_with(name) && r.latency_ms == Some(0))
            .map(|r| r.summary.success_rate as f64)
    };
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
            sim_success: if *q == Quant::Q4KM {
                success("q4_k_m")
            } else {
                None
            },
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
        opt(r.sim_success, |x| format!("{:.0} %", 100.0 * x)),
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
    "sim success @ 0 ms",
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

/// The demo's page: the gate's verdict, the table, the stages' times, and a link to every
/// stage's own page (path, what it shows) that this run has, relative to `out`.
pub fn page(m: &RunManifest, out: &Path, stage_pages: &[(PathBuf, String)]) -> Page {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_sets_that_share_a_world_are_refused() {
        let set = |master, count| SeedSet { master, count };
        let mut sets = BTreeMap::from([
            ("a".to_string(), set(0, 50)),
            ("b".to_string(), set(1000, 50)),
        ]);
        check_disjoint(&sets).unwrap();
        // The same master seed twice: every world is shared.
        sets.insert("c".into(), set(1000, 3));
        let e = check_disjoint(&sets).unwrap_err().to_string();
        assert!(e.contains("b") && e.contains("c"), "{e}");
    }

    #[test]
    fn a_given_base_brings_its_pretraining_scenes_when_it_has_them() {
        let tmp = tempfile::tempdir().unwrap();
        let model = tmp.path().join(MODEL_DIR);
        std::fs::create_dir(&model).unwrap();
        // Not a `litevla pretrain` output: no record.
        assert!(given_base_record(&model).unwrap().is_none());
        let summary = tmp.path().join("summary.json");
        let record = RunRecord {
            base_model: "scaffold".into(),
            scene_seed: 2000,
            scenes: 28800,
            frames: 28800,
            eval_seed: 3000,
            eval_scenes: 32,
            steps: 1800,
            parameters: 1,
            eval: crate::pretrain::QaEvaluation {
                scenes: 32,
                questions: 32,
                loss: 0.2,
                token_accuracy: 0.9,
                exact: BTreeMap::new(),
                bearing_mae_deg: 2.9,
                bearing_baseline_mae_deg: 17.4,
                bearing_unreadable: 1,
            },
        };
        std::fs::write(&summary, serde_json::to_string(&record).unwrap()).unwrap();
        let r = given_base_record(&model).unwrap().unwrap();
        assert_eq!(
            (r.scene_seed, r.scenes, r.eval_seed, r.eval_scenes),
            (2000, 28800, 3000, 32)
        );
        // Only a folder named as pretraining names its model reads the record beside it.
        assert!(given_base_record(tmp.path()).unwrap().is_none());
        std::fs::write(&summary, "{}").unwrap();
        let e = given_base_record(&model).unwrap_err().to_string();
        assert!(
            e.contains("summary.json") && e.contains("missing field"),
            "{e}"
        );
    }
}
