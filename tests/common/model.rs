//! Model helpers: the tiny scaffold and logits on the committed fixture frames
//! (tests/fixtures/model, made by make_model_fixtures.py).

use candle_core::{DType, Device, Tensor};
use indicatif::ProgressBar;
use litevla::model::lora::LoraAdapter;
use litevla::model::scaffold::{write_scaffold, Preset, WeightDtype};
use litevla::model::{LoadedModel, Mode};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

pub fn load(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

/// The tiny scaffold (seed 0, the fixtures' checkpoint) in `tmp/tiny`, loaded.
pub fn tiny(tmp: &Path) -> (PathBuf, LoadedModel) {
    tiny_with(tmp, WeightDtype::F32)
}

pub fn tiny_with(tmp: &Path, dtype: WeightDtype) -> (PathBuf, LoadedModel) {
    let dir = tmp.join("tiny");
    scaffold_tiny(&dir, 0, dtype);
    (dir.clone(), load_model(&dir))
}

/// A tiny scaffold (HF's init) from `seed`, written to `dir`.
pub fn scaffold_tiny(dir: &Path, seed: u64, dtype: WeightDtype) {
    write_scaffold(
        Preset::Tiny,
        dir,
        seed,
        dtype,
        &ProgressBar::hidden(),
        false,
    )
    .unwrap();
}

/// The checkpoint in `dir`, loaded on the CPU.
pub fn load_model(dir: &Path) -> LoadedModel {
    LoadedModel::load(dir.to_str().unwrap(), &Device::Cpu).unwrap()
}

/// Logits at every position of `ids` (with image features for its `<image>` slots): (seq, vocab).
pub fn all_logits(lm: &LoadedModel, ids: &[u32], feats: Option<&Tensor>) -> Tensor {
    let input = Tensor::new(ids, &Device::Cpu)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let mut cache = lm.model.text.new_cache();
    let h = lm
        .model
        .forward(&input, feats, &mut cache, Mode::Infer)
        .unwrap()
        .squeeze(0)
        .unwrap();
    lm.model.text.logits(&h).unwrap()
}

/// Logits at every position of fixture frame `name` (`square`, `wide`): (seq, vocab).
pub fn frame_logits(lm: &LoadedModel, name: &str) -> Tensor {
    let r = load(&fixtures().join(format!("model/{name}.safetensors")));
    let ids = r["input_ids"]
        .to_dtype(DType::U32)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let feats = lm
        .model
        .image_features(&r["pixel_values"], Mode::Infer)
        .unwrap();
    let mut cache = lm.model.text.new_cache();
    let h = lm
        .model
        .forward(&ids, Some(&feats), &mut cache, Mode::Infer)
        .unwrap()
        .squeeze(0)
        .unwrap();
    lm.model.text.logits(&h).unwrap()
}

/// Logits of the last `n` positions of the square fixture frame.
pub fn tail_logits(lm: &LoadedModel, n: usize) -> Tensor {
    let l = frame_logits(lm, "square");
    let t = l.dim(0).unwrap();
    l.narrow(0, t - n, n).unwrap()
}

pub fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    litevla::model::vision::max_abs_diff(a, b).unwrap()
}

/// Sets every B factor to a fixed non-zero pattern (PEFT's init has B = 0, which would make the
/// adapter a no-op); `freq` varies it between adapters.
pub fn set_b_pattern(adapter: &LoraAdapter, freq: f64, amplitude: f64) {
    for (i, p) in adapter.params.iter().enumerate() {
        let n = p.b.elem_count();
        let v = (Tensor::arange(0f32, n as f32, &Device::Cpu).unwrap() * (freq + i as f64))
            .unwrap()
            .sin()
            .unwrap()
            * amplitude;
        p.b.set(&v.unwrap().reshape(p.b.shape()).unwrap()).unwrap();
    }
}

/// The Python with torch, transformers and peft for the reference checks: `Some` with
/// `LITEVLA_PYTHON_TESTS=1` (`$LITEVLA_PYTHON`, else ~/.cache/litevla-py/bin/python), which
/// .ci/run sets. Under CI a missing opt-in or interpreter fails the test instead of skipping.
pub fn python() -> Option<String> {
    if std::env::var("LITEVLA_PYTHON_TESTS").as_deref() != Ok("1") {
        assert!(
            !super::ci(),
            "CI=true without LITEVLA_PYTHON_TESTS=1: the torch/PEFT/transformers checks would be \
             skipped (.ci/run makes ~/.cache/litevla-py and sets it)"
        );
        eprintln!(
            "torch check skipped: set LITEVLA_PYTHON_TESTS=1 (needs torch, transformers, peft)"
        );
        return None;
    }
    let py = std::env::var("LITEVLA_PYTHON").unwrap_or_else(|_| {
        format!(
            "{}/.cache/litevla-py/bin/python",
            std::env::var("HOME").unwrap()
        )
    });
    assert!(
        Path::new(&py).exists(),
        "{py}: no reference venv; `python3 -m venv ~/.cache/litevla-py && \
         ~/.cache/litevla-py/bin/pip install -r tests/fixtures/requirements-ci.txt`"
    );
    eprintln!("reference check with {py}");
    Some(py)
}

/// The same reference checks' second interpreter, the newest transformers 5.x over the same
/// torch (tests/fixtures/transformers5-venv.sh, which .ci/run runs): `$LITEVLA_PYTHON5`. Under
/// CI with the reference checks on, its absence fails the test.
pub fn python5() -> Option<String> {
    python()?;
    match std::env::var("LITEVLA_PYTHON5") {
        Ok(py) if Path::new(&py).exists() => Some(py),
        got => {
            assert!(
                !super::ci(),
                "CI=true without LITEVLA_PYTHON5 ({got:?}): the transformers 5.x check would be \
                 skipped (.ci/run makes it with tests/fixtures/transformers5-venv.sh)"
            );
            eprintln!("transformers 5.x check skipped: set LITEVLA_PYTHON5");
            None
        }
    }
}
