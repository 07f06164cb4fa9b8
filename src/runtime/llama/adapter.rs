//! A LoRA adapter GGUF applied at runtime over the text weights (`--lora`): llama.cpp keeps the
//! base as stored (quantized or not) and adds `scale * alpha / r * B (A x)` to every adapted
//! matmul. Its action contract, when it has one, is the policy's. That it was made for this
//! base (the `litevla.adapter.*` sha256 keys) is checked with the pair's other byte checks,
//! before anything loads (`runtime::integrity`).

use super::{cpath, gguf_contract_json, read_meta_str, Context, Model};
use crate::action::ActionContract;
use crate::artifact::CONTRACT_KEY;
use crate::{Error, Result};
use llama_cpp_sys_2 as sys;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;

/// Which adapter to apply, at which scale (1: as trained).
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeLora {
    pub path: PathBuf,
    pub scale: f32,
}

/// A loaded adapter; llama.cpp frees it with the model.
pub(super) struct Adapter {
    ptr: NonNull<sys::llama_adapter_lora>,
    scale: f32,
    pub contract: Option<ActionContract>,
}

impl Adapter {
    /// Loads `lora` for `model` (read from `text`).
    pub fn load(model: &Model, lora: &RuntimeLora, text: &Path) -> Result<Self> {
        let path = &lora.path;
        if !path.is_file() {
            return Err(Error::ModelNotFound(format!(
                "LoRA adapter {}: no such file",
                path.display()
            )));
        }
        if !lora.scale.is_finite() {
            return Err(Error::Usage {
                flag: "--lora-scale".into(),
                msg: format!("{} is not a number", lora.scale),
            });
        }
        let c = cpath(path)?;
        // The factors cannot live in the repacked weights' buffer type and go to plain CPU
        // memory, one warning per tensor: the expected layout, logged at debug level.
        let per_tensor = |l: &str| l.contains("cannot use buft");
        // SAFETY: the model is alive; the path outlives the call.
        let raw = crate::llama_backend::with_llama_warnings_joined(per_tensor, || unsafe {
            sys::llama_adapter_lora_init(model.0.as_ptr(), c.as_ptr())
        });
        let ptr = NonNull::new(raw).ok_or_else(|| Error::Weights {
            path: path.display().to_string(),
            msg: format!(
                "llama.cpp could not load this LoRA adapter for {} (not an adapter GGUF, or \
                 its tensors do not fit the model; run with -v for its log)",
                text.display()
            ),
        })?;
        let meta = |key: &str| {
            // SAFETY: the adapter is alive (it lives as long as the model).
            read_meta_str(key, |k, buf, len| unsafe {
                sys::llama_adapter_meta_val_str(ptr.as_ptr(), k, buf, len)
            })
        };
        let contract = match meta(CONTRACT_KEY)? {
            Some(json) => Some(gguf_contract_json(model, &json, path)?),
            None => None,
        };
        Ok(Self {
            ptr,
            scale: lora.scale,
            contract,
        })
    }

    /// Applies the adapter to every decode of `ctx`.
    pub fn set_on(&self, ctx: &Context, path: &Path) -> Result<()> {
        let mut adapters = [self.ptr.as_ptr()];
        let mut scales = [self.scale];
        // SAFETY: one live adapter of the context's model and one scale.
        let rc = unsafe {
            sys::llama_set_adapters_lora(
                ctx.0.as_ptr(),
                adapters.as_mut_ptr(),
                1,
                scales.as_mut_ptr(),
            )
        };
        if rc != 0 {
            return Err(Error::Weights {
                path: path.display().to_string(),
                msg: format!("llama.cpp refused to apply the adapter (code {rc})"),
            });
        }
        Ok(())
    }
}
