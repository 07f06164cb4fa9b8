//! The demo's stages as data, and the runner that walks them: each stage's key is the sha256
//! of its name, parameters and inputs' hashes; a stage whose key and outputs match the last
//! run's record is skipped, and `demo.json` is rewritten after every stage.

use super::manifest::{RunManifest, StageRecord};
use crate::artifact::hash_path;
use crate::Result;
use indicatif::ProgressBar;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// One stage: what decides its work (name, parameters, inputs), what it leaves behind, and
/// the work itself.
pub(super) struct Stage<'a> {
    pub name: String,
    pub params: String,
    pub inputs: Vec<PathBuf>,
    pub outputs: Vec<PathBuf>,
    pub work: Box<dyn FnOnce() -> Result<()> + 'a>,
}

impl<'a> Stage<'a> {
    pub fn new(
        name: impl Into<String>,
        params: impl Into<String>,
        inputs: &[&Path],
        outputs: &[&Path],
        work: impl FnOnce() -> Result<()> + 'a,
    ) -> Self {
        Stage {
            name: name.into(),
            params: params.into(),
            inputs: inputs.iter().map(|p| p.to_path_buf()).collect(),
            outputs: outputs.iter().map(|p| p.to_path_buf()).collect(),
            work: Box::new(work),
        }
    }
}

pub(super) struct Runner<'a> {
    pub out: &'a Path,
    pub force: bool,
    pub previous: Vec<StageRecord>,
    pub manifest: RunManifest,
    pub bar: &'a ProgressBar,
}

impl Runner<'_> {
    /// Runs each stage in turn.
    pub fn walk<'s>(&mut self, stages: impl IntoIterator<Item = Stage<'s>>) -> Result<()> {
        stages.into_iter().try_for_each(|s| self.stage(s))
    }

    /// Runs `stage`'s work unless the last run recorded the same key and its outputs are
    /// unchanged.
    fn stage(&mut self, stage: Stage<'_>) -> Result<()> {
        let name = stage.name.as_str();
        self.bar.set_message(name.to_string());
        // Off a terminal the bar draws nothing; these lines say what it would.
        let which = format!(
            "demo: stage {}/{} {name}",
            self.bar.position() + 1,
            self.bar.length().unwrap_or(0)
        );
        crate::progress::note(format_args!("{which} started"));
        let mut h = Sha256::new();
        h.update(name.as_bytes());
        h.update(stage.params.as_bytes());
        let mut ins = BTreeMap::new();
        for i in &stage.inputs {
            let d = hash_path(i)?;
            h.update(d.as_bytes());
            ins.insert(self.rel(i), d);
        }
        let key = format!("{:x}", h.finalize());
        let t0 = Instant::now();
        let prev = self
            .previous
            .iter()
            .find(|s| s.name == name && s.key == key);
        let unchanged = !self.force
            && prev.is_some_and(|p| {
                stage.outputs.iter().all(|o| {
                    p.outputs
                        .get(&self.rel(o))
                        .is_some_and(|want| hash_path(o).is_ok_and(|got| &got == want))
                })
            });
        if !unchanged {
            (stage.work)()?;
        }
        let mut outs = BTreeMap::new();
        for o in &stage.outputs {
            outs.insert(self.rel(o), hash_path(o)?);
        }
        let took = t0.elapsed();
        if unchanged {
            crate::progress::note(format_args!("{which} skipped: unchanged"));
        } else {
            crate::progress::note(format_args!(
                "{which} done in {}",
                crate::progress::clock(took)
            ));
        }
        self.manifest.stages.push(StageRecord {
            name: stage.name,
            key,
            inputs: ins,
            outputs: outs,
            seconds: took.as_secs_f64(),
            skipped: unchanged,
        });
        self.save()?;
        self.bar.inc(1);
        Ok(())
    }

    fn rel(&self, p: &Path) -> String {
        p.strip_prefix(self.out)
            .unwrap_or(p)
            .to_string_lossy()
            .into_owned()
    }

    pub fn save(&self) -> Result<()> {
        let json = serde_json::to_string_pretty(&self.manifest).expect("manifest serializes");
        crate::fsutil::write_atomic(&self.out.join("demo.json"), json.as_bytes())
    }
}
