//! The whole Idefics3 model: vision tower -> connector -> merge into `<image>` slots -> Llama.

use super::config::Idefics3Config;
use super::hub::CheckpointFiles;
use super::image::PixelValues;
use super::linear::LinearW;
use super::ops::Mode;
use super::text::{KvCache, TextModel};
use super::vision::{Connector, VisionTower};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

pub struct SmolVlm {
    pub vision: VisionTower,
    pub connector: Connector,
    pub text: TextModel,
    cfg: Idefics3Config,
}

impl SmolVlm {
    /// `vb` is rooted at the checkpoint root; names are exactly HF's.
    pub fn load(vb: VarBuilder, cfg: &Idefics3Config) -> Result<Self> {
        let vision = VisionTower::load(vb.pp("model").pp("vision_model"), &cfg.vision_config)?;
        let connector = Connector::load(
            vb.pp("model").pp("connector"),
            cfg.vision_config.hidden_size,
            cfg.text_config.hidden_size,
            cfg.scale_factor,
        )?;
        let text = TextModel::load(vb, &cfg.text_config)?;
        Ok(Self {
            vision,
            connector,
            text,
            cfg: cfg.clone(),
        })
    }

    /// Load F32 weights (BF16/F16 files are upcast exactly) from a resolved checkpoint.
    pub fn from_checkpoint(
        files: &CheckpointFiles,
        cfg: &Idefics3Config,
        device: &Device,
    ) -> crate::Result<Self> {
        let names = files.weights_label();
        let wrap = |e: candle_core::Error| crate::Error::Weights {
            path: names.clone(),
            msg: e.to_string(),
        };
        // SAFETY: the files are memory-mapped read-only; litevla never writes a checkpoint
        // in place (writes go to a temp file that is renamed).
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&files.weights, DType::F32, device) }
            .map_err(wrap)?;
        Self::load(vb, cfg).map_err(wrap)
    }

    pub fn config(&self) -> &Idefics3Config {
        &self.cfg
    }

    /// Every linear projection with its HF module name, in checkpoint order.
    pub(crate) fn linears_mut(&mut self) -> Vec<(String, &mut LinearW)> {
        let mut out = Vec::new();
        self.vision.linears_mut("model.vision_model", &mut out);
        self.connector.linears_mut("model.connector", &mut out);
        self.text.linears_mut("model.text_model", &mut out);
        out
    }

    /// Connector output (n_tiles, image_seq_len, text_hidden) for (n_tiles, 3, S, S) pixels.
    pub fn image_features(&self, pixel_values: &Tensor, mode: Mode) -> Result<Tensor> {
        self.connector
            .forward(&self.vision.forward(pixel_values, mode)?)
    }

    /// Image features for one preprocessed frame: the tower runs on [`unique_tiles`] and
    /// [`fill_slots`] spreads its output over the frame's image slots.
    pub fn frame_features(&self, pixels: &PixelValues, mode: Mode) -> Result<Tensor> {
        let f = self.image_features(&unique_tiles(pixels)?, mode)?;
        fill_slots(f, pixels.tensor.dim(0)?)
    }

    /// Token embeddings with the k-th `<image>` position replaced by the k-th image feature
    /// row (tiles in order), as HF `inputs_merger` does. `input_ids` is (1, t).
    pub fn merge_embeds(&self, input_ids: &Tensor, image_features: &Tensor) -> Result<Tensor> {
        let embeds = self.text.embed(input_ids)?;
        let (b, t, h) = embeds.dims3()?;
        if b != 1 {
            candle_core::bail!("merge_embeds takes one sequence, got a batch of {b}");
        }
        let ids = input_ids.flatten_all()?.to_vec1::<u32>()?;
        let img = image_features.reshape(((), h))?;
        let n_img = img.dim(0)?;
        let mut next = 0usize;
        let index: Vec<u32> = ids
            .iter()
            .enumerate()
            .map(|(pos, &id)| {
                if id == self.cfg.image_token_id {
                    next += 1;
                    (t + next - 1) as u32
                } else {
                    pos as u32
                }
            })
            .collect();
        if next != n_img {
            candle_core::bail!(
                "the prompt has {next} <image> tokens but the image gives {n_img} features"
            );
        }
        let table = Tensor::cat(&[&embeds.reshape((t, h))?, &img], 0)?;
        let index = Tensor::new(index, input_ids.device())?;
        table.index_select(&index, 0)?.reshape((1, t, h))
    }

    /// Full multimodal prefill: final hidden states (1, t, hidden); fills `cache`.
    pub fn forward(
        &self,
        input_ids: &Tensor,
        image_features: Option<&Tensor>,
        cache: &mut KvCache,
        mode: Mode,
    ) -> Result<Tensor> {
        let embeds = match image_features {
            Some(f) => self.merge_embeds(input_ids, f)?,
            None => self.text.embed(input_ids)?,
        };
        self.text.forward_embeds(&embeds, cache, mode)
    }
}

/// The distinct tiles of a frame. With a 1x1 grid the overview is the tile's exact pixels
/// (the processor passes a tile-sized image through unchanged), so there is one.
pub fn unique_tiles(pixels: &PixelValues) -> Result<Tensor> {
    let t = &pixels.tensor;
    if pixels.grid.rows * pixels.grid.cols == 1 && t.dim(0)? == 2 {
        return t.narrow(0, 0, 1);
    }
    Ok(t.clone())
}

/// Per-slot rows (`slots`, ..) from the rows of [`unique_tiles`]: one tile's output serves
/// every slot, else there is one row per slot already.
pub fn fill_slots(per_tile: Tensor, slots: usize) -> Result<Tensor> {
    if per_tile.dim(0)? == slots {
        return Ok(per_tile);
    }
    Tensor::cat(&vec![&per_tile; slots], 0)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_nn::VarMap;

    /// A very small Idefics3 (one layer each side) for gradient checks.
    pub(crate) fn micro_config() -> Idefics3Config {
        Idefics3Config::from_json_str(
            r#"{"model_type":"idefics3","image_token_id":7,"scale_factor":2,
                "text_config":{"vocab_size":32,"hidden_size":32,"intermediate_size":64,
                  "num_hidden_layers":1,"num_attention_heads":4,"num_key_value_heads":2,
                  "rms_norm_eps":1e-5,"rope_theta":100000.0},
                "vision_config":{"hidden_size":16,"intermediate_size":32,"num_hidden_layers":1,
                  "num_attention_heads":2,"image_size":16,"patch_size":4}}"#,
            "micro",
        )
        .unwrap()
    }

    pub(crate) fn random_varmap_model(cfg: &Idefics3Config) -> (VarMap, SmolVlm) {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let model = SmolVlm::load(vb, cfg).unwrap();
        for (i, var) in vm.all_vars().iter().enumerate() {
            let t = Tensor::randn(0f32, 0.3, var.shape(), &Device::Cpu).unwrap();
            // Offset 1-D tensors (norm weights) away from zero, as trained models are.
            let t = if var.rank() == 1 && i % 2 == 0 {
                (t + 1.0).unwrap()
            } else {
                t
            };
            var.set(&t).unwrap();
        }
        (vm, model)
    }

    pub(crate) fn loss(model: &SmolVlm, mode: Mode) -> Tensor {
        let dev = Device::Cpu;
        // Fixed pixels, so repeated calls compare the model and not the input.
        let pixels = (Tensor::arange(0f32, 1536.0, &dev).unwrap() * 0.37)
            .unwrap()
            .sin()
            .unwrap()
            .reshape((2, 3, 16, 16))
            .unwrap();
        let feats = model.image_features(&pixels, mode).unwrap();
        // 2 tiles x 4 embeddings each.
        let mut ids = vec![1u32, 2];
        ids.extend([7u32; 8]);
        ids.extend([3u32, 4, 5]);
        let ids = Tensor::new(ids.as_slice(), &dev)
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        let mut cache = model.text.new_cache();
        let h = model.forward(&ids, Some(&feats), &mut cache, mode).unwrap();
        let logits = model
            .text
            .logits(&h.squeeze(0).unwrap().narrow(0, 10, 3).unwrap())
            .unwrap();
        let target = Tensor::new(&[4u32, 5, 6], &dev).unwrap();
        candle_nn::loss::cross_entropy(&logits, &target).unwrap()
    }

    #[test]
    fn every_parameter_gets_a_gradient_in_train_mode() {
        let cfg = micro_config();
        let (vm, model) = random_varmap_model(&cfg);
        let grads = loss(&model, Mode::Train).backward().unwrap();
        let data = vm.data().lock().unwrap();
        let mut names: Vec<_> = data.keys().cloned().collect();
        names.sort();
        assert!(names.len() > 30, "{names:?}");
        for name in names {
            super::super::ops::assert_has_gradient(&grads, data[&name].as_tensor(), &name);
        }
    }

    #[test]
    fn fused_inference_ops_cut_the_graph() {
        // The check above must be able to fail: the fused ops record no backward pass.
        let cfg = micro_config();
        let (vm, model) = random_varmap_model(&cfg);
        let grads = loss(&model, Mode::Infer).backward().unwrap();
        let data = vm.data().lock().unwrap();
        let patch = &data["model.vision_model.embeddings.patch_embedding.weight"];
        assert!(grads.get(patch.as_tensor()).is_none());
    }

    #[test]
    fn train_and_infer_modes_agree() {
        let cfg = micro_config();
        let (_vm, model) = random_varmap_model(&cfg);
        let dev = Device::Cpu;
        let pixels = Tensor::randn(0f32, 1.0, (1, 3, 16, 16), &dev).unwrap();
        let a = model.image_features(&pixels, Mode::Infer).unwrap();
        let b = model.image_features(&pixels, Mode::Train).unwrap();
        assert!(super::super::vision::max_abs_diff(&a, &b).unwrap() < 1e-5);
    }
}
