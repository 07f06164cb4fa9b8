//! The recipe options `fine-tune` and `pretrain` share.

use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct RecipeArgs {
    /// Recipe TOML (docs/recipes.md); without it, the command's embedded default.
    #[arg(long)]
    pub recipe: Option<PathBuf>,
    /// Override a recipe key, e.g. `--set train.max_steps=20` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Continue from the newest checkpoint in the recipe's output folder.
    #[arg(long)]
    pub resume: bool,
}

impl RecipeArgs {
    /// The recipe's text and its origin for messages: the file, else `embedded` (`name`).
    pub fn text(&self, embedded: &str, name: &str) -> anyhow::Result<(String, String)> {
        Ok(crate::fsutil::text_or_embedded(
            self.recipe.as_deref(),
            embedded,
            name,
        )?)
    }
}
