//! `litevla run` against an independent ROS 2 stack: an Eclipse Cyclone DDS peer (PyPI
//! `cyclonedds`, the engine under rmw_cyclonedds_cpp) publishes camera frames and records
//! `rt/cmd_vel`. Checks the heartbeat rate, that commands are the policy's decisions for the
//! frame being shown, zero before the first frame, zero on stale frames, and zeros after
//! SIGTERM. Traffic stays on 127.0.0.1, on a domain id of its own.
//!
//! Needs the venv that `.ci/run` makes (cyclonedds, rosbags); `LITEVLA_ROS_PYTHON` points
//! elsewhere, `LITEVLA_SKIP_ROS_INTEROP=1` skips. Without it the tests skip, except under
//! `CI=true`, where they fail.

mod common;

use candle_core::Device;
use image::{Rgb, RgbImage};
use litevla::action::{Action, ActionContract, CodecRequest, Interval};
use litevla::model::policy::CandlePolicy;
use litevla::model::scaffold::{write_scaffold, Preset, WeightDtype};
use litevla::model::LoadedModel;
use litevla::policy::Policy;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const W: u32 = 64;
const H: u32 = 48;
const INSTRUCTION: &str = "drive to the red cube";

fn python() -> Option<PathBuf> {
    if std::env::var("LITEVLA_SKIP_ROS_INTEROP").as_deref() == Ok("1") {
        eprintln!("skipped: LITEVLA_SKIP_ROS_INTEROP=1");
        return None;
    }
    let p = std::env::var("LITEVLA_ROS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|_| {
            PathBuf::from(std::env::var("HOME").unwrap()).join(".cache/litevla-ros-py/bin/python")
        });
    let how = "run .ci/run, or `python3 -m venv ~/.cache/litevla-ros-py && \
               ~/.cache/litevla-ros-py/bin/pip install -r tests/fixtures/ros/requirements.txt`";
    if !p.exists() {
        // Outside CI a missing peer skips (one line saying how to enable it); under CI it fails.
        assert!(
            !common::ci(),
            "{}: no interop venv under CI=true; {how}",
            p.display()
        );
        eprintln!(
            "skipped: no ROS 2 interop venv at {} (to enable: {how}; LITEVLA_ROS_PYTHON points \
             elsewhere)",
            p.display()
        );
        return None;
    }
    Some(p)
}

/// Everything bound to 127.0.0.1, unicast discovery to the local participants.
const CYCLONE_LOCALHOST: &str = "<CycloneDDS><Domain id=\"any\"><General><Interfaces>\
<NetworkInterface address=\"127.0.0.1\"/></Interfaces></General><Discovery>\
<ParticipantIndex>auto</ParticipantIndex><Peers><Peer address=\"127.0.0.1\"/></Peers>\
</Discovery></Domain></CycloneDDS>";

fn frames() -> Vec<RgbImage> {
    vec![
        RgbImage::from_fn(W, H, |x, _| {
            if x < W / 2 {
                Rgb([230, 20, 20])
            } else {
                Rgb([250; 3])
            }
        }),
        RgbImage::from_fn(W, H, |x, y| {
            if (x / 8 + y / 8) % 2 == 0 {
                Rgb([10, 30, 200])
            } else {
                Rgb([0, 0, 0])
            }
        }),
        RgbImage::from_pixel(W, H, Rgb([20, 180, 40])),
        RgbImage::from_fn(W, H, |x, y| Rgb([(x * 4) as u8, (y * 5) as u8, 128])),
    ]
}

/// A tiny random-init checkpoint with an action contract, and two frames the policy answers
/// differently, with those answers.
fn setup(dir: &Path) -> (PathBuf, [(RgbImage, Action); 2]) {
    let model = dir.join("model");
    write_scaffold(
        Preset::Tiny,
        &model,
        7,
        WeightDtype::F32,
        &indicatif::ProgressBar::hidden(),
        false,
    )
    .unwrap();
    let lm = LoadedModel::load(model.to_str().unwrap(), &Device::Cpu).unwrap();
    let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.5, 1.5)];
    let contract = ActionContract::build(
        lm.processor.tokenizer(),
        &CodecRequest::default(),
        limits,
        Some(limits),
    )
    .unwrap();
    contract.save(&model.join("action_contract.json")).unwrap();
    let mut policy = CandlePolicy::new(lm, &contract).unwrap();
    let answers: Vec<(RgbImage, Action)> = frames()
        .into_iter()
        .map(|f| {
            let d = policy.act(&f, INSTRUCTION).unwrap();
            assert_eq!(d.refused, None);
            (f, d.action)
        })
        .collect();
    let a = answers[0].clone();
    let b = answers
        .iter()
        .find(|(_, act)| *act != a.1)
        .expect("the random policy answers every test frame the same; pick other frames")
        .clone();
    (model, [a, b])
}

/// The node process; killed if the test fails before it stops it. Its stderr is drained on a
/// thread: a full pipe would stall the node.
struct NodeProc {
    child: std::process::Child,
    stderr: Option<std::thread::JoinHandle<String>>,
}

impl NodeProc {
    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn sigterm(&self) {
        self.signal("TERM");
    }

    fn signal(&self, name: &str) {
        let pid = self.pid().to_string();
        let st = Command::new("kill")
            .args([&format!("-{name}"), &pid])
            .status()
            .unwrap();
        assert!(st.success(), "kill -{name} {pid}");
    }

    /// Exit status and everything the node wrote to stderr.
    fn wait(mut self) -> (std::process::ExitStatus, String) {
        let status = self.child.wait().unwrap();
        (status, self.stderr.take().unwrap().join().unwrap())
    }
}

impl Drop for NodeProc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `litevla run` on `domain`, loopback only, with the policy's values passed through
/// untouched (limits are unit-tested), and a status line every second.
fn node(model: &Path, domain: &str, stats: &Path, extra: &[&str]) -> NodeProc {
    let mut child = common::bin()
        .args([
            "run",
            "--model",
            model.to_str().unwrap(),
            "--instruction",
            INSTRUCTION,
        ])
        .args(["--localhost-only", "--status-interval-s", "1"])
        .args(["--max-linear-speed", "10", "--max-angular-speed", "10"])
        .args(["--max-linear-accel", "0", "--max-angular-accel", "0"])
        .arg("--stats")
        .arg(stats)
        .args(extra)
        .env("ROS_DOMAIN_ID", domain)
        // ggml's OpenMP threads spin at every barrier; on a loaded box that stalls the
        // llama.cpp engine several-fold (docs/runtime.md).
        .env("OMP_WAIT_POLICY", "PASSIVE")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut pipe = child.stderr.take().unwrap();
    let stderr = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut pipe, &mut s).unwrap();
        s
    });
    NodeProc {
        child,
        stderr: Some(stderr),
    }
}

fn peer(py: &Path, domain: &str, log: &Path) -> Command {
    let mut c = Command::new(py);
    c.arg(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/ros/peer.py"
    ))
    .arg("--out")
    .arg(log)
    .env("ROS_DOMAIN_ID", domain)
    .env("CYCLONEDDS_URI", CYCLONE_LOCALHOST);
    c
}

fn domain(test: u32) -> String {
    // Own domain per process and per test: parallel CI runs on one machine, and the tests of
    // one process running in parallel, must not hear each other.
    (std::process::id() % 100 * 2 + 20 + test).to_string()
}

#[derive(Debug)]
struct Cmd {
    t: f64,
    lx: f64,
    az: f64,
    other: f64,
    /// TwistStamped only: header stamp (s) and frame_id.
    stamp: Option<(f64, String)>,
}

/// The peer's log: commands, and events (phase starts by name, matched, kill, end) with times.
fn read_log(log: &Path) -> (Vec<Cmd>, Vec<(String, f64)>) {
    let mut cmds = vec![];
    let mut events: Vec<(String, f64)> = vec![];
    for line in std::fs::read_to_string(log).unwrap().lines() {
        let j: serde_json::Value = serde_json::from_str(line).unwrap();
        let t = j["t"].as_f64().unwrap();
        match j.get("event").and_then(|e| e.as_str()) {
            Some("phase") => events.push((j["name"].as_str().unwrap().into(), t)),
            Some(e) => events.push((e.into(), t)),
            None => cmds.push(Cmd {
                t,
                lx: j["lx"].as_f64().unwrap(),
                az: j["az"].as_f64().unwrap(),
                other: ["ly", "lz", "ax", "ay"]
                    .iter()
                    .map(|k| j[k].as_f64().unwrap().abs())
                    .sum(),
                stamp: j["stamp"]
                    .as_f64()
                    .map(|s| (s, j["frame_id"].as_str().unwrap().to_string())),
            }),
        }
    }
    (cmds, events)
}

/// Time of the `nth` event called `name`.
fn at(events: &[(String, f64)], name: &str, nth: usize) -> f64 {
    events
        .iter()
        .filter(|(n, _)| n == name)
        .nth(nth)
        .unwrap_or_else(|| panic!("no {name} #{nth} in the peer log"))
        .1
}

/// The node stopped on a signal sent after `kill`: the last command the peer got is zero, and
/// the node's stats (returned) count its 5 shutdown zeros.
fn zeros_after_the_signal(cmds: &[Cmd], kill: f64, stats: &Path) -> serde_json::Value {
    let last = cmds.last().unwrap();
    assert!(
        last.t > kill && last.lx == 0.0 && last.az == 0.0,
        "{last:?}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(stats).unwrap()).unwrap();
    assert_eq!(report["ticks_by_state"]["Shutdown"], 5);
    report
}

/// Waits until the peer creates `marker` (its last phase is under way).
fn wait_for(marker: &Path, peer: &mut std::process::Child) {
    let t0 = Instant::now();
    while !marker.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "peer never reached the last phase"
        );
        if let Some(st) = peer.try_wait().unwrap() {
            panic!("peer exited early: {st:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn cyclone_peer_sees_heartbeat_policy_commands_and_safety_zeros() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (model, [(fa, act_a), (fb, act_b)]) = setup(tmp.path());
    for (name, f) in [("a", &fa), ("b", &fb)] {
        std::fs::write(tmp.path().join(format!("{name}.rgb")), f.as_raw()).unwrap();
    }
    let domain = domain(0);
    let stats = tmp.path().join("stats.json");
    let log = tmp.path().join("peer.jsonl");
    let marker = tmp.path().join("kill");

    let node = node(&model, &domain, &stats, &[]);
    let mut peer = peer(&py, &domain, &log)
        .arg(format!("--frame=a={}", tmp.path().join("a.rgb").display()))
        .arg(format!("--frame=b={}", tmp.path().join("b.rgb").display()))
        .args(["--width", &W.to_string(), "--height", &H.to_string()])
        .args([
            "--phases",
            "a:3,b:3,none:2,a:3",
            "--rate",
            "30",
            "--tail",
            "1",
        ])
        .arg("--kill-marker")
        .arg(&marker)
        .args(["--kill-after", "2"])
        .spawn()
        .unwrap();

    wait_for(&marker, &mut peer);
    node.sigterm();
    let (status, stderr) = node.wait();
    assert!(status.success(), "node exit {status:?}\n{stderr}");
    let peer_status = peer.wait().unwrap();
    assert!(peer_status.success(), "peer: {peer_status:?}");
    assert!(
        stderr.contains("status: inference"),
        "periodic status line\n{stderr}"
    );

    let (cmds, events) = read_log(&log);
    let at = |name: &str, nth: usize| at(&events, name, nth);
    let (a1, b1, none1, a2, kill) = (
        at("a", 0),
        at("b", 0),
        at("none", 0),
        at("a", 1),
        at("kill", 0),
    );
    let within = |from: f64, to: f64| cmds.iter().filter(move |c| c.t >= from && c.t < to);
    assert!(cmds.iter().all(|c| c.other == 0.0), "planar commands only");

    // Heartbeat: ~100 Hz while the policy runs (a loaded 2-core box costs some ticks).
    let n = within(a1, none1).count() as f64;
    let rate = n / (none1 - a1);
    assert!((80.0..=110.0).contains(&rate), "heartbeat {rate:.1} Hz");

    // Nothing but zeros before the first frame.
    let before: Vec<_> = within(0.0, a1).collect();
    assert!(!before.is_empty(), "the heartbeat runs before any frame");
    assert!(
        before.iter().all(|c| c.lx == 0.0 && c.az == 0.0),
        "{before:?}"
    );

    // Once the latency has passed, the commands are the policy's answer for the frame shown.
    let settle = 1.2;
    let expect = |from: f64, to: f64, want: Action, what: &str| {
        let got: Vec<_> = within(from + settle, to).collect();
        assert!(got.len() > 50, "{what}: {} commands", got.len());
        for c in got {
            assert_eq!(
                (c.lx as f32, c.az as f32),
                (want.linear_x, want.angular_z),
                "{what} at t={:.2}",
                c.t
            );
        }
    };
    expect(a1, b1, act_a, "frame a");
    expect(b1, none1, act_b, "frame b");
    expect(a2, kill, act_a, "frame a again");

    // The peer stops sending: zero once the newest frame is older than 0.5 s.
    let stale: Vec<_> = within(none1 + 0.5 + 0.2, a2).collect();
    assert!(stale.len() > 50, "the heartbeat continues while stale");
    assert!(
        stale.iter().all(|c| c.lx == 0.0 && c.az == 0.0),
        "zero on stale"
    );

    // SIGTERM while frames still arrive: the last commands are zeros.
    let report = zeros_after_the_signal(&cmds, kill, &stats);
    assert!(report["inferences"].as_u64().unwrap() > 10, "{report}");
    eprintln!(
        "heartbeat {rate:.1} Hz at the peer; node: interval p50 {} ms p99 {} ms, inference {} Hz",
        report["heartbeat_interval_p50_ms"],
        report["heartbeat_interval_p99_ms"],
        report["inference_hz"]
    );
}

/// The deploy path: the exported F32 GGUF pair (llama.cpp engine, the contract from the GGUF's
/// metadata) publishing `TwistStamped`, stopped with SIGINT. The commands are the engine's
/// answers for the frame shown, stamped with the wall clock and the default frame id, and the
/// last ones are zeros.
#[test]
fn cyclone_peer_gets_stamped_commands_from_the_exported_gguf_and_zeros_on_sigint() {
    let Some(py) = python() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (model, [(fa, _), (fb, _)]) = setup(tmp.path());
    let export = litevla::export::export(
        &litevla::export::ExportOptions {
            model: model.clone(),
            out_dir: tmp.path().join("export"),
            name: Some("robot".into()),
            quant: litevla::export::Quant::F32,
            mmproj_quant: None,
            overrides: vec![],
            contract: None,
            threads: 2,
            imatrix: None,
        },
        &indicatif::ProgressBar::hidden(),
    )
    .unwrap();
    // The answers of the engine the node runs, with the node's default engine options.
    let mut llama = litevla::runtime::open_policy(&litevla::runtime::PolicySpec {
        model: export.text.display().to_string(),
        ..Default::default()
    })
    .unwrap();
    let [act_a, act_b] = [&fa, &fb].map(|f| llama.act(f, INSTRUCTION).unwrap().action);
    drop(llama);
    for (name, f) in [("a", &fa), ("b", &fb)] {
        std::fs::write(tmp.path().join(format!("{name}.rgb")), f.as_raw()).unwrap();
    }
    let domain = domain(1);
    let stats = tmp.path().join("stats.json");
    let log = tmp.path().join("peer.jsonl");
    let marker = tmp.path().join("kill");
    // A first llama.cpp answer can take over a second on a loaded machine: no inference
    // timeout zeros in between (that safety path is the candle test's and the node's units').
    let node = node(
        &export.text,
        &domain,
        &stats,
        &["--stamped", "--inference-timeout-s", "10"],
    );
    let mut peer = peer(&py, &domain, &log)
        .arg("--stamped")
        .arg(format!("--frame=a={}", tmp.path().join("a.rgb").display()))
        .arg(format!("--frame=b={}", tmp.path().join("b.rgb").display()))
        .args(["--width", &W.to_string(), "--height", &H.to_string()])
        .args(["--phases", "a:4,b:4", "--rate", "30", "--tail", "1"])
        .arg("--kill-marker")
        .arg(&marker)
        .args(["--kill-after", "3.5"])
        .spawn()
        .unwrap();
    wait_for(&marker, &mut peer);
    let wall = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    node.signal("INT");
    let (status, stderr) = node.wait();
    assert!(status.success(), "node exit {status:?}\n{stderr}");
    assert!(peer.wait().unwrap().success());

    let (cmds, events) = read_log(&log);
    let (a1, b1, kill) = (
        at(&events, "a", 0),
        at(&events, "b", 0),
        at(&events, "kill", 0),
    );
    assert!(cmds.len() > 300, "{} commands", cmds.len());
    let mut last_stamp = 0.0;
    for c in &cmds {
        let (stamp, frame_id) = c.stamp.as_ref().expect("TwistStamped on the wire");
        assert_eq!(frame_id, "base_link");
        assert!(
            *stamp >= last_stamp && (stamp - wall).abs() < 30.0,
            "stamp {stamp}"
        );
        last_stamp = *stamp;
    }
    // Once the engine has answered the frame shown (the first load on a busy machine can take
    // seconds), every command until the next phase is that answer.
    for (from, to, want, what) in [(a1, b1, act_a, "frame a"), (b1, kill, act_b, "frame b")] {
        let window: Vec<_> = cmds.iter().filter(|c| c.t >= from && c.t < to).collect();
        let is_want = |c: &&Cmd| (c.lx as f32, c.az as f32) == (want.linear_x, want.angular_z);
        let first = window
            .iter()
            .position(is_want)
            .unwrap_or_else(|| panic!("{what}: the answer never arrived"));
        let got = &window[first..];
        assert!(
            got.len() > 50,
            "{what}: {} commands after the answer",
            got.len()
        );
        assert!(got.iter().all(is_want), "{what}: {got:?}");
    }
    zeros_after_the_signal(&cmds, kill, &stats);
}

/// Measurement, not a check: a 640x480 rgb8 camera at LITEVLA_FLOOD_HZ (default 60) for
/// LITEVLA_FLOOD_S seconds (default 60). Prints the arrival rate (frames the node received over
/// frames the peer wrote), the node's RSS each second, its heartbeat jitter, the peer-side
/// intervals and the kernel's UDP receive-buffer drops during the run (host-wide counter).
/// Run: `cargo test --release --test ros_interop -- --ignored --nocapture flood`.
#[test]
#[ignore]
fn flood() {
    let Some(py) = python() else { return };
    let secs: f64 = std::env::var("LITEVLA_FLOOD_S").map_or(60.0, |s| s.parse().unwrap());
    let hz = std::env::var("LITEVLA_FLOOD_HZ").unwrap_or_else(|_| "60".into());
    let drops0 = udp_rcvbuf_errors();
    let tmp = tempfile::tempdir().unwrap();
    let (model, _) = setup(tmp.path());
    let (domain, stats, log) = (
        domain(0),
        tmp.path().join("stats.json"),
        tmp.path().join("peer.jsonl"),
    );
    let node = node(&model, &domain, &stats, &[]);
    let mut peer = peer(&py, &domain, &log)
        .args([
            "--frame=a=random",
            "--width",
            "640",
            "--height",
            "480",
            "--rate",
            &hz,
        ])
        .arg(format!("--phases=a:{secs}"))
        .spawn()
        .unwrap();
    let status = format!("/proc/{}/status", node.pid());
    let mut rss = vec![];
    while peer.try_wait().unwrap().is_none() {
        let s = std::fs::read_to_string(&status).unwrap_or_default();
        if let Some(kib) = s.lines().find_map(|l| l.strip_prefix("VmRSS:")) {
            rss.push(
                kib.trim()
                    .trim_end_matches("kB")
                    .trim()
                    .parse::<u64>()
                    .unwrap(),
            );
        }
        std::thread::sleep(Duration::from_secs(1));
    }
    node.sigterm();
    let (st, stderr) = node.wait();
    assert!(st.success(), "{stderr}");
    let mut status_lines = stderr.lines().filter(|l| l.starts_with("status:"));
    println!(
        "last status line: {}",
        status_lines.next_back().unwrap_or("")
    );
    let drops = udp_rcvbuf_errors().zip(drops0).map(|(b, a)| b - a);
    let (mut t, mut written) = (vec![], 0);
    for line in std::fs::read_to_string(&log).unwrap().lines() {
        let j: serde_json::Value = serde_json::from_str(line).unwrap();
        match j.get("event").and_then(|e| e.as_str()) {
            None => t.push(j["t"].as_f64().unwrap()),
            Some("end") => {
                written = j["written"].as_u64().unwrap();
                println!("peer: {j}");
            }
            Some(_) => {}
        }
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let received = report["frames_received"].as_u64().unwrap();
    println!(
        "arrival at {hz} Hz: {received} of {written} frames ({:.1} %), {:.1} Hz over {secs} s; \
         UDP receive-buffer drops on the host: {drops:?}",
        100.0 * received as f64 / written.max(1) as f64,
        received as f64 / secs
    );
    let mut iv: Vec<f64> = t.windows(2).map(|w| (w[1] - w[0]) * 1e3).collect();
    iv.sort_by(f64::total_cmp);
    let pct = |q: f64| iv[((q * iv.len() as f64).ceil() as usize).clamp(1, iv.len()) - 1];
    println!("node RSS KiB per second: {rss:?}");
    println!(
        "peer-side cmd_vel intervals: p50 {:.2} ms p99 {:.2} ms over {} msgs",
        pct(0.5),
        pct(0.99),
        t.len()
    );
    println!("node report: {report}");
}

/// `RcvbufErrors` of /proc/net/snmp's `Udp:` rows: datagrams the kernel dropped because a
/// socket's receive buffer was full.
fn udp_rcvbuf_errors() -> Option<u64> {
    let snmp = std::fs::read_to_string("/proc/net/snmp").ok()?;
    let mut rows = snmp.lines().filter(|l| l.starts_with("Udp:"));
    let (names, values) = (rows.next()?, rows.next()?);
    let i = names.split_whitespace().position(|n| n == "RcvbufErrors")?;
    values.split_whitespace().nth(i)?.parse().ok()
}
