//! LoRA adapters as PEFT defines them (`peft/tuners/lora/layer.py`):
//! `y = W x + (alpha / r) * B(A(dropout(x)))`, `A` (r, in) drawn from kaiming-uniform with
//! a = sqrt(5), i.e. U(-1/sqrt(in), 1/sqrt(in)), `B` (out, r) zeros. Files are PEFT's own:
//! `adapter_config.json` + `adapter_model.safetensors` with names
//! `base_model.model.<module>.lora_A.weight`, so PEFT loads what litevla writes and back.

use super::linear::{Dropout, LoraLayer};
use super::smolvlm::SmolVlm;
use crate::action::contract::CONTRACT_FILE;
use crate::{Error, Result};
use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

pub const CONFIG_FILE: &str = "adapter_config.json";
pub const WEIGHTS_FILE: &str = "adapter_model.safetensors";
/// Where the fine-tune writes the contract: `OUT/contract.json` beside `OUT/adapter/`, and
/// `checkpoint-N/contract.json` inside a checkpoint folder (which is itself an adapter dir).
pub const ADAPTER_CONTRACT_FILE: &str = "contract.json";

/// The 7 projections of every text decoder layer (the paper's and HF's SmolVLM recipe).
pub const TEXT_TARGETS: &str =
    r"model\.text_model\.layers\.\d+\.(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)";
/// The connector's modality projection.
pub const CONNECTOR_TARGETS: &str = r"model\.connector\.modality_projection\.proj";
/// The SigLIP encoder's projections.
pub const VISION_TARGETS: &str =
    r"model\.vision_model\.encoder\.layers\.\d+\.(self_attn\.(q|k|v|out)_proj|mlp\.fc(1|2))";

/// PEFT's `target_modules`: a string is a regex that must match the whole module name
/// (`re.fullmatch`); a list matches a name equal to an entry or ending in `.entry`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum TargetModules {
    Regex(String),
    Names(Vec<String>),
}

type ModuleFilter = Box<dyn Fn(&str) -> bool>;

impl TargetModules {
    /// One full-match regex over the given pattern alternatives.
    pub fn any_of(patterns: &[&str]) -> Self {
        let alts: Vec<String> = patterns.iter().map(|p| format!("(?:{p})")).collect();
        TargetModules::Regex(alts.join("|"))
    }

    fn matcher(&self) -> Result<ModuleFilter> {
        match self {
            TargetModules::Regex(p) => {
                let re = regex::Regex::new(&format!("^(?:{p})$"))
                    .map_err(|e| Error::Invalid(format!("LoRA target pattern {p:?}: {e}")))?;
                Ok(Box::new(move |name| re.is_match(name)))
            }
            TargetModules::Names(list) => {
                let list = list.clone();
                Ok(Box::new(move |name| {
                    list.iter()
                        .any(|t| name == t || name.ends_with(&format!(".{t}")))
                }))
            }
        }
    }
}

impl Default for TargetModules {
    fn default() -> Self {
        TargetModules::Regex(TEXT_TARGETS.to_string())
    }
}

/// The hyper-parameters that define an adapter.
#[derive(Debug, Clone, PartialEq)]
pub struct LoraConfig {
    pub r: usize,
    pub alpha: f64,
    pub dropout: f32,
    pub targets: TargetModules,
    /// Recorded as PEFT's `base_model_name_or_path`.
    pub base_model: String,
    /// rsLoRA scaling `alpha / sqrt(r)` instead of `alpha / r`.
    pub use_rslora: bool,
}

impl LoraConfig {
    pub fn scale(&self) -> f64 {
        if self.use_rslora {
            self.alpha / (self.r as f64).sqrt()
        } else {
            self.alpha / self.r as f64
        }
    }
}

/// `adapter_config.json` as PEFT 0.17 reads and writes it (the fields litevla uses; PEFT
/// fills the rest with its defaults). Unsupported variants are rejected when loading.
#[derive(Debug, Serialize, Deserialize)]
struct PeftConfigFile {
    peft_type: String,
    #[serde(default)]
    task_type: Option<String>,
    r: usize,
    lora_alpha: f64,
    #[serde(default)]
    lora_dropout: f32,
    target_modules: TargetModules,
    #[serde(default = "bias_none")]
    bias: String,
    #[serde(default)]
    fan_in_fan_out: bool,
    #[serde(default)]
    use_rslora: bool,
    #[serde(default)]
    use_dora: bool,
    #[serde(default)]
    base_model_name_or_path: Option<String>,
    #[serde(default)]
    inference_mode: bool,
    #[serde(default)]
    rank_pattern: HashMap<String, serde_json::Value>,
    #[serde(default)]
    alpha_pattern: HashMap<String, serde_json::Value>,
    #[serde(default)]
    modules_to_save: Option<Vec<String>>,
}

fn bias_none() -> String {
    "none".into()
}

/// One adapted projection: its HF module name and trainable factors.
pub struct LoraParam {
    pub module: String,
    /// (r, in)
    pub a: Var,
    /// (out, r)
    pub b: Var,
}

/// An adapter attached to a model's projections.
pub struct LoraAdapter {
    pub config: LoraConfig,
    pub params: Vec<LoraParam>,
    dropout: Arc<Dropout>,
}

impl LoraAdapter {
    /// Attaches freshly initialized adapters (PEFT's init) to every matching projection.
    /// The values depend only on `seed` and the module names.
    pub fn init(model: &mut SmolVlm, config: LoraConfig, seed: u64) -> Result<Self> {
        let r = config.r;
        Self::attach(model, config, |module, out_dim, in_dim, dev| {
            let mut rng = module_rng(seed, module);
            let bound = 1.0 / (in_dim as f32).sqrt();
            let a: Vec<f32> = (0..r * in_dim)
                .map(|_| rng.random_range(-bound..bound))
                .collect();
            let a = Tensor::from_vec(a, (r, in_dim), dev)?;
            let b = Tensor::zeros((out_dim, r), candle_core::DType::F32, dev)?;
            Ok((a, b))
        })
    }

    /// Loads a PEFT adapter folder and attaches it to `model`.
    pub fn load(model: &mut SmolVlm, dir: &Path) -> Result<Self> {
        let config = read_config(dir)?;
        let (w_path, mut tensors) = read_weights(dir)?;
        let wname = w_path.display().to_string();
        let r = config.r;
        let adapter = Self::attach(model, config, |module, out_dim, in_dim, dev| {
            let mut take = |which: &str, shape: (usize, usize)| -> Result<Tensor> {
                let name = tensor_name(module, which);
                let t = tensors.remove(&name).ok_or_else(|| Error::Tensor {
                    path: wname.clone(),
                    name: name.clone(),
                    msg: format!("missing (module {module} matches target_modules)"),
                })?;
                if t.dims() != [shape.0, shape.1] {
                    return Err(Error::Tensor {
                        path: wname.clone(),
                        name,
                        msg: format!("shape {:?}, expected {:?}", t.dims(), shape),
                    });
                }
                Ok(t.to_dtype(candle_core::DType::F32)?.to_device(dev)?)
            };
            Ok((take("lora_A", (r, in_dim))?, take("lora_B", (out_dim, r))?))
        })?;
        if let Some(name) = tensors.keys().min() {
            return Err(Error::Tensor {
                path: wname,
                name: name.clone(),
                msg: "no module of the model matches this tensor".into(),
            });
        }
        Ok(adapter)
    }

    /// Attaches an adapter to every projection that `config.targets` matches, with factors
    /// from `make(module, out, in, device)`.
    fn attach(
        model: &mut SmolVlm,
        config: LoraConfig,
        mut make: impl FnMut(&str, usize, usize, &Device) -> Result<(Tensor, Tensor)>,
    ) -> Result<Self> {
        if config.r == 0 {
            return Err(Error::Invalid("LoRA rank r must be at least 1".into()));
        }
        if !(0.0..1.0).contains(&config.dropout) {
            return Err(Error::Invalid(format!(
                "LoRA dropout {} is outside [0, 1)",
                config.dropout
            )));
        }
        let matches = config.targets.matcher()?;
        let dropout = Arc::new(Dropout {
            p: config.dropout,
            rng: Mutex::new(None),
        });
        let mut params = Vec::new();
        let mut chosen = Vec::new();
        for (module, lin) in model.linears_mut() {
            if matches(&module) {
                chosen.push((module, lin));
            }
        }
        if chosen.is_empty() {
            return Err(Error::Invalid(format!(
                "LoRA target_modules {:?} match no linear layer of the model",
                config.targets
            )));
        }
        for (module, lin) in chosen {
            let (out_dim, in_dim) = lin.w.dims2()?;
            let (a, b) = make(&module, out_dim, in_dim, lin.w.device())?;
            let (a, b) = (Var::from_tensor(&a)?, Var::from_tensor(&b)?);
            lin.lora = Some(LoraLayer {
                a: a.clone(),
                b: b.clone(),
                scale: config.scale(),
                dropout: dropout.clone(),
            });
            params.push(LoraParam { module, a, b });
        }
        Ok(Self {
            config,
            params,
            dropout,
        })
    }

    /// Trainable variables, A then B per module, in module order.
    pub fn vars(&self) -> Vec<Var> {
        self.params
            .iter()
            .flat_map(|p| [p.a.clone(), p.b.clone()])
            .collect()
    }

    pub fn num_params(&self) -> usize {
        self.params
            .iter()
            .map(|p| p.a.elem_count() + p.b.elem_count())
            .sum()
    }

    /// Training mode: dropout masks drawn from a stream seeded by `seed`.
    pub fn train(&self, seed: u64) {
        *self.dropout.rng.lock().expect("dropout rng poisoned") =
            Some(ChaCha8Rng::seed_from_u64(seed));
    }

    /// Inference mode: dropout off.
    pub fn eval(&self) {
        *self.dropout.rng.lock().expect("dropout rng poisoned") = None;
    }

    /// The tensors under PEFT's names.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.params
            .iter()
            .flat_map(|p| {
                [
                    (tensor_name(&p.module, "lora_A"), p.a.as_tensor().clone()),
                    (tensor_name(&p.module, "lora_B"), p.b.as_tensor().clone()),
                ]
            })
            .collect()
    }

    /// Writes `adapter_config.json` and `adapter_model.safetensors` into `dir` (atomically
    /// each), in the layout `PeftModel.from_pretrained` reads.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let c = &self.config;
        let file = PeftConfigFile {
            peft_type: "LORA".into(),
            task_type: Some("CAUSAL_LM".into()),
            r: c.r,
            lora_alpha: c.alpha,
            lora_dropout: c.dropout,
            target_modules: c.targets.clone(),
            bias: bias_none(),
            fan_in_fan_out: false,
            use_rslora: c.use_rslora,
            use_dora: false,
            base_model_name_or_path: Some(c.base_model.clone()),
            inference_mode: true,
            rank_pattern: HashMap::new(),
            alpha_pattern: HashMap::new(),
            modules_to_save: None,
        };
        let json = serde_json::to_string_pretty(&file).expect("adapter config serializes");
        crate::fsutil::save_safetensors_atomic(&self.tensors(), &dir.join(WEIGHTS_FILE))?;
        crate::fsutil::write_atomic(&dir.join(CONFIG_FILE), json.as_bytes())
    }
}

/// The adapter's `adapter_config.json`, refused when it uses a PEFT option litevla does not
/// implement.
pub fn read_config(dir: &Path) -> Result<LoraConfig> {
    let cfg_path = dir.join(CONFIG_FILE);
    let text = crate::fsutil::read_text(&cfg_path)?;
    let bad = |msg: String| Error::Config {
        path: cfg_path.display().to_string(),
        msg,
    };
    let raw: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    // PEFT options that change which modules or how they are adapted; litevla reads none.
    for key in [
        "layers_to_transform",
        "layers_pattern",
        "exclude_modules",
        "target_parameters",
        "trainable_token_indices",
        "layer_replication",
    ] {
        if raw.get(key).is_some_and(|v| !v.is_null()) {
            return Err(bad(format!("{key} is not supported")));
        }
    }
    for key in ["lora_bias", "use_qalora"] {
        if raw
            .get(key)
            .is_some_and(|v| v != &serde_json::Value::Bool(false))
        {
            return Err(bad(format!("{key} is not supported")));
        }
    }
    let f: PeftConfigFile = serde_json::from_value(raw).map_err(|e| bad(e.to_string()))?;
    if f.peft_type != "LORA" {
        return Err(bad(format!("peft_type {:?} is not LORA", f.peft_type)));
    }
    let unsupported = [
        (f.bias != "none", "bias other than \"none\""),
        (f.fan_in_fan_out, "fan_in_fan_out"),
        (f.use_dora, "use_dora"),
        (!f.rank_pattern.is_empty(), "rank_pattern"),
        (!f.alpha_pattern.is_empty(), "alpha_pattern"),
        (
            f.modules_to_save.as_ref().is_some_and(|m| !m.is_empty()),
            "modules_to_save",
        ),
    ];
    if let Some((_, what)) = unsupported.iter().find(|(on, _)| *on) {
        return Err(bad(format!("{what} is not supported")));
    }
    Ok(LoraConfig {
        r: f.r,
        alpha: f.lora_alpha,
        dropout: f.lora_dropout,
        targets: f.target_modules,
        base_model: f.base_model_name_or_path.unwrap_or_default(),
        use_rslora: f.use_rslora,
    })
}

/// The adapter's tensors under PEFT's names, and the file they came from.
pub fn read_weights(dir: &Path) -> Result<(std::path::PathBuf, HashMap<String, Tensor>)> {
    let w_path = dir.join(WEIGHTS_FILE);
    let tensors =
        candle_core::safetensors::load(&w_path, &Device::Cpu).map_err(|e| Error::Weights {
            path: w_path.display().to_string(),
            msg: e.to_string(),
        })?;
    Ok((w_path, tensors))
}

/// `contract.json` or `action_contract.json` in the adapter folder, else `contract.json` in
/// its parent (the fine-tune's output folder).
pub fn find_contract(adapter: &Path) -> Option<std::path::PathBuf> {
    let here = [ADAPTER_CONTRACT_FILE, CONTRACT_FILE].map(|n| adapter.join(n));
    let above = adapter.parent().map(|p| p.join(ADAPTER_CONTRACT_FILE));
    here.into_iter().chain(above).find(|p| p.is_file())
}

/// The contract that goes with `adapter`: `given`, else the one [`find_contract`] finds; none
/// is an error unless `none_ok` (a plain PEFT adapter made outside litevla).
pub fn contract_path(
    adapter: &Path,
    given: Option<&Path>,
    none_ok: bool,
) -> Result<Option<std::path::PathBuf>> {
    match (given, find_contract(adapter)) {
        (Some(p), _) => Ok(Some(p.to_path_buf())),
        (None, found @ Some(_)) => Ok(found),
        (None, None) if none_ok => Ok(None),
        (None, None) => Err(Error::Contract(format!(
            "no action contract for adapter {}: none of {ADAPTER_CONTRACT_FILE} / {CONTRACT_FILE} \
             there or {ADAPTER_CONTRACT_FILE} in its parent; pass --contract FILE (or \
             --no-contract)",
            adapter.display()
        ))),
    }
}

/// PEFT's saved name (the adapter name `default` stripped).
pub fn tensor_name(module: &str, which: &str) -> String {
    format!("base_model.model.{module}.{which}.weight")
}

/// A stream per (seed, module), so a module's init does not depend on which others are targeted.
fn module_rng(seed: u64, module: &str) -> ChaCha8Rng {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(module.as_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::smolvlm::tests::{loss, micro_config, random_varmap_model};
    use crate::model::Mode;
    use candle_core::DType;

    #[test]
    fn the_contract_is_found_beside_or_above_the_adapter() {
        let tmp = tempfile::tempdir().unwrap();
        let adapter = tmp.path().join("run/adapter");
        std::fs::create_dir_all(&adapter).unwrap();
        assert_eq!(find_contract(&adapter), None);
        std::fs::write(tmp.path().join("run/contract.json"), "{}").unwrap();
        assert_eq!(
            find_contract(&adapter),
            Some(tmp.path().join("run/contract.json"))
        );
        std::fs::write(adapter.join("contract.json"), "{}").unwrap();
        assert_eq!(find_contract(&adapter), Some(adapter.join("contract.json")));
    }

    #[test]
    fn the_parallel_dropout_mask_is_the_sequential_draw() {
        let d = Dropout {
            p: 0.25,
            rng: Mutex::new(None),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut serial = rng.clone();
        // Two calls, the first ending mid-chunk, so the second starts at an odd word.
        for n in [100_003, 70_000] {
            let got = d.mask(&mut rng, n);
            let want: Vec<f32> = (0..n)
                .map(|_| {
                    if serial.random::<f32>() < 0.25 {
                        0.0
                    } else {
                        4.0 / 3.0
                    }
                })
                .collect();
            assert_eq!(got, want);
            assert_eq!(rng.get_word_pos(), serial.get_word_pos());
        }
    }

    fn config(targets: TargetModules) -> LoraConfig {
        LoraConfig {
            r: 4,
            alpha: 8.0,
            dropout: 0.0,
            targets,
            base_model: "micro".into(),
            use_rslora: false,
        }
    }

    fn scalar(t: &Tensor) -> f32 {
        t.to_scalar::<f32>().unwrap()
    }

    fn randomize_b(adapter: &LoraAdapter, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for p in &adapter.params {
            let v: Vec<f32> = (0..p.b.elem_count())
                .map(|_| rng.random_range(-0.5..0.5))
                .collect();
            p.b.set(&Tensor::from_vec(v, p.b.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }

    #[test]
    fn init_follows_peft_and_leaves_the_model_unchanged() {
        let cfg = micro_config();
        let (_vm, mut model) = random_varmap_model(&cfg);
        let before = scalar(&loss(&model, Mode::Infer));
        let adapter = LoraAdapter::init(&mut model, config(TargetModules::default()), 3).unwrap();
        // One text layer: q, k, v, o, gate, up, down.
        assert_eq!(adapter.params.len(), 7);
        assert_eq!(
            adapter.params[0].module,
            "model.text_model.layers.0.self_attn.q_proj"
        );
        for p in &adapter.params {
            let in_dim = p.a.dim(1).unwrap();
            let bound = 1.0 / (in_dim as f32).sqrt();
            let a = p.a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert!(a.iter().all(|v| v.abs() <= bound), "{}", p.module);
            // Spread over the interval, not a constant.
            let max = a.iter().cloned().fold(f32::MIN, f32::max);
            assert!(max > 0.5 * bound, "{}", p.module);
            assert_eq!(scalar(&p.b.abs().unwrap().sum_all().unwrap()), 0.0);
        }
        // B = 0: the adapted model computes exactly what the base does.
        assert_eq!(scalar(&loss(&model, Mode::Infer)), before);

        let (_vm2, mut other) = random_varmap_model(&cfg);
        let same = LoraAdapter::init(&mut other, config(TargetModules::default()), 3).unwrap();
        let diff = LoraAdapter::init(&mut other, config(TargetModules::default()), 4).unwrap();
        let a0 = |ad: &LoraAdapter| ad.params[0].a.flatten_all().unwrap().to_vec1::<f32>();
        assert_eq!(a0(&adapter).unwrap(), a0(&same).unwrap());
        assert_ne!(a0(&adapter).unwrap(), a0(&diff).unwrap());
    }

    #[test]
    fn patterns_select_modules_and_an_empty_match_is_an_error() {
        let cfg = micro_config();
        let (_vm, mut model) = random_varmap_model(&cfg);
        let all = TargetModules::any_of(&[TEXT_TARGETS, CONNECTOR_TARGETS, VISION_TARGETS]);
        let ad = LoraAdapter::init(&mut model, config(all), 0).unwrap();
        assert_eq!(ad.params.len(), 6 + 1 + 7);
        let names = TargetModules::Names(vec!["q_proj".into(), "fc1".into()]);
        let ad = LoraAdapter::init(&mut model, config(names), 0).unwrap();
        // PEFT's list form: suffix match, so it also hits the vision tower's q_proj.
        assert_eq!(ad.params.len(), 3);
        let err = LoraAdapter::init(
            &mut model,
            config(TargetModules::Regex(r"model\.text_model\.nothing".into())),
            0,
        )
        .err()
        .unwrap();
        assert!(err.to_string().contains("match no linear layer"), "{err}");
    }

    #[test]
    fn both_factors_get_gradients_and_the_scale_is_alpha_over_r() {
        let cfg = micro_config();
        let (_vm, mut model) = random_varmap_model(&cfg);
        let ad = LoraAdapter::init(&mut model, config(TargetModules::default()), 1).unwrap();
        randomize_b(&ad, 9);
        let grads = loss(&model, Mode::Train).backward().unwrap();
        for p in &ad.params {
            for (which, v) in [("A", &p.a), ("B", &p.b)] {
                let g = grads.get(v.as_tensor()).unwrap();
                let n = scalar(&g.abs().unwrap().sum_all().unwrap());
                assert!(n > 0.0, "{} {which}: zero gradient", p.module);
            }
        }
        // Doubling alpha doubles the delta: W x + 2s BAx - (W x + s BAx) = s BAx.
        let x = Tensor::randn(0f32, 1.0, (3, 32), &Device::Cpu).unwrap();
        let layer = |ad: &LoraAdapter, scale: f64| LoraLayer {
            a: ad.params[0].a.clone(),
            b: ad.params[0].b.clone(),
            scale,
            dropout: ad.dropout.clone(),
        };
        // The projection with a zero weight is the delta alone.
        let zero = Tensor::zeros(
            (ad.params[0].b.dim(0).unwrap(), 32),
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        let delta = |l: LoraLayer| l.apply(&x, &zero, None).unwrap();
        let (d1, d2) = (delta(layer(&ad, 2.0)), delta(layer(&ad, 4.0)));
        let manual = (x.matmul(&ad.params[0].a.t().unwrap()).unwrap())
            .matmul(&ad.params[0].b.t().unwrap())
            .unwrap();
        let diff = |a: &Tensor, b: &Tensor| {
            scalar(
                &(a - b)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_keepdim(1)
                    .unwrap()
                    .max(0)
                    .unwrap()
                    .squeeze(0)
                    .unwrap(),
            )
        };
        assert!(diff(&(manual.clone() * 2.0).unwrap(), &d1) < 1e-5);
        assert!(diff(&(manual * 4.0).unwrap(), &d2) < 1e-5);
        assert_eq!(ad.config.scale(), 2.0);
    }

    #[test]
    fn dropout_is_seeded_in_training_and_off_in_eval() {
        let cfg = micro_config();
        let (_vm, mut model) = random_varmap_model(&cfg);
        let mut c = config(TargetModules::default());
        c.dropout = 0.5;
        let ad = LoraAdapter::init(&mut model, c, 1).unwrap();
        randomize_b(&ad, 2);
        let eval = scalar(&loss(&model, Mode::Train));
        ad.train(7);
        let t1 = scalar(&loss(&model, Mode::Train));
        ad.train(7);
        let t2 = scalar(&loss(&model, Mode::Train));
        ad.train(8);
        let t3 = scalar(&loss(&model, Mode::Train));
        ad.eval();
        assert_eq!(scalar(&loss(&model, Mode::Train)), eval);
        assert_eq!(t1, t2);
        assert_ne!(t1, eval);
        assert_ne!(t1, t3);
    }

    #[test]
    fn save_and_load_round_trip_in_peft_layout() {
        let cfg = micro_config();
        let (vm, mut model) = random_varmap_model(&cfg);
        let ad = LoraAdapter::init(&mut model, config(TargetModules::default()), 1).unwrap();
        randomize_b(&ad, 5);
        let want = scalar(&loss(&model, Mode::Infer));
        let dir = tempfile::tempdir().unwrap();
        ad.save(dir.path()).unwrap();
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join(CONFIG_FILE)).unwrap())
                .unwrap();
        assert_eq!(json["peft_type"], "LORA");
        assert_eq!(json["r"], 4);
        assert_eq!(json["lora_alpha"], 8.0);
        let names =
            candle_core::safetensors::load(dir.path().join(WEIGHTS_FILE), &Device::Cpu).unwrap();
        assert!(names.contains_key(
            "base_model.model.model.text_model.layers.0.mlp.down_proj.lora_B.weight"
        ));
        assert_eq!(names.len(), 14);

        // The same base weights in a second model, with the adapter loaded from disk.
        let vb = candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &Device::Cpu);
        let mut again = SmolVlm::load(vb, &cfg).unwrap();
        assert_ne!(scalar(&loss(&again, Mode::Infer)), want);
        let loaded = LoraAdapter::load(&mut again, dir.path()).unwrap();
        assert_eq!(loaded.config, ad.config);
        assert_eq!(scalar(&loss(&again, Mode::Infer)), want);
    }

    #[test]
    fn load_names_a_missing_tensor() {
        let cfg = micro_config();
        let (_vm, mut model) = random_varmap_model(&cfg);
        let ad = LoraAdapter::init(&mut model, config(TargetModules::default()), 1).unwrap();
        let dir = tempfile::tempdir().unwrap();
        ad.save(dir.path()).unwrap();
        let mut t = ad.tensors();
        t.remove("base_model.model.model.text_model.layers.0.mlp.up_proj.lora_A.weight");
        candle_core::safetensors::save(&t, dir.path().join(WEIGHTS_FILE)).unwrap();
        let err = LoraAdapter::load(&mut model, dir.path()).err().unwrap();
        let msg = err.to_string();
        assert!(
            msg.contains("layers.0.mlp.up_proj.lora_A.weight") && msg.contains("missing"),
            "{msg}"
        );
    }
}
