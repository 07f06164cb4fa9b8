//! The pretraining loop: every weight trainable (FP32), scenes drawn from seeds step by step,
//! a few questions per frame sharing one pass of the vision tower, the fine-tune's AdamW,
//! schedule, clipping, checkpoints, metrics and resume (`crate::train::checkpoint`).

use super::recipe::PretrainRecipe;
use crate::model::image::TileGrid;
use crate::model::smolvlm::{fill_slots, unique_tiles};
use crate::model::{LoadedModel, Mode};
use crate::sim::qa::{parse_bearing, Qa, QuestionKind, Scene};
use crate::sim::{episode_seed, SimConfig};
use crate::train::checkpoint::{
    checkpoints, clip, mix, save_checkpoint, start_or_resume, step_bar, write_run_report,
    MetricsLog, RunPage,
};
use crate::train::optim::AdamW;
use crate::train::trainer::{supervised_logits, token_nll, Supervised, EVAL_CHUNK};
use crate::{Error, Result};
use candle_core::{Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The pretrained checkpoint inside the run folder.
pub const MODEL_DIR: &str = "model";
const WEIGHTS: &str = "model.safetensors";

/// Held-out metrics: teacher-forced, the argmax at each answer position after the true prefix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QaEvaluation {
    pub scenes: usize,
    pub questions: usize,
    /// Mean NLL per answer token.
    pub loss: f64,
    /// Answer tokens (end token included) whose argmax is the truth.
    pub token_accuracy: f64,
    /// Per question kind: the share of answers whose every token is right.
    pub exact: BTreeMap<String, f64>,
    /// "where is X?" about objects in view: mean |stated - true| bearing in degrees; an
    /// answer that states no bearing counts as "ahead".
    pub bearing_mae_deg: f64,
    /// The same for the constant answer "ahead" (the best constant: bearings are symmetric).
    pub bearing_baseline_mae_deg: f64,
    /// Of those answers, how many stated no readable bearing.
    pub bearing_unreadable: usize,
}

/// The pretraining page: the held-out answers, bearing against the constant "ahead".
fn run_page(e: &QaEvaluation, steps: u64) -> RunPage<'static> {
    let mut rows = vec![
        vec![
            "loss (answer-token NLL)".into(),
            format!("{:.4}", e.loss),
            String::new(),
        ],
        vec![
            "token accuracy".into(),
            format!("{:.3}", e.token_accuracy),
            String::new(),
        ],
        vec![
            "bearing MAE (degrees)".into(),
            format!("{:.1}", e.bearing_mae_deg),
            format!("{:.1} (constant \"ahead\")", e.bearing_baseline_mae_deg),
        ],
        vec![
            "unreadable bearings".into(),
            e.bearing_unreadable.to_string(),
            String::new(),
        ],
    ];
    rows.extend(e.exact.iter().map(|(k, v)| {
        vec![
            format!("exact answers: {k}"),
            format!("{v:.3}"),
            String::new(),
        ]
    }));
    RunPage {
        title: "Pretraining on scene questions",
        loss: "answer-token NLL",
        verdict: format!(
            "after {steps} steps on {} held-out scenes ({} questions): bearing MAE {:.1} degrees against {:.1} for the constant \"ahead\", token accuracy {:.3}",
            e.scenes, e.questions, e.bearing_mae_deg, e.bearing_baseline_mae_deg, e.token_accuracy
        ),
        head: &["metric", "model", "baseline"],
        rows,
    }
}

#[derive(Debug)]
pub struct PretrainSummary {
    pub output: PathBuf,
    /// `output/model`: the pretrained checkpoint in HF layout.
    pub model: PathBuf,
    pub steps: u64,
    pub final_loss: f64,
    pub eval: QaEvaluation,
    pub parameters: usize,
    pub step_seconds: f64,
    pub frames_per_step: usize,
}

/// `summary.json` in the run folder: what was trained on what, for manifests.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunRecord {
    pub base_model: String,
    pub scene_seed: u64,
    /// Distinct training scenes (the pool, when `train.scene_pool` is set).
    pub scenes: u64,
    /// Frames trained on: steps x batch size.
    #[serde(default)]
    pub frames: u64,
    pub eval_seed: u64,
    pub eval_scenes: usize,
    pub steps: u64,
    pub parameters: usize,
    pub eval: QaEvaluation,
}

/// A rendered scene ready for the vision path: its unique tiles, the image slots of its
/// prompt, and the prompt's image block.
struct View {
    tiles: Tensor,
    slots: usize,
    grid: TileGrid,
}

/// A question of a frame as prompt + answer ids.
struct Item {
    ids: Vec<u32>,
    n_prompt: usize,
    qa: Qa,
}

/// One held-out frame: its view and every question.
struct Frame {
    view: View,
    items: Vec<Item>,
}

/// Which scene of the pool the run's k-th frame shows: each epoch of the pool in its own
/// seeded order (a function of k, so a resumed run sees the same frames).
struct PoolOrder {
    seed: u64,
    pool: u64,
    epoch: Option<(u64, Vec<u64>)>,
}

impl PoolOrder {
    fn scene(&mut self, k: u64) -> usize {
        if self.pool == 0 {
            return k as usize;
        }
        let epoch = k / self.pool;
        if self.epoch.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut order: Vec<u64> = (0..self.pool).collect();
            order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(self.seed, epoch)));
            self.epoch = Some((epoch, order));
        }
        self.epoch.as_ref().expect("set").1[(k % self.pool) as usize] as usize
    }
}

/// Runs `recipe` on `dev`; with `resume`, continues from the newest checkpoint in its output
/// folder.
pub fn pretrain(
    recipe: &PretrainRecipe,
    resume: bool,
    progress: bool,
    dev: &Device,
) -> Result<PretrainSummary> {
    let out = &recipe.output;
    if !resume && out.join("metrics.jsonl").exists() {
        return Err(Error::NotEmpty(out.clone()));
    }
    let cfg = &recipe.world;
    let t = &recipe.train;
    let n_scenes = match t.scene_pool {
        0 => t.max_steps * t.batch_size as u64,
        pool => pool,
    };
    // Every scene of the run is drawn before any compute (layouts only, no rendering), so a
    // world that cannot place its objects fails here, naming the seed.
    let scene_of = |master: u64, k: u64| {
        Scene::sample(episode_seed(master, k), cfg).map_err(|e| Error::Config {
            path: "pretrain recipe [world]".into(),
            msg: format!("scene {k} of master seed {master}: {e}"),
        })
    };
    let train_scenes: Vec<Scene> = (0..n_scenes)
        .map(|k| scene_of(recipe.scene_seed, k))
        .collect::<Result<_>>()?;
    let eval_scenes: Vec<Scene> = (0..recipe.qa.eval_scenes as u64)
        .map(|k| scene_of(recipe.eval_seed, k))
        .collect::<Result<_>>()?;
    // The loader refuses a config whose model_type is not idefics3.
    let (lm, vars) = LoadedModel::load_trainable(&recipe.base_model, dev)?;
    let parameters = vars.iter().map(|(_, v)| v.elem_count()).sum();
    let plain: Vec<Var> = vars.iter().map(|(_, v)| v.clone()).collect();
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;

    let questions = |scene: &Scene, k: u64| {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(recipe.seed, scene.seed ^ k));
        scene.questions(cfg, recipe.qa.questions_per_frame, &mut rng)
    };
    let eval_frames: Vec<Frame> = eval_scenes
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let view = render(&lm, s, cfg)?;
            let items = tokenize(&lm, &view.grid, questions(s, k as u64))?;
            Ok(Frame { view, items })
        })
        .collect::<Result<_>>()?;
    let mut order = PoolOrder {
        seed: recipe.seed,
        pool: t.scene_pool,
        epoch: None,
    };
    // Pooled scenes' tower outputs while the tower is frozen (it does not change meanwhile).
    let mut towers: BTreeMap<usize, (Tensor, usize, TileGrid)> = BTreeMap::new();

    let mut opt = AdamW::new(&plain)?;
    let mut state = start_or_resume(out, resume, recipe.seed, &mut opt, |ck| {
        load_weights(&ck.join(WEIGHTS), &vars)
    })?;
    let mut metrics = MetricsLog::open(&out.join("metrics.jsonl"), state.step)?;
    let total = t.max_steps;
    let bar = step_bar("pretrain", total, state.step, progress);
    let t_train = Instant::now();
    let start_step = state.step;
    let mut last_loss = state.losses.last().map_or(f64::NAN, |l| l.1);
    let mut last_eval = None;
    while state.step < total {
        let step = state.step;
        let lr = recipe.schedule.lr_at(recipe.optimizer.lr, step, total);
        // Frame k belongs to step k / batch_size: a resumed run sees the same frames.
        let first = step * t.batch_size as u64;
        let frozen_tower = step < t.frozen_tower_steps;
        let mut frames = Vec::with_capacity(t.batch_size);
        for k in first..first + t.batch_size as u64 {
            let idx = order.scene(k);
            let scene = &train_scenes[idx];
            let (per_tile, slots, grid) = if frozen_tower {
                let fresh = |lm: &LoadedModel| -> Result<_> {
                    let v = render(lm, scene, cfg)?;
                    let tower = lm.model.vision.forward(&v.tiles, Mode::Infer)?.detach();
                    Ok((tower, v.slots, v.grid))
                };
                let (tower, slots, grid) = if t.scene_pool > 0 {
                    match towers.get(&idx) {
                        Some(hit) => hit.clone(),
                        None => {
                            let got = fresh(&lm)?;
                            towers.insert(idx, got.clone());
                            got
                        }
                    }
                } else {
                    fresh(&lm)?
                };
                (lm.model.connector.forward(&tower)?, slots, grid)
            } else {
                let v = render(&lm, scene, cfg)?;
                (
                    lm.model.image_features(&v.tiles, Mode::Train)?,
                    v.slots,
                    v.grid,
                )
            };
            let items = tokenize(&lm, &grid, questions(scene, k))?;
            frames.push((fill_slots(per_tile, slots)?, items));
        }
        if !frozen_tower {
            towers.clear();
        }
        let (logits, targets) = answer_logits(&lm, &frames, Mode::Train)?;
        let loss = (token_nll(&logits, &targets)?.sum_all()? / targets.len() as f64)?;
        last_loss = loss.to_scalar::<f32>()? as f64;
        let grads = loss.backward()?;
        let mut g: Vec<Tensor> = plain
            .iter()
            .map(|v| match grads.get(v.as_tensor()) {
                Some(g) => Ok(g.clone()),
                // A weight the batch did not reach (e.g. an unused token row's neighbours).
                None => v.zeros_like(),
            })
            .collect::<candle_core::Result<_>>()?;
        clip(&mut g, recipe.optimizer.max_grad_norm)?;
        opt.step(&plain, &g, lr, &recipe.optimizer)?;
        let mut row = state.record_step(last_loss, lr, (start_step, t.batch_size), t_train, &bar);
        let is_last = state.step == total;
        let every = |n: u64| n > 0 && state.step.is_multiple_of(n);
        if every(t.eval_every) || is_last {
            let e = evaluate(&lm, &eval_frames)?;
            row["eval"] = serde_json::to_value(&e).expect("serializes");
            last_eval = Some(e);
        }
        if state.step.is_multiple_of(t.log_every) || is_last || row.get("eval").is_some() {
            metrics.write(&row)?;
        }
        if every(t.checkpoint_every) || is_last {
            let kept = save_checkpoint(out, &state, &opt, |dir| save_weights(&vars, dir))?;
            // Each checkpoint holds the whole model and its optimizer state: keep the newest.
            for (_, old) in checkpoints(out)? {
                if old != kept {
                    std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
                }
            }
        }
    }
    bar.finish_and_clear();
    let step_seconds = t_train.elapsed().as_secs_f64() / (state.step - start_step).max(1) as f64;
    let eval = match last_eval {
        Some(e) => e,
        None => evaluate(&lm, &eval_frames)?,
    };
    // The checkpoint in HF layout: the base's side files, every weight as trained.
    let model_dir = out.join(MODEL_DIR);
    let staging = crate::fsutil::StagedDir::begin(&model_dir, true, "pretrain")?;
    save_weights(&vars, staging.path())?;
    for name in crate::model::merge::SIDE_FILES {
        let src = lm.files.dir.join(name);
        if src.is_file() {
            let dst = staging.path().join(name);
            std::fs::copy(&src, &dst).map_err(|e| Error::io(&src, e))?;
        }
    }
    staging.commit()?;
    write_run_report(out, &state.losses, run_page(&eval, state.step))?;
    let record = RunRecord {
        base_model: recipe.base_model.clone(),
        scene_seed: recipe.scene_seed,
        scenes: n_scenes,
        frames: state.step * t.batch_size as u64,
        eval_seed: recipe.eval_seed,
        eval_scenes: recipe.qa.eval_scenes,
        steps: state.step,
        parameters,
        eval: eval.clone(),
    };
    crate::fsutil::write_atomic(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&record)
            .expect("record serializes")
            .as_bytes(),
    )?;
    Ok(PretrainSummary {
        output: out.clone(),
        model: model_dir,
        steps: state.step,
        final_loss: last_loss,
        eval,
        parameters,
        step_seconds,
        frames_per_step: t.batch_size,
    })
}

fn save_weights(vars: &[(String, Var)], dir: &Path) -> Result<()> {
    let map: std::collections::HashMap<String, Tensor> = vars
        .iter()
        .map(|(n, v)| (n.clone(), v.as_tensor().clone()))
        .collect();
    crate::fsutil::save_safetensors_atomic(&map, &dir.join(WEIGHTS))
}

fn load_weights(path: &Path, vars: &[(String, Var)]) -> Result<()> {
    let saved = candle_core::safetensors::load(path, &Device::Cpu)?;
    for (name, var) in vars {
        let t = saved.get(name).ok_or_else(|| Error::Tensor {
            path: path.display().to_string(),
            name: name.clone(),
            msg: "missing".into(),
        })?;
        var.set(&t.to_device(var.device())?)?;
    }
    Ok(())
}

/// Renders the scene for the vision path.
fn render(lm: &LoadedModel, scene: &Scene, cfg: &SimConfig) -> Result<View> {
    let pixels = lm.processor.pixels(&scene.render(cfg))?;
    Ok(View {
        tiles: unique_tiles(&pixels)?,
        slots: pixels.tensor.dim(0)?,
        grid: pixels.grid,
    })
}

/// Tokenizes each question as a chat turn and its answer (with a leading space, as SmolVLM
/// answers, then `<end_of_utterance>`).
fn tokenize(lm: &LoadedModel, grid: &TileGrid, qas: Vec<Qa>) -> Result<Vec<Item>> {
    let tok = lm.processor.tokenizer();
    qas.into_iter()
        .map(|qa| {
            let prompt = lm.processor.prompt(&qa.question, grid)?;
            let mut ids = lm.processor.tokenize(&prompt)?;
            let n_prompt = ids.len();
            let answer = tok
                .encode(format!(" {}", qa.answer), false)
                .map_err(|e| Error::Invalid(format!("tokenizing {:?}: {e}", qa.answer)))?;
            ids.extend(answer.get_ids());
            ids.push(lm.processor.end_of_utterance());
            Ok(Item { ids, n_prompt, qa })
        })
        .collect()
}

/// Logits at every answer position of every question of the frames (per-slot features and
/// items), in one batched pass, and the answer tokens.
fn answer_logits<I: AsRef<[Item]>>(
    lm: &LoadedModel,
    frames: &[(Tensor, I)],
    mode: Mode,
) -> Result<(Tensor, Vec<u32>)> {
    let seqs: Vec<Supervised> = frames
        .iter()
        .flat_map(|(f, items)| {
            items.as_ref().iter().map(move |it| Supervised {
                ids: &it.ids,
                n_prompt: it.n_prompt,
                features: f,
            })
        })
        .collect();
    supervised_logits(&lm.model, &seqs, mode)
}

fn evaluate(lm: &LoadedModel, frames: &[Frame]) -> Result<QaEvaluation> {
    let (mut nll, mut tokens, mut hits) = (0.0f64, 0usize, 0usize);
    let mut exact: BTreeMap<QuestionKind, (usize, usize)> = BTreeMap::new();
    let (mut bearing_err, mut baseline_err, mut n_bearing, mut unreadable) =
        (0.0f64, 0.0f64, 0usize, 0usize);
    let tok = lm.processor.tokenizer();
    let mut questions = 0;
    for chunk in frames.chunks(EVAL_CHUNK) {
        let paired = chunk
            .iter()
            .map(|f| {
                let per_tile = lm.model.image_features(&f.view.tiles, Mode::Infer)?;
                Ok((fill_slots(per_tile, f.view.slots)?, f.items.as_slice()))
            })
            .collect::<Result<Vec<_>>>()?;
        let (all, targets) = answer_logits(lm, &paired, Mode::Infer)?;
        let nll_rows = token_nll(&all, &targets)?.to_vec1::<f32>()?;
        let pred_all = all.argmax(candle_core::D::Minus1)?.to_vec1::<u32>()?;
        let mut row = 0;
        for it in chunk.iter().flat_map(|f| &f.items) {
            questions += 1;
            let want = &it.ids[it.n_prompt..];
            let pred = &pred_all[row..row + want.len()];
            nll += nll_rows[row..row + want.len()]
                .iter()
                .map(|&x| x as f64)
                .sum::<f64>();
            row += want.len();
            let right = pred.iter().zip(want).filter(|(p, w)| p == w).count();
            hits += right;
            tokens += want.len();
            let e = exact.entry(it.qa.kind).or_default();
            e.0 += (right == want.len()) as usize;
            e.1 += 1;
            if let Some(truth) = it.qa.bearing_deg {
                let text = tok
                    .decode(&pred[..pred.len() - 1], true)
                    .map_err(|e| Error::Invalid(format!("decoding an answer: {e}")))?;
                let stated = parse_bearing(&text);
                unreadable += stated.is_none() as usize;
                bearing_err += (stated.unwrap_or(0.0) - truth).abs() as f64;
                baseline_err += truth.abs() as f64;
                n_bearing += 1;
            }
        }
    }
    let per = |x: f64| x / n_bearing.max(1) as f64;
    Ok(QaEvaluation {
        scenes: frames.len(),
        questions,
        loss: nll / tokens.max(1) as f64,
        token_accuracy: hits as f64 / tokens.max(1) as f64,
        exact: exact
            .into_iter()
            .map(|(k, (r, n))| (k.name().to_string(), r as f64 / n as f64))
            .collect(),
        bearing_mae_deg: per(bearing_err),
        bearing_baseline_mae_deg: per(baseline_err),
        bearing_unreadable: unreadable,
    })
}

#[cfg(test)]
mod tests {
    use super::PoolOrder;
    use std::collections::BTreeSet;

    #[test]
    fn each_epoch_shows_every_pooled_scene_once_in_its_own_order() {
        let mut order = PoolOrder {
            seed: 7,
            pool: 5,
            epoch: None,
        };
        let epochs: Vec<Vec<usize>> = (0..3)
            .map(|e| (e * 5..e * 5 + 5).map(|k| order.scene(k)).collect())
            .collect();
        for e in &epochs {
            assert_eq!(e.iter().copied().collect::<BTreeSet<_>>().len(), 5, "{e:?}");
            assert!(e.iter().all(|&s| s < 5));
        }
        assert!(
            epochs[0] != epochs[1] || epochs[1] != epochs[2],
            "{epochs:?}"
        );
        // A function of k: asked again out of order (as after a resume), the same scene.
        assert_eq!(order.scene(3), epochs[0][3]);
        let mut fresh = PoolOrder {
            seed: 7,
            pool: 0,
            epoch: None,
        };
        assert_eq!(fresh.scene(12), 12);
    }
}
