//! Small filesystem helpers shared by the stages that read and write files.

use crate::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The whole of a UTF-8 text file, or an error naming it.
pub fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// A sibling of `path` used as the temporary name while writing it, so the final rename stays on
/// one filesystem (and is atomic there).
pub fn temp_sibling(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Writes `bytes` to `path` atomically: readers see the old file or the complete new one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temp_sibling(path);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(|e| Error::io(path, e))
}

/// Saves tensors as safetensors through a temporary sibling file and a rename.
pub fn save_safetensors_atomic(
    tensors: &std::collections::HashMap<String, candle_core::Tensor>,
    path: &Path,
) -> Result<()> {
    let tmp = temp_sibling(path);
    if let Err(e) = candle_core::safetensors::save(tensors, &tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.into());
    }
    persist(&tmp, path)
}

/// Renames a finished temporary file over `path`; on failure the temporary file is removed.
pub fn persist(tmp: &Path, path: &Path) -> Result<()> {
    std::fs::rename(tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(tmp);
        Error::io(path, e)
    })
}

/// A directory built under a temporary sibling name and moved into place as a whole, so a
/// failed or killed run never leaves a half-written folder under the final name. Dropped
/// without [`StagedDir::commit`], the staging folder is removed.
pub struct StagedDir {
    path: PathBuf,
    out: PathBuf,
    /// Where an existing `out` with content is moved while the new one takes its name.
    replaced: Option<PathBuf>,
    committed: bool,
}

impl StagedDir {
    /// Refuses an existing non-empty `out` unless `force`; `tag` names the stage in the
    /// staging folder's name (`.NAME.TAG-PID`).
    pub fn begin(out: &Path, force: bool, tag: &str) -> Result<Self> {
        let name = out
            .file_name()
            .ok_or_else(|| {
                Error::Invalid(format!(
                    "{}: the output must name a directory",
                    out.display()
                ))
            })?
            .to_string_lossy()
            .into_owned();
        let exists = out.exists();
        if exists && !out.is_dir() {
            return Err(Error::Invalid(format!(
                "{} exists and is not a directory",
                out.display()
            )));
        }
        let replace = exists && {
            let mut entries = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?;
            entries.next().is_some()
        };
        if replace && !force {
            return Err(Error::NotEmpty(out.to_path_buf()));
        }
        let parent = match out.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
        let pid = std::process::id();
        let path = parent.join(format!(".{name}.{tag}-{pid}"));
        let replaced = replace.then(|| parent.join(format!(".{name}.replaced-{pid}")));
        if path.exists() {
            std::fs::remove_dir_all(&path).map_err(|e| Error::io(&path, e))?;
        }
        std::fs::create_dir(&path).map_err(|e| Error::io(&path, e))?;
        Ok(Self {
            path,
            out: out.to_path_buf(),
            replaced,
            committed: false,
        })
    }

    /// Where to write the files.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Moves the finished folder to its final name (replacing an old one as a whole).
    pub fn commit(mut self) -> Result<()> {
        let out = self.out.clone();
        let io = |p: &Path| {
            let p = p.to_path_buf();
            move |e| Error::io(p, e)
        };
        if let Some(old) = self.replaced.clone() {
            std::fs::rename(&out, &old).map_err(io(&out))?;
            std::fs::rename(&self.path, &out).map_err(io(&out))?;
            self.committed = true;
            std::fs::remove_dir_all(&old).map_err(io(&old))?;
        } else {
            if out.exists() {
                std::fs::remove_dir(&out).map_err(io(&out))?;
            }
            std::fs::rename(&self.path, &out).map_err(io(&out))?;
            self.committed = true;
        }
        Ok(())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Files written under temporary sibling names ([`StagedFiles::stage`]) and renamed to their
/// final names only at [`StagedFiles::commit`], so a failed or killed run never leaves a
/// partial file under a final name. Dropped without commit, the temporary files are removed.
#[derive(Default)]
pub struct StagedFiles {
    /// (temporary, final), in commit order.
    files: Vec<(PathBuf, PathBuf)>,
}

impl StagedFiles {
    /// The temporary name to write `path` under.
    pub fn stage(&mut self, path: &Path) -> PathBuf {
        let tmp = temp_sibling(path);
        self.files.push((tmp.clone(), path.to_path_buf()));
        tmp
    }

    /// Renames every staged file to its final name, in the order they were staged.
    pub fn commit(mut self) -> Result<()> {
        for (tmp, path) in std::mem::take(&mut self.files) {
            std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
        }
        Ok(())
    }
}

impl Drop for StagedFiles {
    fn drop(&mut self) {
        for (tmp, _) in &self.files {
            let _ = std::fs::remove_file(tmp);
        }
    }
}

/// A config file's text and its name for messages, or the embedded default's (`name`).
pub fn text_or_embedded(
    path: Option<&Path>,
    embedded: &str,
    name: &str,
) -> Result<(String, String)> {
    match path {
        Some(p) => Ok((read_text(p)?, p.display().to_string())),
        None => Ok((embedded.to_string(), name.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_atomic_replaces_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn write_atomic_names_the_file_on_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("missing-dir").join("a.json");
        let e = write_atomic(&p, b"x").unwrap_err().to_string();
        assert!(e.contains("missing-dir"), "{e}");
    }

    #[test]
    fn staged_files_appear_only_at_commit() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        let mut s = StagedFiles::default();
        std::fs::write(s.stage(&a), b"1").unwrap();
        drop(s);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let mut s = StagedFiles::default();
        std::fs::write(s.stage(&a), b"1").unwrap();
        std::fs::write(s.stage(&b), b"2").unwrap();
        assert!(!a.exists() && !b.exists());
        s.commit().unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"1");
        assert_eq!(std::fs::read(&b).unwrap(), b"2");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }

    #[test]
    fn staged_dir_refuses_replaces_and_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ckpt");
        // Dropped without commit: nothing under the final name, no staging left.
        let s = StagedDir::begin(&out, false, "t").unwrap();
        std::fs::write(s.path().join("a"), b"1").unwrap();
        drop(s);
        assert!(!out.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let s = StagedDir::begin(&out, false, "t").unwrap();
        std::fs::write(s.path().join("a"), b"1").unwrap();
        s.commit().unwrap();
        assert_eq!(std::fs::read(out.join("a")).unwrap(), b"1");
        let e = StagedDir::begin(&out, false, "t").err().unwrap();
        assert!(matches!(e, Error::NotEmpty(_)), "{e}");
        let s = StagedDir::begin(&out, true, "t").unwrap();
        std::fs::write(s.path().join("b"), b"2").unwrap();
        s.commit().unwrap();
        // Replaced as a whole: the old file is gone.
        assert!(!out.join("a").exists());
        assert_eq!(std::fs::read(out.join("b")).unwrap(), b"2");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
