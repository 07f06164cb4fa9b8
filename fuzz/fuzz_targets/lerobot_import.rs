//! Arbitrary bytes as a LeRobot dataset's `meta/info.json` and data parquet file (split as
//! `fuzz/common/lerobot_dir.rs` says), imported with `data::lerobot::import_lerobot`. An import
//! that succeeds reads back through `data::Dataset`, one row per source row in order, each with
//! the source row's episode and frame index and its action values at the linear and angular
//! indices (so the row's action vector covers them), and each frame loads at the camera size.
#![no_main]

#[path = "../common/guarded.rs"]
mod guarded;

#[path = "../common/lerobot_dir.rs"]
mod lerobot_dir;

use indicatif::ProgressBar;
use libfuzzer_sys::fuzz_target;
use litevla::data::lerobot::{as_f64, import_lerobot, ImportOptions};
use litevla::data::{Dataset, Row, Split};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::reader::RowIter;
use parquet::record::Field;
use parquet::schema::types::Type;
use std::path::{Component, Path, PathBuf};
use std::sync::LazyLock;

/// One folder per fuzzing process, emptied for each input.
static WORK: LazyLock<PathBuf> = LazyLock::new(|| {
    std::env::temp_dir().join(format!("litevla-fuzz-lerobot-{}", std::process::id()))
});

/// Whether `data_path` and `video_path` stay inside the dataset folder. The importer follows
/// them anywhere (issue noted in docs/fuzzing.md); an input naming a FIFO or a device outside
/// would hang or fill memory, not find a bug.
fn confined(info: &[u8]) -> bool {
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(info) else {
        return true;
    };
    ["data_path", "video_path"].iter().all(|k| {
        v.get(k).and_then(|p| p.as_str()).is_none_or(|p| {
            Path::new(p)
                .components()
                .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
        })
    })
}

/// (episode, frame index, action values) of each row of the data file, read on its own.
fn source_rows(path: &Path, opts: &ImportOptions) -> Vec<(f64, f64, Vec<f64>)> {
    let cols = [opts.action_key.as_str(), "episode_index", "frame_index"];
    let file = std::fs::File::open(path).expect("the data file is there");
    let reader = SerializedFileReader::new(file).expect("the importer read this file");
    let schema = reader.metadata().file_metadata().schema();
    let fields: Vec<_> = schema
        .get_fields()
        .iter()
        .filter(|f| cols.contains(&f.name()))
        .cloned()
        .collect();
    let proj = Type::group_type_builder(schema.name())
        .with_fields(fields)
        .build()
        .expect("projection");
    let rows = RowIter::from_file_into(Box::new(reader))
        .project(Some(proj))
        .expect("the importer projected these columns");
    rows.map(|row| {
        let row = row.expect("the importer read this row");
        let get = |name: &str| {
            row.get_column_iter()
                .find(|(n, _)| n.as_str() == name)
                .map(|(_, f)| f)
                .unwrap_or_else(|| panic!("column {name} is in the row"))
        };
        let action = match get(&opts.action_key) {
            Field::ListInternal(l) => l.elements().iter().map(as_f64).collect(),
            scalar => as_f64(scalar).map(|x| vec![x]),
        };
        let n = |c: &str| as_f64(get(c)).unwrap_or_else(|| panic!("{c} is a number"));
        let action = action.expect("the action is numeric");
        (n("episode_index"), n("frame_index"), action)
    })
    .collect()
}

fuzz_target!(init: guarded::abort_unless_guarded(), |data: &[u8]| {
    let Some((info, parquet)) = lerobot_dir::split(data) else {
        return;
    };
    if !confined(info) {
        return;
    }
    let work = &*WORK;
    let _ = std::fs::remove_dir_all(work);
    let src = work.join("src");
    lerobot_dir::lay_out(&src, info, parquet).expect("the temp folder is writable");
    let opts = lerobot_dir::options(&src);
    let Ok(summary) = import_lerobot(&src, &work.join("out"), &opts, &ProgressBar::hidden()) else {
        return;
    };
    let ds = Dataset::open(&summary.dir).expect("the imported dataset opens");
    let rows: Vec<Row> = ds
        .rows(Split::All)
        .expect("frames.jsonl opens")
        .collect::<litevla::Result<_>>()
        .unwrap_or_else(|e| panic!("the importer wrote a row the reader refuses: {e}"));
    assert_eq!(rows.len() as u64, summary.frames);
    // Every path the importer may have taken reads the same bytes (both DATA_FILES).
    let source = source_rows(&src.join(lerobot_dir::DATA_FILES[0]), &opts);
    assert_eq!(rows.len(), source.len(), "one imported row per source row");
    for (row, (episode, step, action)) in rows.iter().zip(&source) {
        let r = &row.record;
        assert_eq!((r.episode as f64, r.step as f64), (*episode, *step));
        let want =
            [opts.linear_index, opts.angular_index].map(|i| action.get(i).map(|x| *x as f32));
        assert_eq!(
            r.action.to_array().map(Some),
            want,
            "line {}: source action {action:?}",
            row.line
        );
        ds.load_image(row)
            .unwrap_or_else(|e| panic!("an imported frame does not load: {e}"));
    }
});
