//! `litevla sim` end to end through the binary.

mod common;

use common::{expect, litevla};

#[test]
fn render_writes_the_same_frame_and_plot_twice() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.png"), dir.path().join("b.png"));
    let svg = dir.path().join("p.svg");
    for out in [&a, &b] {
        expect(
            &[
                "sim",
                "render",
                "--seed",
                "3",
                "--size",
                "64",
                "--step",
                "2",
                "--out",
                out.to_str().unwrap(),
                "--plot",
                svg.to_str().unwrap(),
            ],
            0,
        );
    }
    let img = image::open(&a).unwrap().into_rgb8();
    assert_eq!(img.dimensions(), (64, 64));
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<polyline"));
}

#[test]
fn render_rejects_a_step_past_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let x = dir.path().join("x.png");
    let out = litevla(&[
        "sim",
        "render",
        "--seed",
        "3",
        "--size",
        "16",
        "--step",
        "100000",
        "--out",
        x.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--step 100000"));
    assert!(!dir.path().join("x.png").exists());
}

#[test]
fn expert_reports_its_success_rate() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("s.json");
    let text = expect(
        &[
            "sim",
            "expert",
            "--episodes",
            "6",
            "--latency-ms",
            "150",
            "--json",
            json.to_str().unwrap(),
            "--plot-dir",
            dir.path().join("plots").to_str().unwrap(),
        ],
        0,
    );
    assert!(text.contains("150 ms latency"), "{text}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(s["episodes"], 6);
    assert!(s["success_rate"].as_f64().unwrap() >= 0.8);
    // One trajectory per episode, each as SVG with its PNG twin.
    for ext in ["svg", "png"] {
        let n = std::fs::read_dir(dir.path().join("plots"))
            .unwrap()
            .filter(|e| e.as_ref().unwrap().path().extension().unwrap() == ext)
            .count();
        assert_eq!(n, 6, "{ext} plots");
    }
}

#[test]
fn the_constant_baseline_drives_the_train_splits_median_command() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d");
    let d = data.to_str().unwrap();
    expect(
        &[
            "data",
            "synth",
            "--out",
            d,
            "--episodes",
            "5",
            "--val-fraction",
            "0.2",
        ],
        0,
    );
    let out = dir.path().join("r");
    expect(
        &[
            "sim",
            "--data",
            d,
            "--constant-baseline",
            "--episodes",
            "4",
            "--latency-ms",
            "0",
            "--out",
            out.to_str().unwrap(),
        ],
        0,
    );
    // The reference median, read straight from the files: train episodes are those not in val.
    let splits: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("splits.json")).unwrap()).unwrap();
    let val: Vec<u64> = splits["val"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let mut cols = [Vec::new(), Vec::new()];
    for line in std::fs::read_to_string(data.join("frames.jsonl"))
        .unwrap()
        .lines()
    {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        if !val.contains(&r["episode"].as_u64().unwrap()) {
            for (c, v) in cols.iter_mut().zip(r["action"].as_array().unwrap()) {
                c.push(v.as_f64().unwrap());
            }
        }
    }
    let median = cols.map(|mut c| {
        c.sort_by(f64::total_cmp);
        c[c.len() / 2]
    });
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sim.json")).unwrap()).unwrap();
    let names: Vec<&str> = rows
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["policy"].as_str().unwrap())
        .collect();
    let want = format!("constant ({:.2} m/s, {:.2} rad/s)", median[0], median[1]);
    assert_eq!(names, ["expert", want.as_str()]);
    assert_eq!(rows[1]["summary"]["episodes"], 4);

    // It needs a dataset to take the median of.
    let bad = litevla(&["sim", "--constant-baseline", "--episodes", "1"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--data"));
}
