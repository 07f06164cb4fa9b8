//! Dataset writer and reader: round trip, atomicity, refusals, splits, statistics.

mod common;

use common::*;
use litevla::action::{Action, Interval};
use litevla::data::{
    ActionStats, Dataset, DatasetWriter, ImageFormat, Record, Split, WriterOptions,
};

#[test]
fn round_trip_rows_and_lazy_images() {
    let t = tempfile::tempdir().unwrap();
    let d = write_dataset(&t.path().join("ds"), 3, 4);
    let ds = Dataset::open(&d).unwrap();
    assert_eq!(ds.manifest(), &manifest());
    let rows: Vec<_> = ds.rows(Split::All).unwrap().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 12);
    for (i, row) in rows.iter().enumerate() {
        let (e, s) = (i as u64 / 4, i as u64 % 4);
        assert_eq!(row.line, i + 1);
        assert_eq!(row.record, record(e, s, 4));
        assert_eq!(
            ds.load_image(row).unwrap(),
            frame(e, s),
            "PNG must be lossless"
        );
    }
    let train = ds.rows(Split::Train).unwrap().count();
    let val = ds.rows(Split::Val).unwrap().count();
    assert_eq!(train + val, 12);
    assert!(val > 0 && train > 0);
    for row in ds.rows(Split::Val).unwrap() {
        assert!(ds.splits().val.contains(&row.unwrap().record.episode));
    }
}

#[test]
fn jpeg_frames_decode_close_to_the_source() {
    let t = tempfile::tempdir().unwrap();
    let opts = WriterOptions {
        image_format: ImageFormat::Jpeg { quality: 95 },
        ..Default::default()
    };
    let mut w = DatasetWriter::with_options(t.path().join("ds"), manifest(), opts).unwrap();
    let img = image::RgbImage::from_pixel(W, H, image::Rgb([200, 100, 50]));
    w.push(&record(0, 0, 1), &img).unwrap();
    let d = w.finish().unwrap().dir;
    let ds = Dataset::open(&d).unwrap();
    let row = ds.rows(Split::All).unwrap().next().unwrap().unwrap();
    assert!(row.image.ends_with(".jpg"));
    let back = ds.load_image(&row).unwrap();
    for (a, b) in back.pixels().zip(img.pixels()) {
        for c in 0..3 {
            assert!((a[c] as i32 - b[c] as i32).abs() <= 4, "{a:?} vs {b:?}");
        }
    }
}

#[test]
fn same_seed_same_dataset_bytes_and_split() {
    let t = tempfile::tempdir().unwrap();
    let a = write_dataset(&t.path().join("a"), 6, 2);
    let b = write_dataset(&t.path().join("b"), 6, 2);
    for f in [
        "frames.jsonl",
        "splits.json",
        "dataset.json",
        "images/000003/000001.png",
    ] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn nothing_is_visible_until_finish() {
    let t = tempfile::tempdir().unwrap();
    let dest = t.path().join("ds");
    let mut w = DatasetWriter::create(&dest, manifest()).unwrap();
    w.push(&record(0, 0, 2), &frame(0, 0)).unwrap();
    assert_eq!(w.frames(), 1);
    assert!(!dest.exists());
    drop(w);
    assert!(!dest.exists());
    assert_eq!(
        std::fs::read_dir(t.path()).unwrap().count(),
        0,
        "an abandoned writer leaves no temporary folder"
    );
}

#[test]
fn existing_destination_needs_overwrite() {
    let t = tempfile::tempdir().unwrap();
    let d = write_dataset(&t.path().join("ds"), 1, 2);
    let e = DatasetWriter::create(&d, manifest())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("already exists"), "{e}");
    let opts = WriterOptions {
        overwrite: true,
        ..Default::default()
    };
    let mut w = DatasetWriter::with_options(&d, manifest(), opts).unwrap();
    w.push(&record(4, 0, 1), &frame(4, 0)).unwrap();
    // The old dataset stays readable until the new one is complete.
    assert_eq!(
        Dataset::open(&d).unwrap().rows(Split::All).unwrap().count(),
        2
    );
    w.finish().unwrap();
    let rows: Vec<_> = Dataset::open(&d)
        .unwrap()
        .rows(Split::All)
        .unwrap()
        .collect();
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0].as_ref().unwrap().record.episode, 4);
    assert_eq!(std::fs::read_dir(t.path()).unwrap().count(), 1);
}

#[test]
fn writer_refuses_what_check_would_flag() {
    let t = tempfile::tempdir().unwrap();
    let mut w = DatasetWriter::create(t.path().join("ds"), manifest()).unwrap();
    let mut r = record(0, 0, 3);
    r.action = Action::from_array([f32::NAN, 0.0]);
    assert!(w
        .push(&r, &frame(0, 0))
        .unwrap_err()
        .to_string()
        .contains("not a finite"));
    r.action = Action::from_array([0.9, 0.0]);
    assert!(w
        .push(&r, &frame(0, 0))
        .unwrap_err()
        .to_string()
        .contains("outside the limits"));
    r.action = Action::ZERO;
    r.instruction = " ".into();
    assert!(w
        .push(&r, &frame(0, 0))
        .unwrap_err()
        .to_string()
        .contains("empty instruction"));
    let small = image::RgbImage::new(2, 2);
    let e = w.push(&record(0, 0, 3), &small).unwrap_err().to_string();
    assert!(e.contains("2x2"), "{e}");
    w.push(&record(0, 0, 3), &frame(0, 0)).unwrap();
    let e = w
        .push(&record(0, 2, 3), &frame(0, 2))
        .unwrap_err()
        .to_string();
    assert!(e.contains("step 2 where 1 was due"), "{e}");
    assert!(DatasetWriter::create(t.path().join("empty"), manifest())
        .unwrap()
        .finish()
        .is_err());
}

#[test]
fn reader_stops_at_a_bad_row_naming_its_line() {
    let t = tempfile::tempdir().unwrap();
    let d = write_dataset(&t.path().join("ds"), 1, 3);
    set_line(
        &d,
        2,
        &line(&d, 2).replace("\"action\":[0.1,", "\"action\":[9.0,"),
    );
    let ds = Dataset::open(&d).unwrap();
    let results: Vec<_> = ds.rows(Split::All).unwrap().collect();
    assert!(results[0].is_ok());
    let e = results[1].as_ref().unwrap_err().to_string();
    assert!(
        e.contains("frames.jsonl:2") && e.contains("outside the limits"),
        "{e}"
    );
}

/// Statistics against numpy (tests/fixtures/stats_golden.json, made by make_lerobot.py).
#[test]
fn stats_match_numpy() {
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string("tests/fixtures/stats_golden.json").unwrap())
            .unwrap();
    let t = tempfile::tempdir().unwrap();
    let mut m = manifest();
    m.actions[1].min = -1.5;
    m.actions[1].max = 1.5;
    let opts = WriterOptions {
        val_fraction: 0.0,
        ..Default::default()
    };
    let mut w = DatasetWriter::with_options(t.path().join("ds"), m, opts).unwrap();
    let actions = golden["actions"].as_array().unwrap();
    for (i, a) in actions.iter().enumerate() {
        let r = Record {
            episode: 0,
            step: i as u64,
            instruction: "go".into(),
            action: Action::from_array([
                a[0].as_f64().unwrap() as f32,
                a[1].as_f64().unwrap() as f32,
            ]),
            done: None,
        };
        w.push(&r, &frame(0, 0)).unwrap();
    }
    let d = w.finish().unwrap().dir;
    let ds = Dataset::open(&d).unwrap();
    let s = ActionStats::compute(&ds, Split::Train).unwrap();
    assert_eq!(s.frames, actions.len() as u64);
    for (dim, g) in s.dims.iter().zip(golden["dims"].as_array().unwrap()) {
        for (name, ours) in [
            ("min", dim.min),
            ("max", dim.max),
            ("mean", dim.mean),
            ("std", dim.std),
            ("q01", dim.q01),
            ("q99", dim.q99),
        ] {
            let want = g[name].as_f64().unwrap();
            assert!(
                (ours as f64 - want).abs() < 1e-6,
                "{} {name}: {ours} vs {want}",
                dim.name
            );
        }
        assert_eq!(dim.histogram.iter().sum::<u64>(), actions.len() as u64);
    }
    s.save(&d).unwrap();
    litevla::report::write_action_histograms(&s, &d).unwrap();
    assert_eq!(ActionStats::load_current(&ds).unwrap(), s);
    let svg = std::fs::read_to_string(d.join("stats_angular_z.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("angular_z"));
    assert!(d.join("stats_linear_x.png").is_file());
    let q = s.quantile_ranges();
    assert_eq!(q[0], Interval::new(s.dims[0].q01, s.dims[0].q99));
}
