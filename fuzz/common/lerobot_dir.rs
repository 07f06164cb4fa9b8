//! The `lerobot_import` fuzz input and the LeRobot dataset folder it becomes; shared by the
//! target and the seed test in tests/data_lerobot.rs (both include this file by path).
//!
//! Input: a little-endian u16 length, that many bytes of `meta/info.json`, then the bytes of
//! one data parquet file. The folder holds both layouts the importer reads: the parquet sits
//! where the default `data_path` of v2.1 (episode 0) and of v3.0 (file 0) puts it, and the rest
//! of the metadata comes from the image fixtures (tests/fixtures/make_lerobot.py): v2.1's task
//! list with an episode list of episode 0, v3.0's episode table (episodes 0 and 1, both in data
//! file 0) and task table.

use litevla::data::lerobot::ImportOptions;
use std::path::Path;

const V21_TASKS: &[u8] = include_bytes!("../../tests/fixtures/lerobot/v21_image/meta/tasks.jsonl");
const V30_EPISODES: &[u8] = include_bytes!(
    "../../tests/fixtures/lerobot/v30_image/meta/episodes/chunk-000/file-000.parquet"
);
const V30_TASKS: &[u8] =
    include_bytes!("../../tests/fixtures/lerobot/v30_image/meta/tasks.parquet");

/// Where the parquet goes, relative to the folder: v2.1's episode 0 and v3.0's file 0.
pub const DATA_FILES: [&str; 2] = [
    "data/chunk-000/episode_000000.parquet",
    "data/chunk-000/file-000.parquet",
];

/// `(info.json, parquet)`, or `None` when the length prefix runs past the input.
pub fn split(data: &[u8]) -> Option<(&[u8], &[u8])> {
    let (len, rest) = data.split_first_chunk::<2>()?;
    let n = u16::from_le_bytes(*len) as usize;
    (n <= rest.len()).then(|| rest.split_at(n))
}

/// Writes the dataset folder at `dir` (which need not exist).
pub fn lay_out(dir: &Path, info: &[u8], parquet: &[u8]) -> std::io::Result<()> {
    let write = |rel: &str, bytes: &[u8]| {
        let path = dir.join(rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(path, bytes)
    };
    write("meta/info.json", info)?;
    write("meta/episodes.jsonl", b"{\"episode_index\": 0}\n")?;
    write("meta/tasks.jsonl", V21_TASKS)?;
    write("meta/episodes/chunk-000/file-000.parquet", V30_EPISODES)?;
    write("meta/tasks.parquet", V30_TASKS)?;
    DATA_FILES.iter().try_for_each(|f| write(f, parquet))
}

/// The fixtures' command (`action` = vx, vy, wz: linear 0, angular 2), limits from the data,
/// and an ffmpeg that does not exist, so that a video feature is refused without a process.
pub fn options(dir: &Path) -> ImportOptions {
    let mut o = ImportOptions::new("action");
    o.angular_index = 2;
    o.ffmpeg = dir.join("no-ffmpeg");
    o
}
