//! Import of LeRobot datasets (codebase v2.1 and v3.0) into the litevla format.
//!
//! Layout as written by huggingface/lerobot (`datasets/utils.py`, `dataset_writer.py`,
//! `scripts/convert_dataset_v21_to_v30.py`):
//! - `meta/info.json`: `codebase_version`, `fps`, `features` (name -> dtype, shape), the
//!   `data_path` / `video_path` templates, `chunks_size`.
//! - v2.1: one parquet per episode (`data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}
//!   .parquet`), `meta/episodes.jsonl`, `meta/tasks.jsonl`, one mp4 per episode and camera.
//! - v3.0: episodes concatenated into `data/chunk-{chunk_index:03d}/file-{file_index:03d}
//!   .parquet` and mp4 files; `meta/episodes/chunk-*/file-*.parquet` says where each episode is
//!   (`data/chunk_index`, `videos/{key}/from_timestamp`, ...); `meta/tasks.parquet`.
//! - Image features are parquet structs `{bytes, path}`; video features live only in the mp4s
//!   and are decoded here through the `ffmpeg` binary.

mod rows;
mod video;

pub use rows::as_f64;
pub use video::FFMPEG_ENV;

use super::manifest::{Camera, Manifest};
use super::record::Record;
use super::writer::{DatasetWriter, WriteSummary, WriterOptions};
use crate::action::{Action, Interval, DIMS};
use crate::{Error, Result};
use ::parquet::record::Field;
use image::RgbImage;
use indicatif::ProgressBar;
use rows::{as_u64, as_vec, field, parquet_rows, SourceRow};
use serde_json::Value;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use video::{ensure_ffmpeg, VideoFrames, VideoSpan};

#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Numeric feature holding the command (e.g. `action`).
    pub action_key: String,
    /// Index of linear velocity and of angular velocity within that feature.
    pub linear_index: usize,
    pub angular_index: usize,
    /// Camera feature (image or video); default: the first one in `info.json`.
    pub image_key: Option<String>,
    /// Use this instruction for every frame instead of the episode's task.
    pub instruction: Option<String>,
    /// Velocity limits for the manifest; default: the largest |value| seen per dimension.
    pub limits: Option<[Interval; DIMS]>,
    pub writer: WriterOptions,
    pub ffmpeg: PathBuf,
}

impl ImportOptions {
    pub fn new(action_key: impl Into<String>) -> Self {
        ImportOptions {
            action_key: action_key.into(),
            linear_index: 0,
            angular_index: 1,
            image_key: None,
            instruction: None,
            limits: None,
            writer: WriterOptions::default(),
            ffmpeg: std::env::var_os(FFMPEG_ENV)
                .map(PathBuf::from)
                .unwrap_or_else(|| "ffmpeg".into()),
        }
    }
}

/// The non-blank lines of a JSON-lines file as (0-based line index, value).
fn jsonl_rows(path: &Path) -> Result<Vec<(usize, Value)>> {
    let text = crate::fsutil::read_text(path)?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, line)| {
            serde_json::from_str(line)
                .map(|v| (i, v))
                .map_err(|e| Error::dataset(path, format!("line {}: {e}", i + 1)))
        })
        .collect()
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Version {
    V21,
    V30,
}

#[derive(Debug)]
struct Info {
    version: Version,
    fps: f64,
    features: serde_json::Map<String, Value>,
    data_path: String,
    video_path: Option<String>,
    chunks_size: u64,
}

fn read_info(src: &Path) -> Result<Info> {
    let path = src.join("meta/info.json");
    let text = crate::fsutil::read_text(&path)?;
    let v: Value = serde_json::from_str(&text).map_err(|e| Error::dataset(&path, e.to_string()))?;
    let get_str = |k: &str| v.get(k).and_then(Value::as_str);
    let version = match get_str("codebase_version") {
        Some("v2.1") => Version::V21,
        Some("v3.0") => Version::V30,
        other => {
            return Err(Error::dataset(
                &path,
                format!("codebase_version {other:?} is not supported (v2.1 and v3.0 are)"),
            ))
        }
    };
    let missing = |k: &str| Error::dataset(&path, format!("missing or malformed {k:?}"));
    Ok(Info {
        version,
        fps: v
            .get("fps")
            .and_then(Value::as_f64)
            .ok_or_else(|| missing("fps"))?,
        features: v
            .get("features")
            .and_then(Value::as_object)
            .cloned()
            .ok_or_else(|| missing("features"))?,
        data_path: get_str("data_path")
            .ok_or_else(|| missing("data_path"))?
            .to_string(),
        video_path: get_str("video_path").map(str::to_string),
        chunks_size: match v.get("chunks_size") {
            None => 1000,
            Some(c) => c.as_u64().filter(|&c| c > 0).ok_or_else(|| {
                Error::dataset(&path, format!("chunks_size {c} must be a positive integer"))
            })?,
        },
    })
}

const MAX_TEMPLATE_WIDTH: usize = 255;

/// Fills a Python format template such as `chunk-{chunk_index:03d}/{video_key}`.
fn fill_template(src: &Path, template: &str, vars: &[(&str, String)]) -> Result<String> {
    // A template comes from info.json: its errors name that file.
    let bad = |msg: String| Error::dataset(src.join("meta/info.json"), msg);
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| bad(format!("unclosed '{{' in template {template:?}")))?
            + open;
        let spec = &rest[open + 1..close];
        let (name, fmt) = spec.split_once(':').unwrap_or((spec, ""));
        let value = vars
            .iter()
            .find(|(k, _)| *k == name)
            .map(|(_, v)| v)
            .ok_or_else(|| bad(format!("unknown field {name:?} in template {template:?}")))?;
        let width: usize = fmt
            .strip_prefix('0')
            .and_then(|f| f.strip_suffix('d'))
            .and_then(|w| w.parse().ok())
            .unwrap_or(0);
        // No file name is that long; std's formatter panics from 65,536 on.
        if width > MAX_TEMPLATE_WIDTH {
            return Err(bad(format!(
                "field width {width} in template {template:?} is over {MAX_TEMPLATE_WIDTH}"
            )));
        }
        out.push_str(&format!("{value:0>width$}"));
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Where a camera feature's pixels are.
#[derive(Debug, Clone)]
enum Visual {
    Image(String),
    Video(String),
}

fn pick_visual(info: &Info, wanted: Option<&str>, at: &Path) -> Result<(Visual, Camera)> {
    let dtype = |f: &Value| {
        f.get("dtype")
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_string()
    };
    let is_visual = |f: &Value| matches!(dtype(f).as_str(), "image" | "video");
    let visual_keys: Vec<&String> = info
        .features
        .iter()
        .filter(|(_, f)| is_visual(f))
        .map(|(k, _)| k)
        .collect();
    let key = match wanted {
        Some(k) => k.to_string(),
        None => visual_keys
            .first()
            .map(|k| k.to_string())
            .ok_or_else(|| Error::dataset(at, "no image or video feature in meta/info.json"))?,
    };
    let f = info
        .features
        .get(&key)
        .filter(|f| is_visual(f))
        .ok_or_else(|| {
            Error::dataset(
                at,
                format!(
                    "image feature {key:?} does not exist; image/video features: {visual_keys:?}"
                ),
            )
        })?;
    // LeRobot's shape is [height, width, channels] (see its `names`).
    let shape: Vec<u64> = f
        .get("shape")
        .and_then(Value::as_array)
        .map(|a| a.iter().filter_map(Value::as_u64).collect())
        .unwrap_or_default();
    let [height, width, _] = shape[..] else {
        return Err(Error::dataset(
            at,
            format!("feature {key:?}: shape {shape:?} is not [h, w, c]"),
        ));
    };
    let camera = Camera {
        width: width as u32,
        height: height as u32,
    };
    Ok(match dtype(f).as_str() {
        "video" => (Visual::Video(key), camera),
        _ => (Visual::Image(key), camera),
    })
}

fn check_action_key(info: &Info, opts: &ImportOptions, at: &Path) -> Result<()> {
    let numeric = |f: &Value| {
        let d = f.get("dtype").and_then(Value::as_str).unwrap_or("");
        d.starts_with("float") || d.starts_with("int") || d.starts_with("uint")
    };
    let candidates: Vec<&String> = info
        .features
        .iter()
        .filter(|(_, f)| numeric(f))
        .map(|(k, _)| k)
        .collect();
    let f = info
        .features
        .get(&opts.action_key)
        .filter(|f| numeric(f))
        .ok_or_else(|| {
            Error::dataset(
                at,
                format!(
                    "action key {:?} does not exist or is not numeric; numeric features: \
                     {candidates:?}",
                    opts.action_key
                ),
            )
        })?;
    let len = f
        .get("shape")
        .and_then(Value::as_array)
        .and_then(|s| s.first())
        .and_then(Value::as_u64)
        .unwrap_or(1) as usize;
    for (what, i) in [
        ("linear", opts.linear_index),
        ("angular", opts.angular_index),
    ] {
        if i >= len {
            return Err(Error::dataset(
                at,
                format!(
                    "--{what}-index {i} is out of range: {:?} has {len} value(s)",
                    opts.action_key
                ),
            ));
        }
    }
    Ok(())
}

/// The data files in episode order, and per episode its video span (video features only).
fn locate(
    src: &Path,
    info: &Info,
    video_key: Option<&str>,
) -> Result<(Vec<PathBuf>, HashMap<u64, VideoSpan>)> {
    let mut files: Vec<PathBuf> = Vec::new();
    let mut videos = HashMap::new();
    let video_template = || {
        info.video_path.as_deref().ok_or_else(|| {
            Error::dataset(
                src.join("meta/info.json"),
                "video feature but no video_path",
            )
        })
    };
    match info.version {
        Version::V21 => {
            let path = src.join("meta/episodes.jsonl");
            let mut eps = Vec::new();
            for (i, v) in jsonl_rows(&path)? {
                eps.push(
                    v.get("episode_index")
                        .and_then(Value::as_u64)
                        .ok_or_else(|| {
                            Error::dataset(&path, format!("line {}: no episode_index", i + 1))
                        })?,
                );
            }
            eps.sort_unstable();
            for ep in eps {
                let chunk = (ep / info.chunks_size).to_string();
                let vars = |key: &str| {
                    vec![
                        ("episode_chunk", chunk.clone()),
                        ("episode_index", ep.to_string()),
                        ("video_key", key.to_string()),
                    ]
                };
                files.push(src.join(fill_template(src, &info.data_path, &vars(""))?));
                if let Some(key) = video_key {
                    let file = src.join(fill_template(src, video_template()?, &vars(key))?);
                    videos.insert(
                        ep,
                        VideoSpan {
                            file,
                            from_timestamp: 0.0,
                        },
                    );
                }
            }
        }
        Version::V30 => {
            let dir = src.join("meta/episodes");
            let mut metas: Vec<PathBuf> = Vec::new();
            for chunk in read_dir_sorted(&dir)? {
                metas.extend(
                    read_dir_sorted(&chunk)?
                        .into_iter()
                        .filter(|p| p.extension().is_some_and(|e| e == "parquet")),
                );
            }
            if metas.is_empty() {
                return Err(Error::dataset(&dir, "no episode metadata parquet files"));
            }
            let vcols = video_key.map(|k| {
                [
                    format!("videos/{k}/chunk_index"),
                    format!("videos/{k}/file_index"),
                    format!("videos/{k}/from_timestamp"),
                ]
            });
            let mut cols = vec!["episode_index", "data/chunk_index", "data/file_index"];
            if let Some(v) = &vcols {
                cols.extend(v.iter().map(String::as_str));
            }
            let mut by_episode: BTreeMap<u64, (PathBuf, Option<VideoSpan>)> = BTreeMap::new();
            for meta in metas {
                for row in parquet_rows(&meta, &cols)? {
                    let row = row?;
                    let get = |c: &str| {
                        field(&row, c)
                            .and_then(as_u64)
                            .ok_or_else(|| Error::dataset(&meta, format!("{c}: not an index")))
                    };
                    let ep = get("episode_index")?;
                    let vars = [
                        ("chunk_index", get("data/chunk_index")?.to_string()),
                        ("file_index", get("data/file_index")?.to_string()),
                    ];
                    let data = src.join(fill_template(src, &info.data_path, &vars)?);
                    let span = match (&vcols, video_key) {
                        (Some(v), Some(key)) => {
                            let vars = [
                                ("video_key", key.to_string()),
                                ("chunk_index", get(&v[0])?.to_string()),
                                ("file_index", get(&v[1])?.to_string()),
                            ];
                            Some(VideoSpan {
                                file: src.join(fill_template(src, video_template()?, &vars)?),
                                from_timestamp: field(&row, &v[2]).and_then(as_f64).ok_or_else(
                                    || Error::dataset(&meta, format!("{}: not a number", v[2])),
                                )?,
                            })
                        }
                        _ => None,
                    };
                    by_episode.insert(ep, (data, span));
                }
            }
            for (ep, (data, span)) in by_episode {
                if files.last() != Some(&data) {
                    files.push(data);
                }
                if let Some(s) = span {
                    videos.insert(ep, s);
                }
            }
        }
    }
    Ok((files, videos))
}

fn read_dir_sorted(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    v.sort();
    Ok(v)
}

fn read_tasks(src: &Path, version: Version) -> Result<HashMap<u64, String>> {
    let mut tasks = HashMap::new();
    match version {
        Version::V21 => {
            let path = src.join("meta/tasks.jsonl");
            for (i, v) in jsonl_rows(&path)? {
                match (
                    v.get("task_index").and_then(Value::as_u64),
                    v.get("task").and_then(Value::as_str),
                ) {
                    (Some(k), Some(t)) => tasks.insert(k, t.to_string()),
                    _ => {
                        return Err(Error::dataset(
                            &path,
                            format!("line {}: needs task_index and task", i + 1),
                        ))
                    }
                };
            }
        }
        Version::V30 => {
            let path = src.join("meta/tasks.parquet");
            for row in parquet_rows(&path, &["task_index", "task"])? {
                let row = row?;
                match (
                    field(&row, "task_index").and_then(as_u64),
                    field(&row, "task"),
                ) {
                    (Some(k), Some(Field::Str(t))) => tasks.insert(k, t.clone()),
                    _ => {
                        return Err(Error::dataset(
                            &path,
                            "rows need an integer task_index and a string task",
                        ))
                    }
                };
            }
        }
    }
    Ok(tasks)
}

/// Imports `src` (a LeRobot dataset folder) into a new litevla dataset at `out`.
pub fn import_lerobot(
    src: &Path,
    out: &Path,
    opts: &ImportOptions,
    progress: &ProgressBar,
) -> Result<WriteSummary> {
    let info = read_info(src)?;
    let at = src.join("meta/info.json");
    check_action_key(&info, opts, &at)?;
    let (visual, camera) = pick_visual(&info, opts.image_key.as_deref(), &at)?;
    let video_key = match &visual {
        Visual::Video(k) => {
            ensure_ffmpeg(&opts.ffmpeg, k)?;
            Some(k.as_str())
        }
        Visual::Image(_) => None,
    };
    let (files, videos) = locate(src, &info, video_key)?;
    let tasks = match &opts.instruction {
        Some(_) => HashMap::new(),
        None => read_tasks(src, info.version)?,
    };
    let has_done = info.features.contains_key("next.done");
    // The two commands of one row's action vector; a row shorter than info.json declares is an
    // error naming the file, row and episode (check_action_key only saw the declared shape).
    let pick = |v: &[f64], file: &Path, row: usize, episode: Option<u64>| -> Result<[f32; 2]> {
        match (v.get(opts.linear_index), v.get(opts.angular_index)) {
            (Some(&l), Some(&a)) => Ok([l as f32, a as f32]),
            _ => Err(Error::dataset(
                file,
                format!(
                    "row {row}{}: {:?} has {} value(s), but --linear-index {} and \
                     --angular-index {} need {} (info.json declares its shape)",
                    episode.map_or(String::new(), |e| format!(" (episode {e})")),
                    opts.action_key,
                    v.len(),
                    opts.linear_index,
                    opts.angular_index,
                    opts.linear_index.max(opts.angular_index) + 1
                ),
            )),
        }
    };

    // Limits: given, or the largest magnitude per dimension (one pass over the action column).
    let limits = match opts.limits {
        Some(l) => l,
        None => {
            let mut peak = [0f32; DIMS];
            for file in &files {
                let cols = [opts.action_key.as_str(), "episode_index"];
                for (i, row) in parquet_rows(file, &cols)?.enumerate() {
                    let row = row?;
                    let v = field(&row, &opts.action_key)
                        .and_then(as_vec)
                        .ok_or_else(|| {
                            Error::dataset(file, format!("{:?} is not numeric", opts.action_key))
                        })?;
                    let episode = field(&row, "episode_index").and_then(as_u64);
                    for (p, x) in peak.iter_mut().zip(pick(&v, file, i, episode)?) {
                        *p = p.max(x.abs());
                    }
                }
            }
            if let Some(d) = peak.iter().position(|&p| !(p > 0.0 && p.is_finite())) {
                return Err(Error::Invalid(format!(
                    "{} is {} in every frame; give the limits explicitly",
                    Action::NAMES[d],
                    peak[d]
                )));
            }
            std::array::from_fn(|d| Interval::new(-peak[d], peak[d]))
        }
    };

    let mut manifest = Manifest::twist(
        camera,
        limits,
        format!(
            "lerobot {:?} ({}), action {:?}[{}, {}]",
            src.display().to_string(),
            match info.version {
                Version::V21 => "v2.1",
                Version::V30 => "v3.0",
            },
            opts.action_key,
            opts.linear_index,
            opts.angular_index
        ),
    );
    manifest.fps = Some(info.fps as f32);
    let mut writer = DatasetWriter::with_options(out, manifest, opts.writer.clone())?;

    let mut cols = vec![
        "episode_index",
        "frame_index",
        "timestamp",
        "task_index",
        opts.action_key.as_str(),
    ];
    if let Visual::Image(k) = &visual {
        cols.push(k);
    }
    if has_done {
        cols.push("next.done");
    }
    let mut pending: Vec<SourceRow> = Vec::new();
    let emit = |rows: &mut Vec<SourceRow>, writer: &mut DatasetWriter| -> Result<()> {
        if let (Some(first), Some(key)) = (rows.first(), video_key) {
            let span = videos.get(&first.episode).ok_or_else(|| {
                Error::dataset(src, format!("episode {} has no video entry", first.episode))
            })?;
            let mut frames = VideoFrames::open(&opts.ffmpeg, key, span, rows, info.fps, camera)?;
            for r in rows.iter() {
                let img = frames.next_frame(r.episode)?;
                push(writer, r, img, opts, &tasks)?;
                progress.inc(1);
            }
            frames.finish()?;
        }
        rows.clear();
        Ok(())
    };
    for file in &files {
        for (i, row) in parquet_rows(file, &cols)?.enumerate() {
            let row = row?;
            let at_row =
                |what: &str| Error::dataset(file, format!("row {i} without a valid {what}"));
            let values = field(&row, &opts.action_key)
                .and_then(as_vec)
                .ok_or_else(|| at_row(&opts.action_key))?;
            let episode = field(&row, "episode_index")
                .and_then(as_u64)
                .ok_or_else(|| at_row("episode_index"))?;
            let r = SourceRow {
                episode,
                step: field(&row, "frame_index")
                    .and_then(as_u64)
                    .ok_or_else(|| at_row("frame_index"))?,
                timestamp: field(&row, "timestamp")
                    .and_then(as_f64)
                    .ok_or_else(|| at_row("timestamp"))?,
                task: field(&row, "task_index")
                    .and_then(as_u64)
                    .ok_or_else(|| at_row("task_index"))?,
                values: pick(&values, file, i, Some(episode))?,
                done: match field(&row, "next.done") {
                    Some(Field::Bool(b)) => Some(*b),
                    _ => None,
                },
                image: match &visual {
                    Visual::Image(k) => Some(field(&row, k).cloned().ok_or_else(|| at_row(k))?),
                    Visual::Video(_) => None,
                },
            };
            match &visual {
                Visual::Image(key) => {
                    let img = decode_embedded(r.image.as_ref(), src, file, key, r.episode, r.step)?;
                    push(&mut writer, &r, img, opts, &tasks)?;
                    progress.inc(1);
                }
                Visual::Video(_) => {
                    if pending.last().is_some_and(|p| p.episode != r.episode) {
                        emit(&mut pending, &mut writer)?;
                    }
                    pending.push(r);
                }
            }
        }
    }
    emit(&mut pending, &mut writer)?;
    writer.finish()
}

fn push(
    writer: &mut DatasetWriter,
    r: &SourceRow,
    img: RgbImage,
    opts: &ImportOptions,
    tasks: &HashMap<u64, String>,
) -> Result<()> {
    let instruction = match &opts.instruction {
        Some(i) => i.clone(),
        None => tasks
            .get(&r.task)
            .cloned()
            .ok_or_else(|| Error::Invalid(format!("task_index {} has no task text", r.task)))?,
    };
    let record = Record {
        episode: r.episode,
        step: r.step,
        instruction,
        action: Action::from_array(r.values),
        done: r.done,
    };
    writer.push(&record, &img)
}

/// Decodes a `{bytes, path}` image struct (bytes embedded, or a path relative to the dataset).
fn decode_embedded(
    f: Option<&Field>,
    src: &Path,
    file: &Path,
    key: &str,
    episode: u64,
    step: u64,
) -> Result<RgbImage> {
    let what = format!("{key} of episode {episode} frame {step}");
    let Some(Field::Group(g)) = f else {
        return Err(Error::dataset(
            file,
            format!("{what}: not an image struct {{bytes, path}}"),
        ));
    };
    let bytes = match (field(g, "bytes"), field(g, "path")) {
        (Some(Field::Bytes(b)), _) => b.data().to_vec(),
        (_, Some(Field::Str(p))) => {
            let p = src.join(p);
            std::fs::read(&p).map_err(|e| Error::io(&p, e))?
        }
        _ => {
            return Err(Error::dataset(
                file,
                format!("{what}: neither bytes nor path"),
            ))
        }
    };
    let img = image::load_from_memory(&bytes)
        .map_err(|e| Error::dataset(file, format!("{what}: {e}")))?;
    Ok(img.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_like_python() {
        let vars = [
            ("chunk_index", "3".to_string()),
            ("video_key", "cam".to_string()),
        ];
        assert_eq!(
            fill_template(
                Path::new("."),
                "videos/{video_key}/chunk-{chunk_index:03d}.mp4",
                &vars
            )
            .unwrap(),
            "videos/cam/chunk-003.mp4"
        );
        assert!(fill_template(Path::new("."), "{nope:03d}", &vars).is_err());
    }
}
