//! Where a checkpoint comes from: a local HF-layout folder, the HF cache, or the Hub.

use crate::{Error, Result};
use std::path::{Path, PathBuf};

/// The files of one HF-layout checkpoint.
#[derive(Debug, Clone)]
pub struct CheckpointFiles {
    /// What the user passed (a folder or a repo id), for messages and manifests.
    pub source: String,
    /// The folder holding the files (a snapshot folder for Hub checkpoints).
    pub dir: PathBuf,
    pub config: PathBuf,
    /// `model.safetensors`, or every shard named by `model.safetensors.index.json`.
    pub weights: Vec<PathBuf>,
    pub tokenizer: PathBuf,
    pub preprocessor: Option<PathBuf>,
    pub generation: Option<PathBuf>,
}

impl CheckpointFiles {
    /// The weight files, comma-separated, for messages.
    pub fn weights_label(&self) -> String {
        self.weights
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Every tensor's name and shape, sorted by name (the order export and import walk).
    pub fn tensor_shapes(
        st: &candle_core::safetensors::MmapedSafetensors,
    ) -> Vec<(String, Vec<usize>)> {
        let mut v: Vec<(String, Vec<usize>)> = st
            .tensors()
            .into_iter()
            .map(|(n, t)| (n, t.shape().to_vec()))
            .collect();
        v.sort();
        v
    }

    /// Every weight file memory-mapped, read-only.
    pub fn mmap_weights(&self) -> crate::Result<candle_core::safetensors::MmapedSafetensors> {
        // SAFETY: read-only maps; litevla never writes a checkpoint in place (writes go to a
        // temp file that is renamed).
        unsafe { candle_core::safetensors::MmapedSafetensors::multi(&self.weights) }.map_err(|e| {
            crate::Error::Weights {
                path: self.weights_label(),
                msg: e.to_string(),
            }
        })
    }
}

const INDEX: &str = "model.safetensors.index.json";
const SINGLE: &str = "model.safetensors";

/// Resolve `source`: an existing folder is used as is; anything else is a Hub repo id
/// (`owner/name`), looked up in the HF cache (`$HF_HOME/hub`, default
/// `~/.cache/huggingface/hub`) and, unless `HF_HUB_OFFLINE=1`, downloaded.
pub fn resolve(source: &str) -> Result<CheckpointFiles> {
    let path = Path::new(source);
    if path.is_dir() {
        return from_folder(source, path);
    }
    if path.exists() {
        return Err(Error::ModelNotFound(format!(
            "{source} is a file; --model takes a checkpoint folder or a Hub repo id"
        )));
    }
    if !looks_like_repo_id(source) {
        return Err(Error::ModelNotFound(format!(
            "{source}: no such folder, and not a Hub repo id of the form owner/name"
        )));
    }
    from_hub(&hub_cache(), source, offline())
}

fn looks_like_repo_id(s: &str) -> bool {
    let mut parts = s.split('/');
    let ok = |p: Option<&str>| {
        p.is_some_and(|p| {
            !p.is_empty()
                && p.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        })
    };
    ok(parts.next()) && ok(parts.next()) && parts.next().is_none()
}

fn from_folder(source: &str, dir: &Path) -> Result<CheckpointFiles> {
    let need = |name: &str| -> Result<PathBuf> {
        let p = dir.join(name);
        if p.is_file() {
            Ok(p)
        } else {
            Err(Error::ModelNotFound(format!(
                "{}: checkpoint folder has no {name}",
                dir.display()
            )))
        }
    };
    let opt = |name: &str| Some(dir.join(name)).filter(|p| p.is_file());
    let config = need("config.json")?;
    let weights = if let Some(index) = opt(INDEX) {
        shards(&index)?
            .into_iter()
            .map(|s| need(&s))
            .collect::<Result<Vec<_>>>()?
    } else {
        vec![need(SINGLE)?]
    };
    Ok(CheckpointFiles {
        source: source.to_string(),
        dir: dir.to_path_buf(),
        config,
        weights,
        tokenizer: need("tokenizer.json")?,
        preprocessor: opt("preprocessor_config.json"),
        generation: opt("generation_config.json"),
    })
}

/// Shard file names listed in a `model.safetensors.index.json`, sorted and deduplicated.
fn shards(index: &Path) -> Result<Vec<String>> {
    let text = crate::fsutil::read_text(index)?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Config {
        path: index.display().to_string(),
        msg: e.to_string(),
    })?;
    let map = v
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| Error::Config {
            path: index.display().to_string(),
            msg: "no weight_map object".into(),
        })?;
    let mut files: Vec<String> = map
        .values()
        .filter_map(|f| f.as_str().map(str::to_string))
        .collect();
    files.sort();
    files.dedup();
    Ok(files)
}

fn hub_cache() -> hf_hub::Cache {
    if let Ok(dir) = std::env::var("HF_HUB_CACHE") {
        return hf_hub::Cache::new(dir.into());
    }
    hf_hub::Cache::from_env()
}

fn offline() -> bool {
    std::env::var("HF_HUB_OFFLINE").is_ok_and(|v| v == "1" || v.eq_ignore_ascii_case("true"))
}

fn from_hub(cache: &hf_hub::Cache, repo_id: &str, offline: bool) -> Result<CheckpointFiles> {
    let cached = cache.repo(hf_hub::Repo::model(repo_id.to_string()));
    if let Some(config) = cached.get("config.json") {
        let dir = config
            .parent()
            .expect("cache file has a folder")
            .to_path_buf();
        return from_folder(repo_id, &dir);
    }
    let not_found = |why: String| {
        Error::ModelNotFound(format!(
            "{repo_id}: {why}\n  looked in the HF cache at {}\n  \
             to run offline, pass a local HF-layout folder instead: --model DIR",
            cache.path().display()
        ))
    };
    if offline {
        return Err(not_found(
            "not in the HF cache and HF_HUB_OFFLINE is set".into(),
        ));
    }
    let api = hf_hub::api::sync::ApiBuilder::from_cache(cache.clone())
        .with_progress(true)
        .build()
        .map_err(|e| not_found(format!("cannot start the Hub client: {e}")))?;
    let repo = api.model(repo_id.to_string());
    let info = repo
        .info()
        .map_err(|e| not_found(format!("cannot reach the Hub: {e}")))?;
    let listed: Vec<String> = info.siblings.into_iter().map(|s| s.rfilename).collect();
    let fetch = |name: &str| -> Result<PathBuf> {
        repo.get(name)
            .map_err(|e| not_found(format!("downloading {name} failed: {e}")))
    };
    let mut wanted = vec!["config.json", "tokenizer.json"];
    wanted.extend(
        [
            "preprocessor_config.json",
            "generation_config.json",
            "tokenizer_config.json",
        ]
        .into_iter()
        .filter(|f| listed.iter().any(|l| l == f)),
    );
    let mut dir = None;
    for name in wanted {
        dir = fetch(name)?.parent().map(Path::to_path_buf);
    }
    if listed.iter().any(|l| l == INDEX) {
        let index = fetch(INDEX)?;
        for shard in shards(&index)? {
            fetch(&shard)?;
        }
    } else {
        fetch(SINGLE)?;
    }
    let dir = dir.expect("at least config.json was fetched");
    from_folder(repo_id, &dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repo_ids_and_paths_are_told_apart() {
        assert!(looks_like_repo_id("HuggingFaceTB/SmolVLM-256M-Instruct"));
        assert!(!looks_like_repo_id("a/b/c"));
        assert!(!looks_like_repo_id("checkpoints"));
        assert!(!looks_like_repo_id("/abs/path"));
    }

    #[test]
    fn offline_miss_names_repo_cache_and_the_folder_option() {
        let tmp = tempfile::tempdir().unwrap();
        let cache = hf_hub::Cache::new(tmp.path().to_path_buf());
        let e = from_hub(&cache, "HuggingFaceTB/SmolVLM-256M-Instruct", true)
            .unwrap_err()
            .to_string();
        assert!(e.contains("HuggingFaceTB/SmolVLM-256M-Instruct"), "{e}");
        assert!(e.contains(&tmp.path().display().to_string()), "{e}");
        assert!(e.contains("--model DIR"), "{e}");
    }

    #[test]
    fn folder_without_weights_is_refused_by_name() {
        let tmp = tempfile::tempdir().unwrap();
        std::fs::write(tmp.path().join("config.json"), "{}").unwrap();
        let e = resolve(tmp.path().to_str().unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("model.safetensors"), "{e}");
    }

    #[test]
    fn cached_hub_snapshot_is_found_offline() {
        let tmp = tempfile::tempdir().unwrap();
        let repo = tmp.path().join("models--o--m");
        let snap = repo.join("snapshots").join("abc");
        std::fs::create_dir_all(&snap).unwrap();
        std::fs::create_dir_all(repo.join("refs")).unwrap();
        std::fs::write(repo.join("refs").join("main"), "abc").unwrap();
        for f in ["config.json", "model.safetensors", "tokenizer.json"] {
            std::fs::write(snap.join(f), "x").unwrap();
        }
        let cache = hf_hub::Cache::new(tmp.path().to_path_buf());
        let files = from_hub(&cache, "o/m", true).unwrap();
        assert_eq!(files.dir, snap);
    }
}
