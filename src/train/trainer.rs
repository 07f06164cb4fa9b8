//! The training loop: prepare examples (frozen-vision features computed once and cached),
//! then AdamW steps on the LoRA factors, with validation, metrics and resumable checkpoints.

use super::checkpoint::{
    clip, mix, sample_index, start_or_resume, step_bar, write_run_report, MetricsLog, RunPage,
    TrainState,
};
use super::optim::AdamW;
use super::recipe::Recipe;
use crate::action::{Action, ActionCodec, ActionContract, DIMS};
use crate::artifact::{QuantizedBase, QUANTIZED_BASE_FILE};
use crate::data::{ActionStats, Dataset, Split};
use crate::model::generate::greedy_among;
use crate::model::lora::LoraAdapter;
use crate::model::smolvlm::{fill_slots, unique_tiles};
use crate::model::{LoadedModel, Mode};
use crate::{Error, Result};
use candle_core::{Device, Tensor, Var};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// One supervised frame: prompt ids + target ids, and its image features.
pub(crate) struct Example {
    pub(crate) ids: Vec<u32>,
    pub(crate) n_prompt: usize,
    pub(crate) n_target: usize,
    /// At the [`Cached`] level, for the frame's unique tiles only: connector output, tower
    /// output, or pixels.
    pub(crate) features: Tensor,
    /// Image slots in the prompt (tiles + overview).
    pub(crate) slots: usize,
    pub(crate) action: Action,
}

/// How far the frozen part of the vision path reaches, i.e. what an example caches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Cached {
    /// Tower and connector frozen: the connector's output.
    Connector,
    /// Connector adapted: the tower's output (the connector runs every step).
    Tower,
    /// Tower adapted: the pixels, one tile for a 1x1 grid (the overview is the same pixels).
    Pixels,
}

/// Validation metrics, with the best constant-action baseline beside them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Evaluation {
    pub frames: usize,
    /// Teacher-forced argmax accuracy over the action tokens (end token excluded), the
    /// argmax taken among the tokens the codec allows, as constrained decoding does.
    pub token_accuracy: f64,
    pub baseline_token_accuracy: f64,
    /// Mean absolute error per dimension in physical units (m/s, rad/s), from the decoded
    /// teacher-forced constrained argmax tokens.
    pub mae: [f64; DIMS],
    /// MAE of the per-dimension median of the training actions (the best constant for MAE).
    pub baseline_mae: [f64; DIMS],
    pub refusals: u64,
    /// Mean NLL per target token (action tokens and the end token), teacher-forced: the
    /// training loss's definition on held-out frames (absent in records older than it).
    #[serde(default)]
    pub loss: f64,
}

/// The fine-tune page: the held-out result against the constant baseline.
fn run_page(e: &Evaluation, steps: u64) -> RunPage<'static> {
    let ratio = |d: usize| e.mae[d] / e.baseline_mae[d].max(1e-12);
    RunPage {
        title: "LoRA fine-tune",
        loss: "target-token NLL",
        verdict: format!(
            "after {steps} steps on {} held-out frames: token accuracy {:.3} (constant action {:.3}); MAE linear_x {:.2}x and angular_z {:.2}x the constant baseline's",
            e.frames,
            e.token_accuracy,
            e.baseline_token_accuracy,
            ratio(0),
            ratio(1)
        ),
        head: &["metric", "policy", "constant baseline", "policy / baseline"],
        rows: vec![
            vec![
                "token accuracy".into(),
                format!("{:.3}", e.token_accuracy),
                format!("{:.3}", e.baseline_token_accuracy),
                format!("{:.2}", e.token_accuracy / e.baseline_token_accuracy.max(1e-12)),
            ],
            vec![
                "MAE linear_x (m/s)".into(),
                format!("{:.4}", e.mae[0]),
                format!("{:.4}", e.baseline_mae[0]),
                format!("{:.2}", ratio(0)),
            ],
            vec![
                "MAE angular_z (rad/s)".into(),
                format!("{:.4}", e.mae[1]),
                format!("{:.4}", e.baseline_mae[1]),
                format!("{:.2}", ratio(1)),
            ],
            vec!["refusals".into(), e.refusals.to_string(), "0".into(), String::new()],
            vec!["eval loss".into(), format!("{:.4}", e.loss), String::new(), String::new()],
        ],
    }
}

#[derive(Debug)]
pub struct RunSummary {
    pub output: PathBuf,
    pub steps: u64,
    pub final_loss: f64,
    pub eval: Evaluation,
    pub lora_params: usize,
    /// Seconds the frozen tower spent computing the cached features, and frames it covered.
    pub feature_seconds: f64,
    pub feature_frames: usize,
    pub step_seconds: f64,
    pub frames_per_step: usize,
}

/// What every engine starts from: the inputs checked, the base loaded with the recipe's adapter
/// attached (A drawn from the recipe's seed, B zero), the action contract, and how far the
/// frozen vision path reaches.
pub(crate) struct Setup {
    pub(crate) lm: LoadedModel,
    pub(crate) ds: Dataset,
    pub(crate) contract: ActionContract,
    pub(crate) adapter: LoraAdapter,
    pub(crate) level: Cached,
}

impl Setup {
    /// Everything that can be wrong with the inputs is checked here, before any compute; the
    /// output folder must not hold a run unless `resume`.
    pub(crate) fn new(recipe: &Recipe, resume: bool, device: &Device) -> Result<Self> {
        let out = &recipe.output;
        if !resume && out.join("metrics.jsonl").exists() {
            return Err(Error::NotEmpty(out.clone()));
        }
        let report = crate::data::check(&recipe.dataset, &ProgressBar::hidden());
        if !report.is_ok() {
            let first: Vec<String> = report
                .problems
                .iter()
                .take(5)
                .map(|p| p.to_string())
                .collect();
            return Err(Error::Dataset {
                location: recipe.dataset.display().to_string(),
                msg: format!(
                    "fails `litevla data check` ({} problems): {}",
                    report.problems.len(),
                    first.join("; ")
                ),
            });
        }
        // The loader refuses a config whose model_type is not idefics3.
        let mut lm = LoadedModel::load(&recipe.base_model, device)?;
        let ds = Dataset::open(&recipe.dataset)?;
        let stats = ActionStats::compute(&ds, Split::Train)?;
        let contract = ActionContract::build(
            lm.processor.tokenizer(),
            &recipe.codec,
            ds.limits(),
            Some(stats.quantile_ranges()),
        )?;
        let lcfg = recipe.lora.config(&recipe.base_model)?;
        let adapter = LoraAdapter::init(&mut lm.model, lcfg, recipe.seed)?;
        let level = if recipe.lora.adapts_vision() {
            Cached::Pixels
        } else if recipe.lora.adapts_connector() {
            Cached::Tower
        } else {
            Cached::Connector
        };
        Ok(Self {
            lm,
            ds,
            contract,
            adapter,
            level,
        })
    }

    /// The split's examples, their image inputs at `level`; fails when the split is empty.
    pub(crate) fn examples(
        &self,
        split: Split,
        cache: &mut FeatureCache,
        progress: bool,
    ) -> Result<Vec<Example>> {
        let codec = self.contract.codec()?;
        let ex = prepare(&self.lm, &self.ds, split, codec.as_ref(), cache, progress)?;
        if ex.is_empty() {
            return Err(Error::Dataset {
                location: self.ds.root().display().to_string(),
                msg: "fine-tune needs frames in both the train and the val split".into(),
            });
        }
        Ok(ex)
    }

    /// The held-out evaluation of the adapter as it stands (dropout off).
    pub(crate) fn evaluate(
        &self,
        val: &[Example],
        baseline: &Baseline,
        max_frames: usize,
    ) -> Result<Evaluation> {
        self.adapter.eval();
        let codec = self.contract.codec()?;
        evaluate(
            &self.lm,
            val,
            codec.as_ref(),
            baseline,
            max_frames,
            self.level,
        )
    }

    /// The run folder's last files: the adapter's record of the quantized pair it was trained
    /// over (when it was), the loss chart and the page. The adapter itself is already there.
    pub(crate) fn finish(
        &self,
        out: &Path,
        losses: &[(u64, f64)],
        eval: &Evaluation,
    ) -> Result<()> {
        // An adapter trained over a dequantized pair applies to that pair only: it carries the
        // pair's record, which export-adapter writes into the adapter GGUF for the runtime to check.
        if let Some(base) = QuantizedBase::in_dir(&self.lm.files.dir)? {
            base.save(&out.join("adapter").join(QUANTIZED_BASE_FILE))?;
        }
        let steps = losses.last().map_or(0, |l| l.0);
        write_run_report(out, losses, run_page(eval, steps))
    }
}

/// Optimizer steps of `recipe` over `n_train` frames: `max_steps`, or fewer when `max_epochs`
/// ends first; `world` data-parallel processes share each step's frames.
pub(crate) fn total_steps(recipe: &Recipe, n_train: usize, world: usize) -> u64 {
    let per_step = recipe.train.batch_size * recipe.train.grad_accum * world;
    let by_epochs = recipe.train.max_epochs * n_train as u64 / per_step as u64;
    match (recipe.train.max_steps, by_epochs) {
        (0, e) => e.max(1),
        (s, 0) => s,
        (s, e) => s.min(e.max(1)),
    }
}

/// Runs `recipe` on `device`; with `resume`, continues from the newest checkpoint in its
/// output folder.
pub fn fine_tune(
    recipe: &Recipe,
    resume: bool,
    progress: bool,
    device: &Device,
) -> Result<RunSummary> {
    let out = &recipe.output;
    let setup = Setup::new(recipe, resume, device)?;
    let (lm, adapter, contract, level) = (&setup.lm, &setup.adapter, &setup.contract, setup.level);
    let vars = adapter.vars();

    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let t_feat = Instant::now();
    let mut cache = FeatureCache::new(level);
    let train = setup.examples(Split::Train, &mut cache, progress)?;
    let val = setup.examples(Split::Val, &mut cache, progress)?;
    let feature_seconds = t_feat.elapsed().as_secs_f64();
    contract.save(&out.join("contract.json"))?;

    let per_step = recipe.train.batch_size * recipe.train.grad_accum;
    let total = total_steps(recipe, train.len(), 1);

    let mut opt = AdamW::new(&vars)?;
    let mut state = start_or_resume(out, resume, recipe.seed, &mut opt, |ck| {
        restore_adapter(ck, adapter)
    })?;
    let metrics_path = out.join("metrics.jsonl");
    let mut metrics = MetricsLog::open(&metrics_path, state.step)?;
    let baseline = Baseline::new(&train);

    let bar = step_bar("fine-tune", total, state.step, progress);
    let t_train = Instant::now();
    let start_step = state.step;
    let mut last_loss = state.losses.last().map_or(f64::NAN, |l| l.1);
    let run_eval = || setup.evaluate(&val, &baseline, recipe.train.max_eval_frames);
    let mut last_eval = None;
    while state.step < total {
        let step = state.step;
        let lr = recipe.lr_at(step, total);
        // Dropout masks come from (seed, step), so a resumed run draws the same ones.
        adapter.train(mix(recipe.seed, step));
        let micro: Vec<Vec<&Example>> = (0..recipe.train.grad_accum)
            .map(|micro| {
                (0..recipe.train.batch_size)
                    .map(|j| {
                        let k = (step as usize * per_step) + micro * recipe.train.batch_size + j;
                        &train[sample_index(recipe.seed, k, train.len())]
                    })
                    .collect()
            })
            .collect();
        let (mut grads, loss) = accumulated_grads(lm, &vars, &micro, level)?;
        clip(&mut grads, recipe.optimizer.max_grad_norm)?;
        opt.step(&vars, &grads, lr, &recipe.optimizer)?;
        last_loss = loss;
        let mut row = state.record_step(loss, lr, (start_step, per_step), t_train, &bar);
        let is_last = state.step == total;
        let every = |n: u64| n > 0 && state.step.is_multiple_of(n);
        if every(recipe.train.eval_every) || is_last {
            let e = run_eval()?;
            row["eval"] = serde_json::to_value(&e).expect("serializes");
            last_eval = Some(e);
        }
        if state.step.is_multiple_of(recipe.train.log_every) || is_last || row.get("eval").is_some()
        {
            metrics.write(&row)?;
        }
        if every(recipe.train.checkpoint_every) || is_last {
            save_checkpoint(out, &state, adapter, &opt, contract)?;
        }
    }
    bar.finish_and_clear();
    let step_seconds = t_train.elapsed().as_secs_f64() / (state.step - start_step).max(1) as f64;
    // The last step already evaluated, unless the run resumed at its end and took no step.
    let eval = match last_eval {
        Some(e) => e,
        None => run_eval()?,
    };
    adapter.save(&out.join("adapter"))?;
    setup.finish(out, &state.losses, &eval)?;
    Ok(RunSummary {
        output: out.clone(),
        steps: state.step,
        final_loss: last_loss,
        eval,
        lora_params: adapter.num_params(),
        feature_seconds,
        feature_frames: cache.computed,
        step_seconds,
        frames_per_step: per_step,
    })
}

/// Frozen outputs keyed by image content and processor settings, at the [`Cached`] level.
pub(crate) struct FeatureCache {
    map: HashMap<[u8; 32], Tensor>,
    pub(crate) computed: usize,
    level: Cached,
}

impl FeatureCache {
    pub(crate) fn new(level: Cached) -> Self {
        Self {
            level,
            map: HashMap::new(),
            computed: 0,
        }
    }
}

fn prepare(
    lm: &LoadedModel,
    ds: &Dataset,
    split: Split,
    codec: &dyn ActionCodec,
    cache: &mut FeatureCache,
    progress: bool,
) -> Result<Vec<Example>> {
    let level = cache.level;
    let settings = match &lm.files.preprocessor {
        Some(p) => std::fs::read(p).map_err(|e| Error::io(p, e))?,
        None => Vec::new(),
    };
    let rows: Vec<_> = ds.rows(split)?.collect::<Result<_>>()?;
    let bar = if progress {
        crate::progress::bar(rows.len() as u64, "vision features", "frames")
    } else {
        ProgressBar::hidden()
    };
    bar.set_message(format!("{split:?} features"));
    let mut out = Vec::with_capacity(rows.len());
    for row in rows {
        let img = ds.load_image(&row)?;
        let enc = lm.processor.encode(&img, &row.record.instruction)?;
        let mut h = Sha256::new();
        h.update(&settings);
        h.update(img.width().to_le_bytes());
        h.update(img.height().to_le_bytes());
        h.update(img.as_raw());
        let key: [u8; 32] = h.finalize().into();
        let features = match cache.map.get(&key) {
            Some(f) => f.clone(),
            None => {
                // Only the frame's unique tiles are cached; `target_logits` fills the slots.
                let tiles = unique_tiles(&enc.pixels)?;
                let f = match level {
                    Cached::Connector => lm.model.image_features(&tiles, Mode::Infer)?,
                    Cached::Tower => lm.model.vision.forward(&tiles, Mode::Infer)?,
                    Cached::Pixels => tiles,
                }
                .detach();
                cache.computed += 1;
                cache.map.insert(key, f.clone());
                f
            }
        };
        let target = codec.encode(row.record.action);
        let n_prompt = enc.input_ids.len();
        let slots = enc.pixels.tensor.dim(0)?;
        let mut ids = enc.input_ids;
        ids.extend(&target);
        out.push(Example {
            ids,
            n_prompt,
            n_target: target.len(),
            features,
            slots,
            action: row.record.action,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(out)
}

/// The frame's per-slot image features, from what the example caches.
fn slot_features(lm: &LoadedModel, ex: &Example, mode: Mode, level: Cached) -> Result<Tensor> {
    let per_tile = match level {
        Cached::Connector => ex.features.clone(),
        Cached::Tower => lm.model.connector.forward(&ex.features)?,
        Cached::Pixels => lm.model.image_features(&ex.features, mode)?,
    };
    Ok(fill_slots(per_tile, ex.slots)?)
}

/// One sequence of a batched pass: prompt + target ids and its frame's per-slot image features.
pub(crate) struct Supervised<'a> {
    pub(crate) ids: &'a [u32],
    pub(crate) n_prompt: usize,
    pub(crate) features: &'a Tensor,
}

/// Logits at the positions that predict the tokens after each prompt, every sequence's rows
/// in order: (sum of targets, vocab), and those tokens. The sequences are right-padded to one
/// length and run as one batch: under the causal mask no position sees the padding after it,
/// so each sequence's rows are what it alone would give, and one pass replaces one per
/// sequence (a small model's step is much op overhead, docs/train-bench.md).
pub(crate) fn supervised_logits(
    model: &crate::model::SmolVlm,
    seqs: &[Supervised<'_>],
    mode: Mode,
) -> Result<(Tensor, Vec<u32>)> {
    let dev = model.text.device();
    let len = seqs.iter().map(|s| s.ids.len()).max().unwrap_or(0);
    // Position p predicts token p + 1; row b * len + p of the flattened batch.
    let rows: Vec<u32> = seqs
        .iter()
        .enumerate()
        .flat_map(|(b, s)| (s.n_prompt - 1..s.ids.len() - 1).map(move |p| (b * len + p) as u32))
        .collect();
    let embeds = seqs
        .iter()
        .map(|s| {
            let ids = Tensor::new(s.ids, dev)?.unsqueeze(0)?;
            let e = model.merge_embeds(&ids, s.features)?;
            Ok(e.pad_with_zeros(1, 0, len - s.ids.len())?)
        })
        .collect::<Result<Vec<_>>>()?;
    let x = Tensor::cat(&embeds, 0)?;
    let mut kv = model.text.new_cache();
    let h = model.text.forward_embeds(&x, &mut kv, mode)?;
    let hidden = h.dim(2)?;
    // Only the supervised rows reach lm_head.
    let sup = h
        .reshape((seqs.len() * len, hidden))?
        .index_select(&Tensor::new(rows, dev)?, 0)?;
    let targets = seqs
        .iter()
        .flat_map(|s| s.ids[s.n_prompt..].iter().copied())
        .collect();
    Ok((model.text.logits(&sup)?, targets))
}

/// The NLL of each target under its row of `logits` (n, vocab): (n,).
pub(crate) fn token_nll(logits: &Tensor, targets: &[u32]) -> Result<Tensor> {
    let t = Tensor::new(targets, logits.device())?.unsqueeze(1)?;
    let logp = candle_nn::ops::log_softmax(logits, candle_core::D::Minus1)?;
    Ok(logp.gather(&t, 1)?.squeeze(1)?.neg()?)
}

/// Logits at the target positions of every example (one batched pass) and the targets.
fn batch_logits(
    lm: &LoadedModel,
    batch: &[&Example],
    mode: Mode,
    level: Cached,
) -> Result<(Tensor, Vec<u32>)> {
    let features = batch
        .iter()
        .map(|ex| slot_features(lm, ex, mode, level))
        .collect::<Result<Vec<_>>>()?;
    let seqs: Vec<Supervised> = batch
        .iter()
        .zip(&features)
        .map(|(ex, f)| Supervised {
            ids: &ex.ids,
            n_prompt: ex.n_prompt,
            features: f,
        })
        .collect();
    supervised_logits(&lm.model, &seqs, mode)
}

/// Mean over the batch of each frame's mean NLL over its target tokens.
pub(crate) fn batch_loss(lm: &LoadedModel, batch: &[&Example], level: Cached) -> Result<Tensor> {
    let (logits, targets) = batch_logits(lm, batch, Mode::Train, level)?;
    let weights: Vec<f32> = batch
        .iter()
        .flat_map(|ex| {
            let n = ex.n_target;
            std::iter::repeat_n(1.0 / (n * batch.len()) as f32, n)
        })
        .collect();
    let w = Tensor::new(weights, logits.device())?;
    Ok((token_nll(&logits, &targets)? * w)?.sum_all()?)
}

/// Gradients of the mean of the micro-batches' mean losses, summed one backward pass per
/// micro-batch (only one batch's graph alive at a time), and that mean loss. With equal batch
/// sizes this is the gradient of one batch of all their frames (`grad_accum`).
pub(crate) fn accumulated_grads(
    lm: &LoadedModel,
    vars: &[Var],
    micro: &[Vec<&Example>],
    level: Cached,
) -> Result<(Vec<Tensor>, f64)> {
    let mut sums: Vec<Option<Tensor>> = vec![None; vars.len()];
    let mut loss_sum = 0.0;
    for batch in micro {
        let loss = batch_loss(lm, batch, level)?;
        loss_sum += loss.to_scalar::<f32>()? as f64;
        let grads = (&loss / micro.len() as f64)?.backward()?;
        for (i, v) in vars.iter().enumerate() {
            let g = grads
                .get(v.as_tensor())
                .cloned()
                .ok_or_else(|| Error::Invalid(format!("LoRA parameter {i} got no gradient")))?;
            sums[i] = Some(match sums[i].take() {
                Some(s) => (s + g)?,
                None => g,
            });
        }
    }
    let grads = sums.into_iter().map(|g| g.expect("filled")).collect();
    Ok((grads, loss_sum / micro.len() as f64))
}

/// The best constant predictions from the training split.
pub(crate) struct Baseline {
    median: [f32; DIMS],
    /// Most frequent token at each target position.
    tokens: Vec<u32>,
}

impl Baseline {
    pub(crate) fn new(train: &[Example]) -> Self {
        let actions: Vec<Action> = train.iter().map(|e| e.action).collect();
        let median = crate::data::stats::median_action(&actions);
        let n = train[0].n_target;
        let tokens = (0..n)
            .map(|p| {
                let mut counts: HashMap<u32, usize> = HashMap::new();
                for e in train {
                    *counts.entry(e.ids[e.n_prompt + p]).or_default() += 1;
                }
                counts
                    .into_iter()
                    .max_by_key(|&(id, c)| (c, std::cmp::Reverse(id)))
                    .map_or(0, |(id, _)| id)
            })
            .collect();
        Self { median, tokens }
    }
}

/// Held-out frames per batched pass (the fine-tune's validation and pretraining's evaluation).
pub(crate) const EVAL_CHUNK: usize = 16;

fn evaluate(
    lm: &LoadedModel,
    val: &[Example],
    codec: &dyn ActionCodec,
    base: &Baseline,
    max_frames: usize,
    level: Cached,
) -> Result<Evaluation> {
    let n = if max_frames == 0 {
        val.len()
    } else {
        max_frames.min(val.len())
    };
    let (mut hit, mut base_hit, mut count) = (0usize, 0usize, 0usize);
    let (mut mae, mut base_mae) = ([0.0f64; DIMS], [0.0f64; DIMS]);
    let mut refusals = 0;
    let mut loss = 0.0f64;
    // Batched as in training, one pass per chunk.
    for chunk in val[..n].chunks(EVAL_CHUNK) {
        let refs: Vec<&Example> = chunk.iter().collect();
        let (all, targets) = batch_logits(lm, &refs, Mode::Infer, level)?;
        let nll = token_nll(&all, &targets)?.to_vec1::<f32>()?;
        // Read row by row below: one copy off a GPU, not one per target position.
        let all = all.to_device(&Device::Cpu)?;
        let mut row = 0;
        for ex in chunk {
            let logits = all.narrow(0, row, ex.n_target)?;
            let want = &ex.ids[ex.n_prompt..];
            loss += nll[row..row + ex.n_target]
                .iter()
                .map(|&x| x as f64)
                .sum::<f64>()
                / ex.n_target as f64;
            row += ex.n_target;
            // Teacher-forced, constrained as deployed decoding is: at each position the argmax
            // among the tokens the codec allows after the true prefix.
            let pred = (0..ex.n_target)
                .map(|p| {
                    let allowed = codec.allowed_next(&want[..p]);
                    greedy_among(&logits.get(p)?, &allowed)?.ok_or_else(|| {
                        Error::Invalid(format!("the codec allows no token at target position {p}"))
                    })
                })
                .collect::<Result<Vec<u32>>>()?;
            // Action tokens only: the last target is the end token.
            for p in 0..ex.n_target - 1 {
                hit += (pred[p] == want[p]) as usize;
                base_hit += (base.tokens[p] == want[p]) as usize;
                count += 1;
            }
            let (action, refusal) = codec.decide(&pred);
            refusals += refusal.is_some() as u64;
            let (a, t) = (action.to_array(), ex.action.to_array());
            for d in 0..DIMS {
                mae[d] += (a[d] - t[d]).abs() as f64;
                base_mae[d] += (base.median[d] - t[d]).abs() as f64;
            }
        }
    }
    Ok(Evaluation {
        frames: n,
        token_accuracy: hit as f64 / count as f64,
        baseline_token_accuracy: base_hit as f64 / count as f64,
        mae: mae.map(|m| m / n as f64),
        baseline_mae: base_mae.map(|m| m / n as f64),
        refusals,
        loss: loss / n as f64,
    })
}

fn save_checkpoint(
    out: &Path,
    state: &TrainState,
    adapter: &LoraAdapter,
    opt: &AdamW,
    contract: &ActionContract,
) -> Result<()> {
    super::checkpoint::save_checkpoint(out, state, opt, |tmp| {
        adapter.save(tmp)?;
        contract.save(&tmp.join("contract.json"))
    })
    .map(|_| ())
}

/// Sets the adapter's factors to those saved in `dir` (a checkpoint or a PEFT adapter folder).
pub(crate) fn restore_adapter(dir: &Path, adapter: &LoraAdapter) -> Result<()> {
    let wp = dir.join(crate::model::lora::WEIGHTS_FILE);
    let tensors = candle_core::safetensors::load(&wp, &Device::Cpu)?;
    for p in &adapter.params {
        for (which, var) in [("lora_A", &p.a), ("lora_B", &p.b)] {
            let name = crate::model::lora::tensor_name(&p.module, which);
            let saved = tensors.get(&name).ok_or_else(|| Error::Tensor {
                path: wp.display().to_string(),
                name: name.clone(),
                msg: "missing".into(),
            })?;
            var.set(&saved.to_device(var.device())?)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests;
