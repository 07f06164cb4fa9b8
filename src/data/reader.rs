//! Reading a dataset: rows stream from `frames.jsonl`, images are decoded only when asked for,
//! so memory does not grow with the number of frames.

use super::manifest::Manifest;
use super::problem::ProblemKind;
use super::record::{decode_rgb, parse_line, Row, SequenceTracker};
use super::split::{Split, Splits};
use super::{FRAMES_FILE, MANIFEST_FILE, SPLITS_FILE};
use crate::action::{Interval, DIMS};
use crate::{Error, Result};
use image::RgbImage;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

/// An opened dataset folder (manifest and split read and checked; frames not yet).
#[derive(Debug, Clone)]
pub struct Dataset {
    root: PathBuf,
    manifest: Manifest,
    splits: Splits,
}

impl Dataset {
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let root = dir.as_ref().to_path_buf();
        let mpath = root.join(MANIFEST_FILE);
        let manifest = Manifest::from_json(&crate::fsutil::read_text(&mpath)?).map_err(|msg| {
            Error::Dataset {
                location: mpath.display().to_string(),
                msg,
            }
        })?;
        let spath = root.join(SPLITS_FILE);
        let splits = Splits::from_json(&crate::fsutil::read_text(&spath)?).map_err(|msg| {
            Error::Dataset {
                location: spath.display().to_string(),
                msg,
            }
        })?;
        Ok(Dataset {
            root,
            manifest,
            splits,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn splits(&self) -> &Splits {
        &self.splits
    }

    /// Streams the rows of `split` in file order. A malformed row ends the stream with an error
    /// naming its line (run `litevla data check` for the full list).
    pub fn rows(&self, split: Split) -> Result<Rows> {
        let path = self.root.join(FRAMES_FILE);
        let file = File::open(&path).map_err(|e| Error::io(&path, e))?;
        Ok(Rows {
            lines: BufReader::new(file).lines(),
            path,
            line: 0,
            limits: self.manifest.limits(),
            tracker: SequenceTracker::default(),
            split,
            splits: self.splits.clone(),
        })
    }

    /// Where `row`'s image is on disk.
    pub fn image_path(&self, row: &Row) -> PathBuf {
        self.root.join(&row.image)
    }

    /// Decodes `row`'s image (8-bit RGB of the manifest's camera size, or an error).
    pub fn load_image(&self, row: &Row) -> Result<RgbImage> {
        decode_rgb(
            &self.image_path(row),
            &row.image,
            Some(self.manifest.camera),
        )
        .map_err(|kind| Error::Dataset {
            location: format!("{}:{}", self.root.join(FRAMES_FILE).display(), row.line),
            msg: kind.to_string(),
        })
    }

    /// The velocity limits the manifest declares.
    pub fn limits(&self) -> [Interval; DIMS] {
        self.manifest.limits()
    }
}

/// Iterator over the rows of one split.
pub struct Rows {
    lines: std::io::Lines<BufReader<File>>,
    path: PathBuf,
    line: usize,
    limits: [Interval; DIMS],
    tracker: SequenceTracker,
    split: Split,
    splits: Splits,
}

impl Rows {
    fn fail(&self, kinds: &[ProblemKind]) -> Error {
        Error::Dataset {
            location: format!("{}:{}", self.path.display(), self.line),
            msg: kinds
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("; "),
        }
    }
}

impl Iterator for Rows {
    type Item = Result<Row>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let text = match self.lines.next()? {
                Ok(t) => t,
                Err(e) => return Some(Err(Error::io(&self.path, e))),
            };
            self.line += 1;
            let row = match parse_line(&text, self.line, Some(&self.limits)) {
                Ok(r) => r,
                Err(e) => return Some(Err(self.fail(&e.problems))),
            };
            // Order is checked on every row, so a filtered split still sees a sound file.
            if let Some(p) = self.tracker.observe(self.line, &row.record) {
                return Some(Err(self.fail(&[p])));
            }
            if self.splits.contains(self.split, row.record.episode) {
                return Some(Ok(row));
            }
        }
    }
}
