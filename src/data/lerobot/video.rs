//! LeRobot's video features: each episode's frames decoded from its mp4 by the `ffmpeg`
//! binary, streamed as raw RGB one frame at a time.

use super::rows::SourceRow;
use crate::data::manifest::Camera;
use crate::{Error, Result};
use image::RgbImage;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// Environment variable naming the ffmpeg binary (default: `ffmpeg` on PATH).
pub const FFMPEG_ENV: &str = "LITEVLA_FFMPEG";

/// Where an episode's frames are in a video file.
#[derive(Debug, Clone)]
pub(super) struct VideoSpan {
    pub(super) file: PathBuf,
    pub(super) from_timestamp: f64,
}

fn ffmpeg_missing(ffmpeg: &Path, key: &str) -> Error {
    Error::Invalid(format!(
        "feature {key:?} is stored as video; decoding it needs ffmpeg, which was not found \
         ({:?}). Install ffmpeg or set {FFMPEG_ENV} to its path.",
        ffmpeg
    ))
}

pub(super) fn ensure_ffmpeg(ffmpeg: &Path, key: &str) -> Result<()> {
    match Command::new(ffmpeg)
        .arg("-version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
    {
        Ok(s) if s.success() => Ok(()),
        _ => Err(ffmpeg_missing(ffmpeg, key)),
    }
}

/// Frames of one episode, streamed from ffmpeg as raw RGB (one frame in memory at a time).
pub(super) struct VideoFrames {
    child: std::process::Child,
    stdout: std::process::ChildStdout,
    file: PathBuf,
    camera: Camera,
    got: usize,
    want: usize,
}

impl VideoFrames {
    pub(super) fn open(
        ffmpeg: &Path,
        key: &str,
        span: &VideoSpan,
        rows: &[SourceRow],
        fps: f64,
        camera: Camera,
    ) -> Result<Self> {
        // Rows must be consecutive frames: then frame k of the decoded run belongs to row k.
        let t0 = rows[0].timestamp;
        if let Some((k, r)) = rows
            .iter()
            .enumerate()
            .find(|(k, r)| (r.timestamp - t0 - *k as f64 / fps).abs() > 0.25 / fps)
        {
            return Err(Error::dataset(
                &span.file,
                format!(
                    "episode {}: frame {} has timestamp {} but {} was due (only consecutive \
                     frames are supported)",
                    r.episode,
                    r.step,
                    r.timestamp,
                    t0 + k as f64 / fps
                ),
            ));
        }
        // Seek half a frame early so rounding in the container's timestamps cannot skip one.
        let start = (span.from_timestamp + t0 - 0.5 / fps).max(0.0);
        let mut child = Command::new(ffmpeg)
            .args([
                "-v",
                "error",
                "-nostdin",
                "-ss",
                &format!("{start:.6}"),
                "-i",
            ])
            .arg(&span.file)
            .args(["-an", "-frames:v", &rows.len().to_string()])
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| match e.kind() {
                std::io::ErrorKind::NotFound => ffmpeg_missing(ffmpeg, key),
                _ => Error::io(ffmpeg, e),
            })?;
        let stdout = child.stdout.take().expect("piped");
        Ok(VideoFrames {
            child,
            stdout,
            file: span.file.clone(),
            camera,
            got: 0,
            want: rows.len(),
        })
    }

    fn stderr(&mut self) -> String {
        let mut s = String::new();
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut s);
        }
        s.trim().to_string()
    }

    pub(super) fn next_frame(&mut self, episode: u64) -> Result<RgbImage> {
        let (w, h) = (self.camera.width, self.camera.height);
        let mut buf = vec![0u8; (w * h * 3) as usize];
        if let Err(e) = self.stdout.read_exact(&mut buf) {
            let _ = self.child.kill();
            let _ = self.child.wait();
            let msg = self.stderr();
            return Err(Error::dataset(
                &self.file,
                format!(
                    "episode {episode}: ffmpeg gave {} of {} frames of {w}x{h} ({e}){}",
                    self.got,
                    self.want,
                    if msg.is_empty() {
                        String::new()
                    } else {
                        format!(": {msg}")
                    }
                ),
            ));
        }
        self.got += 1;
        Ok(RgbImage::from_raw(w, h, buf).expect("buffer sized for the frame"))
    }

    pub(super) fn finish(mut self) -> Result<()> {
        // Anything beyond the frames asked for would mean the size guess was wrong.
        let mut extra = Vec::new();
        let _ = self.stdout.read_to_end(&mut extra);
        let status = self.child.wait().map_err(|e| Error::io(&self.file, e))?;
        if !status.success() || !extra.is_empty() {
            let msg = self.stderr();
            return Err(Error::dataset(
                &self.file,
                format!(
                    "ffmpeg failed ({status}, {} stray bytes; is the video {}x{}?): {msg}",
                    extra.len(),
                    self.camera.width,
                    self.camera.height
                ),
            ));
        }
        Ok(())
    }
}
