//! The one processor that training and inference share: frame -> pixel tiles, instruction ->
//! chat prompt with the image block, prompt -> token ids.
//!
//! The frame layout is the one stock llama.cpp (mtmd) uses for idefics3 when
//! `clip.vision.preproc_image_size` equals the tile size: tiles (a 1x1 grid for any frame at
//! the canonical setting) followed by the overview image, each `image_seq_len` embeddings.

use super::config::Idefics3Config;
use super::hub::CheckpointFiles;
use super::image::{self, PixelValues, PreprocessorConfig, TileGrid};
use crate::{Error, Result};
use std::path::Path;

pub const IMAGE_TOKEN: &str = "<image>";
pub const FAKE_TOKEN: &str = "<fake_token_around_image>";
pub const GLOBAL_IMG_TOKEN: &str = "<global-img>";
pub const END_OF_UTTERANCE: &str = "<end_of_utterance>";

/// A prompt ready for the model.
#[derive(Debug)]
pub struct Encoded {
    pub prompt: String,
    pub input_ids: Vec<u32>,
    pub pixels: PixelValues,
}

pub struct Processor {
    tokenizer: tokenizers::Tokenizer,
    chat_template: String,
    image_cfg: PreprocessorConfig,
    tile: usize,
    longest_edge: usize,
    image_seq_len: usize,
    end_of_utterance: u32,
}

impl Processor {
    /// Build from a checkpoint's files. The image is tiled at `longest_edge` = the vision tile
    /// size (the canonical layout), whatever `preprocessor_config.json` says about splitting.
    pub fn load(files: &CheckpointFiles, cfg: &Idefics3Config) -> Result<Self> {
        let tok_path = files.tokenizer.display().to_string();
        let tokenizer =
            tokenizers::Tokenizer::from_file(&files.tokenizer).map_err(|e| Error::Tokenizer {
                path: tok_path.clone(),
                msg: e.to_string(),
            })?;
        let image_cfg = match &files.preprocessor {
            Some(p) => PreprocessorConfig::from_file(p)?,
            None => PreprocessorConfig::default(),
        };
        let chat_template = load_chat_template(&files.dir)?;
        let tile = cfg.vision_config.image_size;
        let need = |tok: &str| {
            tokenizer.token_to_id(tok).ok_or_else(|| Error::Tokenizer {
                path: tok_path.clone(),
                msg: format!("vocabulary has no {tok} token, which the SmolVLM prompt needs"),
            })
        };
        for tok in [FAKE_TOKEN, GLOBAL_IMG_TOKEN, "<row_1_col_1>"] {
            need(tok)?;
        }
        let image_id = need(IMAGE_TOKEN)?;
        if image_id != cfg.image_token_id {
            return Err(Error::Tokenizer {
                path: tok_path,
                msg: format!(
                    "{IMAGE_TOKEN} is id {image_id} but config.json says image_token_id {}",
                    cfg.image_token_id
                ),
            });
        }
        let end_of_utterance = need(END_OF_UTTERANCE)?;
        Ok(Self {
            tokenizer,
            chat_template,
            image_cfg,
            tile,
            longest_edge: tile,
            image_seq_len: cfg.image_seq_len(),
            end_of_utterance,
        })
    }

    pub fn tokenizer(&self) -> &tokenizers::Tokenizer {
        &self.tokenizer
    }

    pub fn end_of_utterance(&self) -> u32 {
        self.end_of_utterance
    }

    pub fn tile_size(&self) -> usize {
        self.tile
    }

    /// The chat prompt for one user turn (image first, then the instruction) with the
    /// generation prompt, and `<image>` expanded for `grid`.
    pub fn prompt(&self, instruction: &str, grid: &TileGrid) -> Result<String> {
        chat_prompt(&self.chat_template, instruction, &self.image_block(grid))
    }

    /// HF `_prompt_split_image`; equal to mtmd's idefics3 token layout (the last row's "\n"
    /// and the overview's leading "\n" form one "\n\n").
    pub fn image_block(&self, grid: &TileGrid) -> String {
        let img = IMAGE_TOKEN.repeat(self.image_seq_len);
        let mut s = String::new();
        for r in 1..=grid.rows {
            for c in 1..=grid.cols {
                s.push_str(&format!("{FAKE_TOKEN}<row_{r}_col_{c}>{img}"));
            }
            s.push('\n');
        }
        s.push_str(&format!(
            "\n{FAKE_TOKEN}{GLOBAL_IMG_TOKEN}{img}{FAKE_TOKEN}"
        ));
        s
    }

    pub fn tokenize(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| Error::Invalid(format!("tokenizing the prompt: {e}")))?;
        Ok(enc.get_ids().to_vec())
    }

    pub fn pixels(&self, frame: &::image::RgbImage) -> Result<PixelValues> {
        image::preprocess(frame, &self.image_cfg, self.tile, self.longest_edge)
    }

    /// Frame + instruction -> token ids and pixel tiles.
    pub fn encode(&self, frame: &::image::RgbImage, instruction: &str) -> Result<Encoded> {
        let pixels = self.pixels(frame)?;
        let prompt = self.prompt(instruction, &pixels.grid)?;
        let input_ids = self.tokenize(&prompt)?;
        Ok(Encoded {
            prompt,
            input_ids,
            pixels,
        })
    }
}

/// The template from `chat_template.json`, else `tokenizer_config.json`'s `chat_template`.
fn load_chat_template(dir: &Path) -> Result<String> {
    for (file, key) in [
        ("chat_template.json", "chat_template"),
        ("tokenizer_config.json", "chat_template"),
    ] {
        let path = dir.join(file);
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Config {
            path: path.display().to_string(),
            msg: e.to_string(),
        })?;
        if let Some(t) = v.get(key).and_then(|t| t.as_str()) {
            return Ok(t.to_string());
        }
    }
    Err(Error::Config {
        path: dir.display().to_string(),
        msg: "no chat template (chat_template.json or tokenizer_config.json chat_template)".into(),
    })
}

/// The one-turn chat prompt with the image's place filled by `image`: the expanded image block
/// for candle, mtmd's media marker for llama.cpp (which expands it the same way).
pub fn chat_prompt(template: &str, instruction: &str, image: &str) -> Result<String> {
    let rendered = render_chat(template, instruction)?;
    let n = rendered.matches(IMAGE_TOKEN).count();
    if n != 1 {
        return Err(Error::Invalid(format!(
            "the chat template rendered {n} {IMAGE_TOKEN} markers for one image"
        )));
    }
    Ok(rendered.replacen(IMAGE_TOKEN, image, 1))
}

/// Render the checkpoint's Jinja chat template, as `apply_chat_template` does, for
/// `[{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}]`.
pub fn render_chat(template: &str, instruction: &str) -> Result<String> {
    let mut env = minijinja::Environment::new();
    env.add_template("chat", template)
        .map_err(|e| Error::Invalid(format!("chat template does not parse: {e}")))?;
    let messages = serde_json::json!([{
        "role": "user",
        "content": [{"type": "image"}, {"type": "text", "text": instruction}],
    }]);
    env.get_template("chat")
        .and_then(|t| {
            t.render(minijinja::context! {
                messages => minijinja::Value::from(minijinja::value::Serde(&messages)),
                add_generation_prompt => true,
                bos_token => "",
                eos_token => "",
            })
        })
        .map_err(|e| Error::Invalid(format!("rendering the chat template: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SmolVLM-256M-Instruct's template, verbatim (research notes §1.5).
    const SMOLVLM_TEMPLATE: &str = "<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}{% elif line['type'] == 'image' %}{{ '<image>' }}{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}";

    #[test]
    fn smolvlm_template_renders_like_transformers() {
        let s = render_chat(SMOLVLM_TEMPLATE, "drive to the red cube").unwrap();
        assert_eq!(
            s,
            "<|im_start|>User:<image>drive to the red cube<end_of_utterance>\nAssistant:"
        );
    }
}
