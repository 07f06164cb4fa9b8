//! A demo run's plan, made before any stage runs: where every stage writes, the recipes and
//! world it runs with (embedded or given), and the seed sets of every world it draws, checked
//! disjoint.

use super::manifest::{read_json, DemoOptions, RunManifest, SeedSet};
use crate::model::hub::CheckpointFiles;
use crate::pretrain::{PretrainRecipe, RunRecord, MODEL_DIR};
use crate::sim::SimConfig;
use crate::thresholds::Thresholds;
use crate::train::Recipe;
use crate::{Error, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The world the demo's demonstrations come from: one object per room, a neutral look, a
/// third of the tasks "stop" (see docs/demo.md for why).
pub const DEMO_WORLD: &str = include_str!("../../recipes/demo-world.toml");

/// Closed-loop worlds: not the demonstrations' (synthesized with seed 0).
pub(super) const SIM_SEED: u64 = 1000;

/// Master seed of DAgger round k's worlds is this plus k (apart from the demonstrations',
/// the closed loop's and the committed base's pretraining scenes, 2000 and 3000).
pub(super) const DAGGER_SEED: u64 = 4000;

/// A DAgger run's limit in simulated seconds (the expert needs about 7 s on the demo world).
pub(super) const DAGGER_RUN_S: f32 = 15.0;

/// One fine-tune and its merge. Round 0 trains on the demonstrations; round k > 0 on round
/// k - 1's data plus the expert's labels along round k - 1's policy's runs (DAgger). The last
/// round writes `Paths::run` and `Paths::merged`, which everything after it reads.
pub(super) struct Round {
    pub data: PathBuf,
    pub run: PathBuf,
    pub merged: PathBuf,
    pub recipe: Recipe,
}

/// Where each stage writes, under the demo's output folder.
pub(super) struct Paths {
    pub base: PathBuf,
    pub pre_run: PathBuf,
    pub data: PathBuf,
    pub run: PathBuf,
    pub merged: PathBuf,
    pub exports: PathBuf,
    pub reports: PathBuf,
}

pub(super) struct Plan<'a> {
    pub opts: &'a DemoOptions,
    pub paths: Paths,
    /// The base given with `--base`, resolved.
    pub given: Option<CheckpointFiles>,
    /// The fine-tune's base: the given checkpoint, the pretrained scaffold, or the scaffold.
    pub pretrained: PathBuf,
    pub pre_recipe: PretrainRecipe,
    /// The fine-tunes, in order (one without DAgger).
    pub rounds: Vec<Round>,
    pub world: SimConfig,
    pub thresholds: Thresholds,
    pub seeds: BTreeMap<String, SeedSet>,
}

impl<'a> Plan<'a> {
    pub fn new(opts: &'a DemoOptions) -> Result<Self> {
        let out = &opts.out;
        let paths = Paths {
            base: out.join("checkpoints/tiny-base"),
            pre_run: out.join("checkpoints/tiny-pretrain"),
            data: out.join("data/demo"),
            run: out.join("checkpoints/demo"),
            merged: out.join("checkpoints/demo-merged"),
            exports: out.join("export"),
            reports: out.join("reports"),
        };
        if opts.base.is_some() && opts.pretrain_steps > 0 {
            return Err(Error::Invalid(
                "demo: a given base is not pretrained again (--base or --pretrain-steps)".into(),
            ));
        }
        let given = opts
            .base
            .as_deref()
            .map(crate::model::hub::resolve)
            .transpose()?;
        let pretrained = match &given {
            Some(files) => files.dir.clone(),
            None if opts.pretrain_steps > 0 => paths.pre_run.join(MODEL_DIR),
            None => paths.base.clone(),
        };
        let pre_sets = vec![
            format!("base_model={:?}", paths.base.display().to_string()),
            format!("output={:?}", paths.pre_run.display().to_string()),
            format!("train.max_steps={}", opts.pretrain_steps.max(1)),
            format!("train.eval_every={}", opts.pretrain_steps),
            format!("train.checkpoint_every={}", opts.pretrain_steps),
        ];
        let pre_recipe = PretrainRecipe::parse(
            crate::pretrain::recipe::TINY,
            "embedded pretrain recipe",
            &pre_sets,
        )?;
        let (recipe_text, recipe_origin) = crate::fsutil::text_or_embedded(
            opts.recipe.as_deref(),
            crate::train::recipe::DEMO,
            "embedded demo recipe",
        )?;
        let rounds = (0..=opts.dagger_rounds)
            .map(|k| {
                let (run, merged) = if k == opts.dagger_rounds {
                    (paths.run.clone(), paths.merged.clone())
                } else {
                    (
                        out.join(format!("checkpoints/demo-round{k}")),
                        out.join(format!("checkpoints/demo-round{k}-merged")),
                    )
                };
                let data = match k {
                    0 => paths.data.clone(),
                    _ => out.join(format!("data/demo-dagger{k}")),
                };
                let sets = vec![
                    format!("base_model={:?}", pretrained.display().to_string()),
                    format!("dataset={:?}", data.display().to_string()),
                    format!("output={:?}", run.display().to_string()),
                    format!("train.max_steps={}", opts.train_steps),
                    format!("train.eval_every={}", opts.train_steps),
                    format!("train.checkpoint_every={}", opts.train_steps),
                ];
                let recipe = Recipe::parse(&recipe_text, &recipe_origin, &sets)?;
                Ok(Round {
                    data,
                    run,
                    merged,
                    recipe,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let (world_text, world_origin) = crate::fsutil::text_or_embedded(
            opts.world.as_deref(),
            DEMO_WORLD,
            "embedded demo world",
        )?;
        let world: SimConfig = toml::from_str(&world_text)
            .map_err(|e| Error::Invalid(format!("{world_origin}: {e}")))?;
        let thresholds = rounds[0].recipe.validate.clone().unwrap_or_default();
        let mut plan = Plan {
            opts,
            paths,
            given,
            pretrained,
            pre_recipe,
            rounds,
            world,
            thresholds,
            seeds: BTreeMap::new(),
        };
        plan.seeds = plan.seed_sets()?;
        Ok(plan)
    }

    /// Every seeded set of worlds the run draws, refused when two share a world.
    fn seed_sets(&self) -> Result<BTreeMap<String, SeedSet>> {
        let opts = self.opts;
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
        seeds.extend((1..=opts.dagger_rounds).map(|k| {
            (
                format!("DAgger round {k} runs"),
                SeedSet {
                    master: DAGGER_SEED + k,
                    count: opts.dagger_runs,
                },
            )
        }));
        // A given base made by `litevla pretrain` says which scenes it saw (summary.json
        // beside its model folder); the fine-tune's and closed loop's worlds must not be among
        // them.
        let pre = &self.pre_recipe;
        let pretrain_sets = match &self.given {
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
                    master: pre.scene_seed,
                    count: pre.train.max_steps * pre.train.batch_size as u64,
                },
                SeedSet {
                    master: pre.eval_seed,
                    count: pre.qa.eval_scenes as u64,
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
        Ok(seeds)
    }

    /// The last fine-tune: the policy the exports and judging stages read.
    pub fn last(&self) -> &Round {
        self.rounds.last().expect("at least one round")
    }

    /// The manifest this run starts from: what it runs with, no stage yet.
    pub fn manifest(&self) -> RunManifest {
        RunManifest {
            tool_version: env!("CARGO_PKG_VERSION").into(),
            machine: machine(),
            recipe: toml::to_string(&self.last().recipe).expect("recipe serializes"),
            pretrain_recipe: if self.opts.pretrain_steps > 0 {
                toml::to_string(&self.pre_recipe).expect("recipe serializes")
            } else {
                String::new()
            },
            world: self.world.to_toml(),
            seeds: self.seeds.clone(),
            options: Some(self.opts.clone()),
            ..Default::default()
        }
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
    fn dagger_rounds_chain_their_data_and_the_last_round_writes_what_the_judges_read() {
        let tmp = tempfile::tempdir().unwrap();
        let mut opts = DemoOptions::new(tmp.path().to_path_buf(), true, false);
        opts.dagger_rounds = 2;
        opts.dagger_runs = 7;
        let plan = Plan::new(&opts).unwrap();
        let rel = |p: &Path| p.strip_prefix(tmp.path()).unwrap().display().to_string();
        let rounds: Vec<_> = plan
            .rounds
            .iter()
            .map(|r| (rel(&r.data), rel(&r.run), rel(&r.merged)))
            .collect();
        let want = [
            (
                "data/demo",
                "checkpoints/demo-round0",
                "checkpoints/demo-round0-merged",
            ),
            (
                "data/demo-dagger1",
                "checkpoints/demo-round1",
                "checkpoints/demo-round1-merged",
            ),
            (
                "data/demo-dagger2",
                "checkpoints/demo",
                "checkpoints/demo-merged",
            ),
        ];
        let want: Vec<_> = want
            .iter()
            .map(|&(d, r, m)| (d.to_string(), r.to_string(), m.to_string()))
            .collect();
        assert_eq!(rounds, want);
        for r in &plan.rounds {
            assert_eq!(r.recipe.dataset, r.data);
            assert_eq!(r.recipe.output, r.run);
        }
        assert_eq!(plan.last().merged, plan.paths.merged);
        assert_eq!(
            plan.seeds["DAgger round 2 runs"],
            SeedSet {
                master: DAGGER_SEED + 2,
                count: 7
            }
        );
        // Without DAgger, one round: the demonstrations into the plain paths.
        opts.dagger_rounds = 0;
        let plan = Plan::new(&opts).unwrap();
        assert_eq!(plan.rounds.len(), 1);
        assert_eq!(plan.last().data, plan.paths.data);
        assert!(!plan.seeds.keys().any(|k| k.starts_with("DAgger")));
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
