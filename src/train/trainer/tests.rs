use super::*;
use crate::model::scaffold::{write_scaffold, Preset, WeightDtype};

fn max_abs(t: &Tensor) -> f32 {
    t.abs().unwrap().max_all().unwrap().to_scalar().unwrap()
}

fn values(vars: &[Var]) -> Vec<Tensor> {
    vars.iter().map(|v| v.as_tensor().copy().unwrap()).collect()
}

/// The tiny scaffold (F32) with the demo recipe and a contract over fixed ranges.
fn tiny() -> (
    tempfile::TempDir,
    LoadedModel,
    Recipe,
    Box<dyn ActionCodec + Send + Sync>,
) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("tiny");
    write_scaffold(
        Preset::Tiny,
        &dir,
        0,
        WeightDtype::F32,
        &ProgressBar::hidden(),
        false,
    )
    .unwrap();
    let recipe = Recipe::parse(super::super::recipe::DEMO, "demo", &[]).unwrap();
    let lm = LoadedModel::load(dir.to_str().unwrap(), &Device::Cpu).unwrap();
    let limits = [
        crate::action::Interval::new(-0.5, 0.5),
        crate::action::Interval::new(-1.0, 1.0),
    ];
    let contract = ActionContract::build(
        lm.processor.tokenizer(),
        &recipe.codec,
        limits,
        Some(limits),
    )
    .unwrap();
    let codec = contract.codec().unwrap();
    (tmp, lm, recipe, codec)
}

/// Frame `i` of a test batch: one of 4 images, its own action and target tokens.
fn example(lm: &LoadedModel, codec: &dyn ActionCodec, i: u32, instruction: &str) -> Example {
    let tile = lm.processor.tile_size() as u32;
    let img = image::RgbImage::from_fn(tile, tile, |x, y| {
        let k = i / 4;
        image::Rgb([(x * 7 + k * 60) as u8, (y * 5) as u8, (x ^ y) as u8])
    });
    let action = Action::from_array([0.06 * i as f32 - 0.45, 0.9 - 0.11 * i as f32]);
    let enc = lm.processor.encode(&img, instruction).unwrap();
    let tiles = unique_tiles(&enc.pixels).unwrap();
    let features = lm.model.image_features(&tiles, Mode::Infer).unwrap();
    let target = codec.encode(action);
    let n_prompt = enc.input_ids.len();
    let mut ids = enc.input_ids;
    ids.extend(&target);
    Example {
        ids,
        n_prompt,
        n_target: target.len(),
        features,
        slots: enc.pixels.tensor.dim(0).unwrap(),
        action,
    }
}

/// LoRA on the demo targets with both factors random (B = 0 at init would leave every A
/// gradient zero).
fn adapted(lm: &mut LoadedModel, recipe: &Recipe) -> Vec<Var> {
    let cfg = recipe.lora.config("tiny").unwrap();
    let adapter = LoraAdapter::init(&mut lm.model, cfg, 3).unwrap();
    for p in &adapter.params {
        p.b.set(&p.b.randn_like(0.0, 0.02).unwrap()).unwrap();
    }
    adapter.vars()
}

/// Sequences of different lengths in one padded pass give each sequence's own logits and
/// the gradients of separate passes: the padding after a sequence never reaches it.
#[test]
fn a_padded_batch_gives_what_each_sequence_gives_alone() {
    let (_tmp, mut lm, recipe, codec) = tiny();
    let vars = adapted(&mut lm, &recipe);
    let instructions = [
        "stop",
        "drive to the red cube",
        "go to the blue ball on the left",
    ];
    let examples: Vec<Example> = (0..6u32)
        .map(|i| example(&lm, codec.as_ref(), i * 3, instructions[i as usize % 3]))
        .collect();
    let lens: std::collections::BTreeSet<usize> = examples.iter().map(|e| e.ids.len()).collect();
    assert_eq!(
        lens.len(),
        3,
        "the test needs sequences of different lengths"
    );
    let all: Vec<&Example> = examples.iter().collect();
    let (batched, targets) = batch_logits(&lm, &all, Mode::Train, Cached::Connector).unwrap();
    let alone: Vec<Tensor> = all
        .iter()
        .map(|e| {
            batch_logits(&lm, &[e], Mode::Train, Cached::Connector)
                .unwrap()
                .0
        })
        .collect();
    let alone = Tensor::cat(&alone, 0).unwrap();
    assert_eq!(targets.len(), alone.dim(0).unwrap());
    let d = crate::model::vision::max_abs_diff(&batched, &alone).unwrap();
    assert!(d <= 1e-5 * max_abs(&alone), "logits differ by {d}");
    // The batch loss is the mean of the frames' losses, and so are its gradients.
    let (batch_grads, batch_loss_value) =
        accumulated_grads(&lm, &vars, std::slice::from_ref(&all), Cached::Connector).unwrap();
    let singles: Vec<Vec<&Example>> = all.iter().map(|e| vec![*e]).collect();
    let (mean_grads, mean_loss) =
        accumulated_grads(&lm, &vars, &singles, Cached::Connector).unwrap();
    assert!((batch_loss_value - mean_loss).abs() <= 1e-5 * mean_loss);
    let scale = mean_grads.iter().map(max_abs).fold(0.0, f32::max);
    assert!(scale > 1e-4, "no gradient to compare ({scale})");
    for (i, (a, b)) in batch_grads.iter().zip(&mean_grads).enumerate() {
        let d = crate::model::vision::max_abs_diff(a, b).unwrap();
        assert!(d <= 1e-5 * scale, "parameter {i}: gradients differ by {d}");
    }
}

/// `grad_accum = 4` with batches of 4 is one batch of 16: the same loss, gradients and
/// AdamW step (the shipped 256M recipe accumulates 4).
#[test]
fn four_micro_batches_of_four_equal_one_batch_of_sixteen() {
    let (_tmp, mut lm, recipe, codec) = tiny();
    // 16 frames, 4 images x 4 actions, each with its own target tokens.
    let examples: Vec<Example> = (0..16u32)
        .map(|i| example(&lm, codec.as_ref(), i, "drive to the red cube"))
        .collect();
    let vars = adapted(&mut lm, &recipe);
    let all: Vec<&Example> = examples.iter().collect();
    let micro: Vec<Vec<&Example>> = all.chunks(4).map(<[_]>::to_vec).collect();
    let (one, loss_one) =
        accumulated_grads(&lm, &vars, std::slice::from_ref(&all), Cached::Connector).unwrap();
    let (four, loss_four) = accumulated_grads(&lm, &vars, &micro, Cached::Connector).unwrap();
    assert!(
        (loss_one - loss_four).abs() <= 1e-5 * loss_one,
        "{loss_one} vs {loss_four}"
    );
    let scale = one.iter().map(max_abs).fold(0.0, f32::max);
    assert!(scale > 1e-4, "no gradient to compare ({scale})");
    for (i, (a, b)) in one.iter().zip(&four).enumerate() {
        let d = crate::model::vision::max_abs_diff(a, b).unwrap();
        assert!(
            d <= 1e-5 * scale,
            "parameter {i}: gradients differ by {d} (scale {scale})"
        );
    }
    // The step, from an optimizer that has seen one earlier gradient (a first AdamW step
    // is about lr * sign(g), blind to the gradient's size).
    let start = values(&vars);
    let step = |grads: &[Tensor]| {
        for (v, t) in vars.iter().zip(&start) {
            v.set(t).unwrap();
        }
        let mut opt = AdamW::new(&vars).unwrap();
        let earlier: Vec<Tensor> = start
            .iter()
            .map(|t| (t.ones_like().unwrap() * 1e-3).unwrap())
            .collect();
        opt.step(&vars, &earlier, 1e-3, &recipe.optimizer).unwrap();
        opt.step(&vars, grads, 1e-3, &recipe.optimizer).unwrap();
        values(&vars)
    };
    let (after_one, after_four) = (step(&one), step(&four));
    for (i, ((a, b), s)) in after_one.iter().zip(&after_four).zip(&start).enumerate() {
        let moved = crate::model::vision::max_abs_diff(a, s).unwrap();
        let d = crate::model::vision::max_abs_diff(a, b).unwrap();
        assert!(
            d <= 1e-3 * moved,
            "parameter {i}: steps differ by {d} (moved {moved})"
        );
    }
}

#[test]
fn clip_scales_every_gradient_to_the_global_norm() {
    let dev = Device::Cpu;
    // Global L2 norm 13 (3, 4, 12).
    let grads = || {
        vec![
            Tensor::new(&[3f32, 0.0], &dev).unwrap(),
            Tensor::new(&[[4f32]], &dev).unwrap(),
            Tensor::new(&[12f32], &dev).unwrap(),
        ]
    };
    let flat = |g: &[Tensor]| -> Vec<f32> {
        g.iter()
            .flat_map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    };
    let mut g = grads();
    clip(&mut g, 6.5).unwrap();
    for (got, want) in flat(&g).iter().zip([1.5, 0.0, 2.0, 6.0]) {
        assert!((got - want).abs() < 1e-5, "{:?}", flat(&g));
    }
    // Under the limit, or with clipping off (0), nothing changes.
    for max in [13.5, 0.0] {
        let mut g = grads();
        clip(&mut g, max).unwrap();
        assert_eq!(flat(&g), [3.0, 0.0, 4.0, 12.0], "max_norm {max}");
    }
}
