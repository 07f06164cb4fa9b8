//! SmolVLM (Idefics3) in candle: one implementation for training and inference.

pub mod config;
pub mod device;
pub mod fused;
pub mod generate;
pub mod hub;
pub mod image;
mod linear;
pub mod lora;
pub mod merge;
pub mod ops;
pub mod policy;
pub mod processor;
pub mod scaffold;
pub mod smolvlm;
pub mod text;
pub mod vision;

pub use config::{Idefics3Config, TextConfig, VisionConfig};
pub use device::{DeviceArg, DeviceChoice};
pub use ops::Mode;
pub use smolvlm::SmolVlm;

/// A checkpoint ready to run: its files, config, weights and processor.
pub struct LoadedModel {
    pub files: hub::CheckpointFiles,
    pub config: Idefics3Config,
    pub model: SmolVlm,
    pub processor: processor::Processor,
}

impl LoadedModel {
    /// `source` is a local HF-layout folder or a Hub repo id (see [`hub::resolve`]).
    pub fn load(source: &str, device: &candle_core::Device) -> crate::Result<Self> {
        let files = hub::resolve(source)?;
        let config = Idefics3Config::from_file(&files.config)?;
        let processor = processor::Processor::load(&files, &config)?;
        let model = SmolVlm::from_checkpoint(&files, &config, device)?;
        Ok(Self {
            files,
            config,
            model,
            processor,
        })
    }

    /// Like [`LoadedModel::load`], but every weight is a [`candle_core::Var`] (all trainable,
    /// F32): the returned list holds them under their HF names, sorted by name. The
    /// checkpoint must hold exactly the tensors the config asks for.
    pub fn load_trainable(
        source: &str,
        device: &candle_core::Device,
    ) -> crate::Result<(Self, Vec<(String, candle_core::Var)>)> {
        let files = hub::resolve(source)?;
        let config = Idefics3Config::from_file(&files.config)?;
        let processor = processor::Processor::load(&files, &config)?;
        let varmap = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, device);
        let model = SmolVlm::load(vb, &config)?;
        let mut vars: Vec<(String, candle_core::Var)> = varmap
            .data()
            .lock()
            .expect("varmap lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let names = files.weights_label();
        let st = files.mmap_weights()?;
        let stored = st.tensors().len();
        if stored != vars.len() {
            return Err(crate::Error::Weights {
                path: names,
                msg: format!(
                    "{stored} tensors stored, the config needs {} (one per parameter)",
                    vars.len()
                ),
            });
        }
        for (name, var) in &vars {
            let t = st
                .load(name, device)
                .and_then(|t| t.to_dtype(candle_core::DType::F32))
                .map_err(|e| crate::Error::Tensor {
                    path: names.clone(),
                    name: name.clone(),
                    msg: e.to_string(),
                })?;
            var.set(&t).map_err(|e| crate::Error::Tensor {
                path: names.clone(),
                name: name.clone(),
                msg: e.to_string(),
            })?;
        }
        Ok((
            Self {
                files,
                config,
                model,
                processor,
            },
            vars,
        ))
    }

    /// Token ids that end generation: `<end_of_utterance>` plus generation_config's eos.
    pub fn eos_ids(&self) -> crate::Result<Vec<u32>> {
        let mut ids = vec![self.processor.end_of_utterance()];
        if let Some(path) = &self.files.generation {
            let text = crate::fsutil::read_text(path)?;
            let v: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| crate::Error::Config {
                    path: path.display().to_string(),
                    msg: e.to_string(),
                })?;
            match v.get("eos_token_id") {
                Some(serde_json::Value::Number(n)) => ids.extend(n.as_u64().map(|n| n as u32)),
                Some(serde_json::Value::Array(a)) => {
                    ids.extend(a.iter().filter_map(|n| n.as_u64()).map(|n| n as u32))
                }
                _ => {}
            }
        }
        ids.sort_unstable();
        ids.dedup();
        Ok(ids)
    }
}
