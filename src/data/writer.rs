//! Writing a dataset: everything goes into a hidden sibling folder that is renamed into place
//! by `finish`, so a reader never sees half a dataset.

use super::manifest::Manifest;
use super::problem::ProblemKind;
use super::record::{LineOut, Record, SequenceTracker};
use super::split::Splits;
use super::{FRAMES_FILE, IMAGES_DIR, MANIFEST_FILE, SPLITS_FILE};
use crate::{Error, Result};
use image::RgbImage;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// How frames are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ImageFormat {
    /// Lossless; fast compression (frames are written far more often than read).
    #[default]
    Png,
    Jpeg {
        quality: u8,
    },
}

impl ImageFormat {
    fn extension(self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg { .. } => "jpg",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct WriterOptions {
    pub image_format: ImageFormat,
    /// Seed and fraction of the episode split written by `finish`.
    pub split_seed: u64,
    pub val_fraction: f32,
    /// Replace an existing dataset at the destination (only when `finish` succeeds).
    pub overwrite: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            image_format: ImageFormat::Png,
            split_seed: 0,
            val_fraction: 0.1,
            overwrite: false,
        }
    }
}

/// Writes a dataset frame by frame. Dropping it without `finish` leaves nothing behind.
pub struct DatasetWriter {
    dest: PathBuf,
    tmp: PathBuf,
    manifest: Manifest,
    options: WriterOptions,
    frames: Option<BufWriter<File>>,
    tracker: SequenceTracker,
    episodes: Vec<u64>,
    count: u64,
}

/// What `finish` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct WriteSummary {
    pub dir: PathBuf,
    pub frames: u64,
    pub episodes: usize,
    pub splits: Splits,
}

impl DatasetWriter {
    /// Starts a dataset at `dir` with default options (PNG, 10 % val episodes, seed 0).
    pub fn create(dir: impl AsRef<Path>, manifest: Manifest) -> Result<Self> {
        Self::with_options(dir, manifest, WriterOptions::default())
    }

    pub fn with_options(
        dir: impl AsRef<Path>,
        manifest: Manifest,
        options: WriterOptions,
    ) -> Result<Self> {
        let dest = dir.as_ref().to_path_buf();
        let problems = manifest.problems();
        if !problems.is_empty() {
            return Err(Error::Dataset {
                location: dest.join(MANIFEST_FILE).display().to_string(),
                msg: problems.join("; "),
            });
        }
        if dest.exists() && !options.overwrite {
            return Err(Error::Dataset {
                location: dest.display().to_string(),
                msg: "already exists (choose another folder or overwrite it)".into(),
            });
        }
        let tmp = crate::fsutil::temp_sibling(&dest);
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(&tmp, e))?;
        }
        std::fs::create_dir_all(tmp.join(IMAGES_DIR)).map_err(|e| Error::io(&tmp, e))?;
        let frames_path = tmp.join(FRAMES_FILE);
        let frames = File::create(&frames_path).map_err(|e| Error::io(&frames_path, e))?;
        Ok(DatasetWriter {
            dest,
            tmp,
            manifest,
            options,
            frames: Some(BufWriter::new(frames)),
            tracker: SequenceTracker::default(),
            episodes: Vec::new(),
            count: 0,
        })
    }

    /// Adds a side file (e.g. the world config that made the frames) to the dataset folder;
    /// like the frames it appears only when `finish` succeeds.
    pub fn add_file(&self, name: &str, bytes: &[u8]) -> Result<()> {
        let path = self.tmp.join(name);
        std::fs::write(&path, bytes).map_err(|e| Error::io(&path, e))
    }

    /// Frames pushed so far (for progress bars).
    pub fn frames(&self) -> u64 {
        self.count
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Appends one step. Refuses anything `litevla data check` would flag: wrong image size,
    /// non-finite or out-of-limit actions, an empty instruction, steps out of order.
    pub fn push(&mut self, record: &Record, image: &RgbImage) -> Result<()> {
        let cam = self.manifest.camera;
        let line = self.count as usize + 1;
        let refuse = |kinds: Vec<ProblemKind>| Error::Dataset {
            location: format!("{}:{line}", self.dest.join(FRAMES_FILE).display()),
            msg: kinds
                .iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join("; "),
        };
        let mut problems = record.problems(Some(&self.manifest.limits()));
        if image.dimensions() != (cam.width, cam.height) {
            problems.push(ProblemKind::WrongImageSize {
                path: "(pushed frame)".into(),
                width: image.width(),
                height: image.height(),
                expected_width: cam.width,
                expected_height: cam.height,
            });
        }
        if !problems.is_empty() {
            return Err(refuse(problems));
        }
        if let Some(p) = self.tracker.observe(line, record) {
            return Err(refuse(vec![p]));
        }
        let rel = format!(
            "{IMAGES_DIR}/{:06}/{:06}.{}",
            record.episode,
            record.step,
            self.options.image_format.extension()
        );
        if self.episodes.last() != Some(&record.episode) {
            self.episodes.push(record.episode);
            let d = self
                .tmp
                .join(IMAGES_DIR)
                .join(format!("{:06}", record.episode));
            std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
        }
        let path = self.tmp.join(&rel);
        encode_image(image, &path, self.options.image_format)?;
        let out = LineOut {
            episode: record.episode,
            step: record.step,
            image: &rel,
            instruction: &record.instruction,
            action: record.action.to_array(),
            done: record.done,
        };
        let frames = self.frames.as_mut().expect("open until finish");
        let frames_path = self.tmp.join(FRAMES_FILE);
        serde_json::to_writer(&mut *frames, &out)
            .map_err(std::io::Error::other)
            .and_then(|_| frames.write_all(b"\n"))
            .map_err(|e| Error::io(&frames_path, e))?;
        self.count += 1;
        Ok(())
    }

    /// Writes the manifest and the split, then moves the dataset into place.
    pub fn finish(self) -> Result<WriteSummary> {
        let splits = Splits::make(
            &self.episodes,
            self.options.split_seed,
            self.options.val_fraction,
        );
        self.finish_with(splits)
    }

    /// [`DatasetWriter::finish`] with `val` as the validation episodes instead of a drawn
    /// split (an aggregate keeps its source's; the options' seed is recorded).
    pub fn finish_keeping_val(self, val: &[u64]) -> Result<WriteSummary> {
        let splits = Splits::with_val(&self.episodes, val, self.options.split_seed);
        self.finish_with(splits)
    }

    fn finish_with(mut self, splits: Splits) -> Result<WriteSummary> {
        if self.count == 0 {
            return Err(Error::Dataset {
                location: self.dest.display().to_string(),
                msg: "no frames were written".into(),
            });
        }
        let frames_path = self.tmp.join(FRAMES_FILE);
        let file = self
            .frames
            .take()
            .expect("open until finish")
            .into_inner()
            .map_err(|e| Error::io(&frames_path, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&frames_path, e))?;
        for (name, text) in [
            (SPLITS_FILE, splits.to_json()),
            (MANIFEST_FILE, self.manifest.to_json()),
        ] {
            crate::fsutil::write_atomic(&self.tmp.join(name), text.as_bytes())?;
        }
        let old = self.dest.with_file_name(format!(
            ".{}.old-{}",
            self.dest.file_name().unwrap_or_default().to_string_lossy(),
            std::process::id()
        ));
        let replacing = self.dest.exists();
        if replacing {
            std::fs::rename(&self.dest, &old).map_err(|e| Error::io(&self.dest, e))?;
        }
        std::fs::rename(&self.tmp, &self.dest).map_err(|e| Error::io(&self.dest, e))?;
        if replacing {
            std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
        }
        Ok(WriteSummary {
            dir: self.dest.clone(),
            frames: self.count,
            episodes: self.episodes.len(),
            splits,
        })
    }
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        // Unfinished (error or early return): the temporary folder is garbage.
        if self.tmp.exists() {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

fn encode_image(image: &RgbImage, path: &Path, format: ImageFormat) -> Result<()> {
    use image::codecs::{jpeg::JpegEncoder, png};
    let file = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = BufWriter::new(file);
    let result = match format {
        ImageFormat::Png => image.write_with_encoder(png::PngEncoder::new_with_quality(
            &mut w,
            png::CompressionType::Fast,
            png::FilterType::Adaptive,
        )),
        ImageFormat::Jpeg { quality } => {
            image.write_with_encoder(JpegEncoder::new_with_quality(&mut w, quality))
        }
    };
    result.map_err(|e| Error::Image {
        path: path.display().to_string(),
        msg: e.to_string(),
    })?;
    w.flush().map_err(|e| Error::io(path, e))
}
