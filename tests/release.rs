//! The release record binds the gate's verdict to the bytes: `validate` writes release.json;
//! `verify`, `bench` and `run` refuse a bit-flipped export, a record for other files, a FAIL
//! record and a bad signature, each naming the file; a killed `export` or `merge` never leaves
//! a partial file under a final name, and a rerun succeeds.

mod common;

use candle_core::quantized::gguf_file::Content;
use common::{expect, kill_when, litevla};
use indicatif::ProgressBar;
use litevla::action::contract::{ActionContract, CONTRACT_FILE};
use litevla::action::{CodecRequest, Interval};
use litevla::artifact::{manifest_path, Manifest, PairCheck};
use litevla::model::scaffold::{write_scaffold, Preset, WeightDtype};
use litevla::model::LoadedModel;
use std::ffi::OsStr;
use std::fmt::Debug;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Asserts `args` fails with a message naming `file`: `verify` judges the record (exit 1, a
/// FAIL), `bench` and `run` refuse to run (exit 2, could not run).
fn refused<S: AsRef<OsStr> + Debug>(args: &[S], file: &Path) -> String {
    let o = litevla(args);
    let text = String::from_utf8_lossy(&o.stderr).into_owned();
    let want = if args[0].as_ref() == "verify" { 1 } else { 2 };
    assert_eq!(
        o.status.code(),
        Some(want),
        "litevla {args:?} should refuse with exit {want}:\n{text}"
    );
    assert!(
        text.contains(p(file)),
        "litevla {args:?}: the message names {}:\n{text}",
        file.display()
    );
    text
}

/// `litevla bench` of `model` for one frame, then `extra`.
fn bench(model: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = vec!["bench", "--model", p(model), "--runs", "1", "--warmup", "0"];
    a.extend(["--threads", "2"]);
    a.extend(extra);
    a.into_iter().map(String::from).collect()
}

/// `litevla run` of `model` for a second, then `extra` (every use here is refused at load).
fn node(model: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = vec!["run", "--model", p(model), "--instruction", "go"];
    a.extend(["--duration", "1", "--localhost-only"]);
    a.extend(extra);
    a.into_iter().map(String::from).collect()
}

/// Loose enough that any export of the reference passes; strict enough that any difference fails.
const LOOSE: &str = "max_disagreement = 1.0\nmax_extra_refusals = 1.0\n[max_abs_error]\nlinear_x = 10.0\nangular_z = 10.0\n";
const STRICT: &str = "max_disagreement = 0.0\nmax_extra_refusals = 0.0\n[max_abs_error]\nlinear_x = 0.0\nangular_z = 0.0\n";

struct Fixture {
    dir: tempfile::TempDir,
}

impl Fixture {
    fn path(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }
}

/// Two tiny scaffolds (seeds 0 and 1) with one action contract, each exported as Q4_K_M; a
/// dataset; the thresholds files; a PASS validation of seed 0's export (`pass/`) and a FAIL
/// one of seed 1's export under the strict thresholds (`fail/`).
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let f = Fixture { dir };
        let hidden = ProgressBar::hidden();
        let mut contract: Option<ActionContract> = None;
        for seed in [0u64, 1] {
            let ck = f.path(&format!("ckpt{seed}"));
            write_scaffold(Preset::Tiny, &ck, seed, WeightDtype::F32, &hidden, false).unwrap();
            let c = contract.get_or_insert_with(|| {
                let lm = LoadedModel::load(p(&ck), &candle_core::Device::Cpu).unwrap();
                let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.0, 1.0)];
                let req = CodecRequest::default();
                ActionContract::build(lm.processor.tokenizer(), &req, limits, Some(limits)).unwrap()
            });
            c.save(&ck.join(CONTRACT_FILE)).unwrap();
            let out = f.path(&format!("export{seed}"));
            let name = "tb".to_string();
            expect(
                &[
                    "export",
                    "--model",
                    p(&ck),
                    "--out",
                    p(&out),
                    "--name",
                    &name,
                    "--quant",
                    "q4_k_m",
                    "--threads",
                    "2",
                ],
                0,
            );
        }
        common::write_dataset(&f.path("data"), 4, 2);
        std::fs::write(f.path("loose.toml"), LOOSE).unwrap();
        std::fs::write(f.path("strict.toml"), STRICT).unwrap();
        validate(&f, "export0", "loose.toml", "pass", &[], 0);
        validate(&f, "export1", "strict.toml", "fail", &[], 1);
        f
    })
}

/// `litevla validate` of `export/tb-q4_k_m.gguf` against `ckpt0` into `out`.
fn validate(f: &Fixture, export: &str, thresholds: &str, out: &str, extra: &[&str], code: i32) {
    let (cand, data) = (f.path(&format!("{export}/tb-q4_k_m.gguf")), f.path("data"));
    let (t, o, r) = (f.path(thresholds), f.path(out), f.path("ckpt0"));
    let mut args = vec![
        "validate",
        "--reference",
        p(&r),
        "--candidate",
        p(&cand),
        "--data",
        p(&data),
        "--thresholds",
        p(&t),
        "--out",
        p(&o),
        "--threads",
        "2",
    ];
    args.extend(extra);
    expect(&args, code);
}

/// A copy of an export folder's pair and manifest.
fn copy_export(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

/// Inverts 64 bytes in the middle of the largest tensor's data: the header still parses.
fn flip_tensor_bytes(gguf: &Path) {
    let mut file = std::fs::File::open(gguf).unwrap();
    let c = Content::read(&mut file).unwrap();
    let info = c
        .tensor_infos
        .values()
        .max_by_key(|i| i.shape.elem_count())
        .unwrap();
    let at = (c.tensor_data_offset + info.offset) as usize + 4096;
    let mut bytes = std::fs::read(gguf).unwrap();
    for b in &mut bytes[at..at + 64] {
        *b = !*b;
    }
    std::fs::write(gguf, bytes).unwrap();
}

fn record(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("release.json")).unwrap()).unwrap()
}

#[test]
fn validate_writes_a_deterministic_record_of_the_bytes_it_judged() {
    let f = fixture();
    let r = record(&f.path("pass"));
    assert_eq!(r["verdict"], "pass");
    let text = f.path("export0/tb-q4_k_m.gguf");
    let mmproj = f.path("export0/mmproj-tb-f16.gguf");
    // The digests are the files' sha256, as coreutils computes it.
    for (key, file) in [("text", &text), ("mmproj", &mmproj)] {
        let o = Command::new("sha256sum").arg(file).output().unwrap();
        let want = String::from_utf8(o.stdout).unwrap();
        assert_eq!(r[key]["sha256"], want.split_whitespace().next().unwrap());
        assert_eq!(r[key]["path"], p(file));
    }
    assert_eq!(r["reference"]["path"], p(&f.path("ckpt0")));
    assert_eq!(r["reference"]["sha256"].as_str().unwrap().len(), 64);
    assert_eq!(r["data"]["split"], "val");
    assert_eq!(r["data"]["frames"], 4);
    assert_eq!(r["thresholds"]["max_disagreement"], 1.0);
    assert!(r["figures"]["token_agreement"].is_number());
    // The same validation again writes the same bytes (no timestamps, sorted keys).
    validate(f, "export0", "loose.toml", "pass-again", &[], 0);
    assert_eq!(
        std::fs::read(f.path("pass/release.json")).unwrap(),
        std::fs::read(f.path("pass-again/release.json")).unwrap()
    );
    let out = expect(&["verify", "--release", p(&f.path("pass/release.json"))], 0);
    assert!(out.starts_with("PASS"), "{out}");
}

#[test]
fn a_bit_flipped_export_is_refused_by_bench_run_verify_and_validate_naming_the_file() {
    let f = fixture();
    let dir = f.path("flipped");
    copy_export(&f.path("export0"), &dir);
    let text = dir.join("tb-q4_k_m.gguf");
    let rec = f.path("pass/release.json");
    // The intact copy loads and is the one the record judged.
    expect(&bench(&text, &["--release", p(&rec)]), 0);
    flip_tensor_bytes(&text);
    let e = refused(&bench(&text, &[]), &text);
    assert!(e.contains("tb-q4_k_m.manifest.json"), "{e}");
    refused(&node(&text, &[]), &text);
    refused(
        &["verify", "--release", p(&rec), "--model", p(&text)],
        &text,
    );
    // Without the manifest it is the record that refuses it.
    std::fs::remove_file(manifest_path(&text)).unwrap();
    let e = refused(&node(&text, &["--release", p(&rec)]), &text);
    assert!(e.contains("not the text GGUF"), "{e}");
    // validate loads through the same loader: it cannot judge a damaged file (exit 2).
    std::fs::copy(
        manifest_path(&f.path("export0/tb-q4_k_m.gguf")),
        manifest_path(&text),
    )
    .unwrap();
    let (r, data) = (f.path("ckpt0"), f.path("data"));
    let out = f.path("flipped-report");
    let msg = expect(
        &[
            "validate",
            "--reference",
            p(&r),
            "--candidate",
            p(&text),
            "--data",
            p(&data),
            "--out",
            p(&out),
        ],
        2,
    );
    assert!(msg.contains(p(&text)), "{msg}");
    assert!(!out.join("release.json").exists(), "no verdict, no record");
}

#[test]
fn a_record_for_other_files_and_a_fail_record_are_refused() {
    let f = fixture();
    let other = f.path("export1/tb-q4_k_m.gguf");
    let pass = f.path("pass/release.json");
    refused(
        &["verify", "--release", p(&pass), "--model", p(&other)],
        &other,
    );
    refused(&node(&other, &["--release", p(&pass)]), &other);
    // seed 1 acts differently from seed 0: the strict gate failed it, and its record says so.
    let fail = f.path("fail/release.json");
    assert_eq!(record(&f.path("fail"))["verdict"], "fail");
    let e = refused(&["verify", "--release", p(&fail)], &fail);
    assert!(e.contains("FAIL"), "{e}");
    refused(&bench(&other, &["--release", p(&fail)]), &fail);
}

#[test]
fn require_release_looks_beside_the_gguf_and_a_manifestless_gguf_loads_with_a_warning() {
    let f = fixture();
    let dir = f.path("shipped");
    copy_export(&f.path("export0"), &dir);
    let text = dir.join("tb-q4_k_m.gguf");
    let args = bench(&text, &["--require-release"]);
    let e = refused(&args, &text);
    assert!(e.contains("tb-q4_k_m.release.json"), "{e}");
    std::fs::copy(
        f.path("pass/release.json"),
        dir.join("tb-q4_k_m.release.json"),
    )
    .unwrap();
    expect(&args, 0);
    // A FAIL record beside it is refused.
    std::fs::copy(
        f.path("fail/release.json"),
        dir.join("tb-q4_k_m.release.json"),
    )
    .unwrap();
    refused(&args, &dir.join("tb-q4_k_m.release.json"));
    // No manifest: loads, with a warning that names what is missing.
    std::fs::remove_file(manifest_path(&text)).unwrap();
    let out = expect(&bench(&text, &[]), 0);
    assert!(out.contains("no export manifest"), "{out}");
}

#[test]
fn a_signed_record_verifies_and_any_tampering_is_refused() {
    let f = fixture();
    let keys = f.path("keys");
    std::fs::create_dir_all(&keys).unwrap();
    expect(&["release", "keygen", "--out", p(&keys.join("ship"))], 0);
    expect(&["release", "keygen", "--out", p(&keys.join("other"))], 0);
    let (key, public) = (keys.join("ship.pem"), keys.join("ship.pub.pem"));
    validate(
        f,
        "export0",
        "loose.toml",
        "signed",
        &["--sign-key", p(&key)],
        0,
    );
    let rec = f.path("signed/release.json");
    let sig = f.path("signed/release.json.sig");
    assert_eq!(std::fs::metadata(&sig).unwrap().len(), 64);
    let out = expect(
        &["verify", "--release", p(&rec), "--public-key", p(&public)],
        0,
    );
    assert!(out.contains("signature valid"), "{out}");
    // Another key.
    let other = keys.join("other.pub.pem");
    refused(
        &["verify", "--release", p(&rec), "--public-key", p(&other)],
        &rec,
    );
    // A changed record (one figure): the signature no longer matches.
    let original = std::fs::read_to_string(&rec).unwrap();
    let edited = original.replacen("\"frames\": 4", "\"frames\": 5", 1);
    assert_ne!(edited, original);
    std::fs::write(&rec, &edited).unwrap();
    refused(
        &["verify", "--release", p(&rec), "--public-key", p(&public)],
        &rec,
    );
    std::fs::write(&rec, &original).unwrap();
    // A changed signature, and a missing one.
    let mut s = std::fs::read(&sig).unwrap();
    s[10] ^= 1;
    std::fs::write(&sig, &s).unwrap();
    refused(
        &["verify", "--release", p(&rec), "--public-key", p(&public)],
        &rec,
    );
    std::fs::remove_file(&sig).unwrap();
    refused(
        &["verify", "--release", p(&rec), "--public-key", p(&public)],
        &sig,
    );
    // The loader checks signatures too.
    let text = f.path("export0/tb-q4_k_m.gguf");
    let key = ["--release", p(&rec), "--public-key", p(&public)];
    refused(&bench(&text, &key), &sig);
}

/// An export kill point: which file name to kill at.
type NamePred = fn(&str) -> bool;

/// Names in `dir` that match `pred`.
fn names(dir: &Path, pred: impl Fn(&str) -> bool) -> Vec<String> {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| pred(n))
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn a_killed_export_leaves_nothing_under_a_final_name_and_a_rerun_succeeds() {
    let f = fixture();
    let ck = f.path("ckpt0");
    let out = f.path("killed-export");
    let args = [
        "export",
        "--model",
        p(&ck),
        "--out",
        p(&out),
        "--name",
        "k",
        "--quant",
        "q4_k_m",
        "--threads",
        "2",
    ];
    let finals = |d: &Path| names(d, |n| !n.starts_with('.'));
    // Kill points: the first temporary file, the quantizer's output, the mmproj's.
    let points: [(&str, NamePred); 3] = [
        ("first temporary file", |n| n.starts_with('.')),
        ("quantizer output", |n| {
            n.starts_with("..k-q4_k_m.gguf.tmp-")
        }),
        ("mmproj", |n| n.starts_with(".mmproj-k-")),
    ];
    for (what, hit) in points {
        let landed = kill_when(&args, &out, |d| !names(d, hit).is_empty());
        assert!(landed, "export finished before the kill point ({what})");
        assert_eq!(finals(&out), Vec::<String>::new(), "killed at {what}");
    }
    expect(&args, 0);
    let text = out.join("k-q4_k_m.gguf");
    let mm = out.join("mmproj-k-f16.gguf");
    assert!(matches!(
        Manifest::check_pair(&text, &mm).unwrap(),
        PairCheck::Matches { .. }
    ));
    // Re-exporting over a complete export and killed: the old files stay whole and consistent.
    let landed = kill_when(&args, &out, |d| {
        !names(d, |n| n.starts_with(".k-")).is_empty()
    });
    assert!(landed);
    assert!(matches!(
        Manifest::check_pair(&text, &mm).unwrap(),
        PairCheck::Matches { .. }
    ));
}

#[test]
fn a_killed_merge_leaves_nothing_under_the_final_name_and_a_rerun_succeeds() {
    let f = fixture();
    let ck = f.path("ckpt0");
    let run = f.path("merge-run");
    let mut lm = LoadedModel::load(p(&ck), &candle_core::Device::Cpu).unwrap();
    let cfg = litevla::model::lora::LoraConfig {
        r: 4,
        alpha: 8.0,
        dropout: 0.0,
        targets: litevla::model::lora::TargetModules::any_of(&[litevla::model::lora::TEXT_TARGETS]),
        base_model: "tiny".into(),
        use_rslora: false,
    };
    let adapter = litevla::model::lora::LoraAdapter::init(&mut lm.model, cfg, 1).unwrap();
    adapter.save(&run.join("adapter")).unwrap();
    drop(adapter);
    let (out, adapter) = (run.join("merged"), run.join("adapter"));
    let args = [
        "merge",
        "--base",
        p(&ck),
        "--adapter",
        p(&adapter),
        "--out",
        p(&out),
        "--no-contract",
    ];
    // Each failpoint aborts the merge at its point (no destructor runs, as under kill -9), so
    // every point is hit, however fast the machine.
    let points = ["staged", "weights", "side-files"];
    let mut left = Vec::new();
    for point in points {
        let child = common::bin()
            .args(args)
            .env("LITEVLA_FAILPOINT", format!("merge:{point}"))
            .current_dir(&run) // where a core dump would land, if enabled
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let pid = child.id();
        let o = child.wait_with_output().unwrap();
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(
            o.status.signal(),
            Some(libc::SIGABRT),
            "merge:{point} not hit ({}): {}",
            o.status,
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(
            !out.exists(),
            "aborted at {point}: {} exists",
            out.display()
        );
        // What it wrote is under its hidden staging name, as far as it got.
        let staging = run.join(format!(".merged.merge-{pid}"));
        assert!(
            staging.is_dir(),
            "aborted at {point}: no {}",
            staging.display()
        );
        let mut have = names(&staging, |_| true);
        have.sort();
        left.push(have);
    }
    // A re-run beside the aborted runs' staging folders succeeds; the last abort had staged
    // exactly what it writes.
    expect(&args, 0);
    let mut done = names(&out, |_| true);
    done.sort();
    assert!(done.contains(&"config.json".to_string()), "{done:?}");
    assert_eq!(left, [vec![], vec!["model.safetensors".to_string()], done]);
    LoadedModel::load(p(&out), &candle_core::Device::Cpu).unwrap();
}
