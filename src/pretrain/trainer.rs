//! The pretraining loop: every weight trainable (FP32), scenes drawn from seeds step by step,
//! a few questions per frame sharing one pass of the vision tower, the fine-tune's AdamW,
//! schedule, clipping, checkpoints, metrics and resume (`crate::train::checkpoint`).

use super::recipe::PretrainRecipe;
use crate::model::smolvlm::{fill_slots, unique_tiles};
use crate::model::{LoadedModel, Mode};
use crate::sim::qa::{parse_bearing, Qa, QuestionKind, Scene};
use crate::sim::{episode_seed, SimConfig};
use crate::train::checkpoint::{
    checkpoints, clip, mix, save_checkpoint, start_or_resume, step_bar, write_run_report,
    MetricsLog, RunPage,
};
use crate::train::optim::AdamW;
use crate::train::trainer::supervised_logits;
use crate::{Error, Result};
use candle_core::{Device, Tensor, Var};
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
    pub scenes: u64,
    pub eval_seed: u64,
    pub eval_scenes: usize,
    pub steps: u64,
    pub parameters: usize,
    pub eval: QaEvaluation,
}

/// One frame ready for the model: its unique tiles and every question as prompt + answer ids.
struct Frame {
    tiles: Tensor,
    slots: usize,
    items: Vec<Item>,
}

struct Item {
    ids: Vec<u32>,
    n_prompt: usize,
    qa: Qa,
}

/// Runs `recipe`; with `resume`, continues from the newest checkpoint in its output folder.
pub fn pretrain(recipe: &PretrainRecipe, resume: bool, progress: bool) -> Result<PretrainSummary> {
    let dev = Device::Cpu;
    let out = &recipe.output;
    if !resume && out.join("metrics.jsonl").exists() {
        return Err(Error::NotEmpty(out.clone()));
    }
    let cfg = &recipe.world;
    let t = &recipe.train;
    let n_scenes = t.max_steps * t.batch_size as u64;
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
    let (lm, vars) = LoadedModel::load_trainable(&recipe.base_model, &dev)?;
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
        .map(|(k, s)| prepare(&lm, s, cfg, questions(s, k as u64)))
        .collect::<Result<_>>()?;

    let mut opt = AdamW::new(&plain)?;
    let mut state = start_or_resume(out, resume, recipe.seed, &mut opt, |ck| {
        load_weights(&ck.join(WEIGHTS), &vars)
    })?;
    let mut metrics = MetricsLog::open(&out.join("metrics.jsonl"), state.step)?;
    let total = t.max_steps;
    let bar = step_bar(total, state.step, progress);
    let t_train = Instant::now();
    let start_step = state.step;
    let mut last_loss = state.losses.last().map_or(f64::NAN, |l| l.1);
    let mut last_eval = None;
    while state.step < total {
        let step = state.step;
        let lr = recipe.schedule.lr_at(recipe.optimizer.lr, step, total);
        // Scene k belongs to step k / batch_size: a resumed run sees the same frames.
        let first = step * t.batch_size as u64;
        let mut sum: Option<Tensor> = None;
        let mut count = 0usize;
        for k in first..first + t.batch_size as u64 {
            let scene = &train_scenes[k as usize];
            let frame = prepare(&lm, scene, cfg, questions(scene, k))?;
            let frozen_tower = step < t.frozen_tower_steps;
            let (nll, n) = frame_nll(&lm, &frame, Mode::Train, frozen_tower)?;
            count += n;
            sum = Some(match sum {
                Some(s) => (s + nll)?,
                None => nll,
            });
        }
        let loss = (sum.expect("batch_size >= 1") / count as f64)?;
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
        var.set(t)?;
    }
    Ok(())
}

/// Renders the scene and tokenizes each question as a chat turn and its answer (with a
/// leading space, as SmolVLM answers, then `<end_of_utterance>`).
fn prepare(lm: &LoadedModel, scene: &Scene, cfg: &SimConfig, qas: Vec<Qa>) -> Result<Frame> {
    let pixels = lm.processor.pixels(&scene.render(cfg))?;
    let tiles = unique_tiles(&pixels)?;
    let slots = pixels.tensor.dim(0)?;
    let tok = lm.processor.tokenizer();
    let items = qas
        .into_iter()
        .map(|qa| {
            let prompt = lm.processor.prompt(&qa.question, &pixels.grid)?;
            let mut ids = lm.processor.tokenize(&prompt)?;
            let n_prompt = ids.len();
            let answer = tok
                .encode(format!(" {}", qa.answer), false)
                .map_err(|e| Error::Invalid(format!("tokenizing {:?}: {e}", qa.answer)))?;
            ids.extend(answer.get_ids());
            ids.push(lm.processor.end_of_utterance());
            Ok(Item { ids, n_prompt, qa })
        })
        .collect::<Result<_>>()?;
    Ok(Frame {
        tiles,
        slots,
        items,
    })
}

/// Summed answer-token NLL over the frame's questions, and how many tokens it sums.
fn frame_nll(
    lm: &LoadedModel,
    f: &Frame,
    mode: Mode,
    frozen_tower: bool,
) -> Result<(Tensor, usize)> {
    let per_tile = if frozen_tower {
        let tower = lm.model.vision.forward(&f.tiles, Mode::Infer)?.detach();
        lm.model.connector.forward(&tower)?
    } else {
        lm.model.image_features(&f.tiles, mode)?
    };
    let features = fill_slots(per_tile, f.slots)?;
    let mut sum: Option<Tensor> = None;
    let mut count = 0;
    for it in &f.items {
        let logits = supervised_logits(&lm.model, &it.ids, it.n_prompt, &features, mode)?;
        let target = Tensor::new(&it.ids[it.n_prompt..], logits.device())?;
        let n = target.dim(0)?;
        let nll = (candle_nn::loss::cross_entropy(&logits, &target)? * n as f64)?;
        count += n;
        sum = Some(match sum {
            Some(s) => (s + nll)?,
            None => nll,
        });
    }
    Ok((sum.expect("questions_per_frame >= 1"), count))
}

fn evaluate(lm: &LoadedModel, frames: &[Frame]) -> Result<QaEvaluation> {
    let (mut nll, mut tokens, mut hits) = (0.0f64, 0usize, 0usize);
    let mut exact: BTreeMap<QuestionKind, (usize, usize)> = BTreeMap::new();
    let (mut bearing_err, mut baseline_err, mut n_bearing, mut unreadable) =
        (0.0f64, 0.0f64, 0usize, 0usize);
    let tok = lm.processor.tokenizer();
    let mut questions = 0;
    for f in frames {
        let features = fill_slots(lm.model.image_features(&f.tiles, Mode::Infer)?, f.slots)?;
        for it in &f.items {
            questions += 1;
            let logits =
                supervised_logits(&lm.model, &it.ids, it.n_prompt, &features, Mode::Infer)?;
            let want = &it.ids[it.n_prompt..];
            let target = Tensor::new(want, logits.device())?;
            nll += candle_nn::loss::cross_entropy(&logits, &target)?.to_scalar::<f32>()? as f64
                * want.len() as f64;
            let pred = logits.argmax(candle_core::D::Minus1)?.to_vec1::<u32>()?;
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
