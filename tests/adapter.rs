//! Adapters at runtime: `export-adapter` writes stock convert_lora_to_gguf.py's bytes; a LoRA
//! trained over the dequantized Q4_K_M base (`fine-tune --quantized-base`) and applied by
//! llama.cpp over that base (`--lora`) computes what candle computes on the dequantized base +
//! the PEFT adapter; an F32 base with a plain adapter is exact; a wrong base, a missing adapter
//! and a contract that differs are refused with exit 2 naming the file; the release record
//! binds the three files.

mod common;

use common::{expect, litevla};
use litevla::sim::synth::{synthesize, SynthOptions};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn sha256(path: &Path) -> String {
    use sha2::{Digest, Sha256};
    format!("{:x}", Sha256::digest(std::fs::read(path).unwrap()))
}

/// The tiny scaffold the PEFT fixtures were made on (seed 0), exported at F32 into `dir/exp`.
fn tiny_f32_export(dir: &Path) -> PathBuf {
    let base = dir.join("tiny");
    common::model::scaffold_tiny(&base, 0, litevla::model::scaffold::WeightDtype::F32);
    let exp = dir.join("exp");
    expect(
        &[
            "export",
            "--model",
            p(&base),
            "--quant",
            "f32",
            "--out",
            p(&exp),
        ],
        0,
    );
    exp
}

#[test]
fn export_adapter_writes_the_bytes_stock_convert_lora_writes() {
    let fixture = json(Path::new("tests/fixtures/adapter/convert_lora.json"));
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny_f32_export(tmp.path());
    for outtype in ["f32", "f16"] {
        let out = tmp.path().join(format!("lora-{outtype}.gguf"));
        expect(
            &[
                "export-adapter",
                "--adapter",
                "tests/fixtures/lora/text_r8_a8",
                "--base",
                p(&exp.join("tiny-f32.gguf")),
                "--out",
                p(&out),
                "--outtype",
                outtype,
                // convert derives general.name from the folder name (gguf-py's heuristics).
                "--name",
                "Text_R8_A8",
                "--no-contract",
            ],
            0,
        );
        let want = &fixture["files"][outtype];
        assert_eq!(
            std::fs::metadata(&out).unwrap().len(),
            want["bytes"].as_u64().unwrap(),
            "{outtype}: size"
        );
        assert_eq!(
            sha256(&out),
            want["sha256"].as_str().unwrap(),
            "{outtype}: bytes differ from stock convert_lora_to_gguf.py"
        );
    }
}

#[test]
fn an_adapter_of_vision_weights_is_refused_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny_f32_export(tmp.path());
    let err = expect(
        &[
            "export-adapter",
            "--adapter",
            "tests/fixtures/lora/mixed_r4_a16",
            "--base",
            p(&exp.join("tiny-f32.gguf")),
            "--out",
            p(&tmp.path().join("x.gguf")),
            "--no-contract",
        ],
        2,
    );
    assert!(err.contains("not a projection of the text model"), "{err}");
    assert!(!tmp.path().join("x.gguf").exists());
}

/// The tiny scaffold exported at F32 and Q4_K_M, a synthesized dataset, and two fine-tunes:
/// `runq` over the dequantized Q4_K_M pair, `runf` over the checkpoint itself; each adapter
/// exported for its base.
struct Routes {
    _tmp: tempfile::TempDir,
    root: PathBuf,
}

impl Routes {
    fn path(&self, rel: &str) -> PathBuf {
        self.root.join(rel)
    }
}

fn routes() -> &'static Routes {
    static R: OnceLock<Routes> = OnceLock::new();
    R.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        let r = Routes { _tmp: tmp, root };
        // The committed pretrained stand-in base: a policy trained on it steers, so its
        // answers vary from frame to frame and agreement is not won by a constant answer.
        let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/tiny-pretrained/model");
        std::os::unix::fs::symlink(&tiny, r.path("tiny")).unwrap();
        let world = litevla::sim::SimConfig::load(Path::new("recipes/demo-world.toml")).unwrap();
        let opts = SynthOptions {
            episodes: 12,
            seed: 3,
            sim: world,
            writer: litevla::data::WriterOptions {
                split_seed: 3,
                val_fraction: 0.34,
                ..Default::default()
            },
        };
        let bar = indicatif::ProgressBar::hidden();
        synthesize(&r.path("data"), &opts, &bar).unwrap();
        for q in ["f32", "q4_k_m"] {
            expect(
                &[
                    "export",
                    "--model",
                    p(&r.path("tiny")),
                    "--quant",
                    q,
                    "--out",
                    p(&r.path("exp")),
                    "--name",
                    "tb",
                ],
                0,
            );
        }
        let sets = |out: &str| {
            let mut v = Vec::new();
            for s in [
                format!("base_model={}", p(&r.path("tiny"))),
                format!("dataset={}", p(&r.path("data"))),
                format!("output={}", p(&r.path(out))),
                "train.max_steps=60".to_string(),
                "train.eval_every=0".to_string(),
                "train.checkpoint_every=0".to_string(),
            ] {
                v.push("--set".to_string());
                v.push(s);
            }
            v
        };
        let over_q4 = |out: &str, extra: &str| {
            let mut v = vec!["fine-tune".to_string()];
            v.extend(sets(out));
            v.extend(["--set".into(), extra.into()]);
            v.extend([
                "--quantized-base".into(),
                p(&r.path("exp/tb-q4_k_m.gguf")).into(),
            ]);
            expect(&v, 0);
        };
        // The steering recipe's targets: llama.cpp adapts the output head too.
        over_q4("runq", r#"lora.targets=["text", "lm_head"]"#);
        // A second skill on the same base file: another seed, text projections only.
        over_q4("runq2", "seed=1");
        let mut f = vec!["fine-tune".to_string()];
        f.extend(sets("runf"));
        expect(&f, 0);
        // The plain route's FP32 merged model, to report the adapter route against.
        expect(
            &[
                "merge",
                "--base",
                p(&r.path("tiny")),
                "--adapter",
                p(&r.path("runf/adapter")),
                "--out",
                p(&r.path("mergedf")),
            ],
            0,
        );
        for (run, base) in [
            ("runq", "tb-q4_k_m.gguf"),
            ("runq2", "tb-q4_k_m.gguf"),
            ("runf", "tb-f32.gguf"),
        ] {
            expect(
                &[
                    "export-adapter",
                    "--adapter",
                    p(&r.path(&format!("{run}/adapter"))),
                    "--base",
                    p(&r.path(&format!("exp/{base}"))),
                    "--out",
                    p(&r.path(&format!("{run}.gguf"))),
                ],
                0,
            );
        }
        r
    })
}

/// `litevla validate` of `candidate` + `--lora lora` at `scale` against the candle `reference`
/// + PEFT `adapter`, with every frame of the val split, expecting exit `code`; report.json.
fn validate(
    (reference, adapter): (&Path, &Path),
    (candidate, lora, scale): (&Path, &Path, &str),
    (out, extra): (&Path, &[&str]),
    code: i32,
) -> Value {
    let data = routes().path("data");
    let mut args = vec![
        "validate",
        "--reference",
        p(reference),
        "--reference-adapter",
        p(adapter),
        "--candidate",
        p(candidate),
        "--lora",
        p(lora),
        "--lora-scale",
        scale,
        "--data",
        p(&data),
        "--max-disagreement",
        "1",
        "--out",
        p(out),
        "--threads",
        "2",
    ];
    args.extend(extra);
    expect(&args, code);
    json(&out.join("report.json"))
}

#[test]
fn llama_cpp_with_the_adapter_computes_what_candle_does_on_the_dequantized_base() {
    let r = routes();
    let q = validate(
        (&r.path("runq/quantized-base"), &r.path("runq/adapter")),
        (&r.path("exp/tb-q4_k_m.gguf"), &r.path("runq.gguf"), "1"),
        (
            &r.path("val-q"),
            &["--reference-fp32", p(&r.path("mergedf"))],
        ),
        0,
    );
    let frames = q["frames"].as_u64().unwrap();
    assert!(frames >= 200, "{frames} frames");
    let agreement = q["drift"]["token_agreement"].as_f64().unwrap();
    assert!(
        agreement >= 0.99,
        "Q4_K_M base + adapter vs candle on its dequantized weights: {agreement} over {frames} frames"
    );
    // Reported against the full-precision policy of the other route too, not judged.
    let fp = &q["full_precision"];
    assert_eq!(fp["frames"].as_u64(), Some(frames), "{fp}");
    assert!(fp["token_agreement"].as_f64().unwrap() < 1.0, "{fp}");
    // The adapter is what makes the answers: at scale 0 the base alone answers otherwise.
    let off = validate(
        (&r.path("runq/quantized-base"), &r.path("runq/adapter")),
        (&r.path("exp/tb-q4_k_m.gguf"), &r.path("runq.gguf"), "0"),
        (&r.path("val-off"), &[]),
        1,
    );
    let without = off["drift"]["token_agreement"].as_f64().unwrap();
    assert!(without < 0.5, "agreement without the adapter: {without}");
    let f = validate(
        (&r.path("tiny"), &r.path("runf/adapter")),
        (&r.path("exp/tb-f32.gguf"), &r.path("runf.gguf"), "1"),
        (&r.path("val-f"), &[]),
        0,
    );
    assert_eq!(
        f["drift"]["token_agreement"].as_f64().unwrap(),
        1.0,
        "F32 base + adapter vs candle base + PEFT adapter"
    );
    // The record binds base, mmproj and adapter; verify finds the adapter where it was judged.
    let rec = json(&r.path("val-q/release.json"));
    assert_eq!(rec["lora"]["sha256"], sha256(&r.path("runq.gguf")).as_str());
    expect(
        &["verify", "--release", p(&r.path("val-q/release.json"))],
        0,
    );
    let out = litevla(&[
        "verify",
        "--release",
        p(&r.path("val-q/release.json")),
        "--lora",
        p(&r.path("runf.gguf")),
    ]);
    assert_eq!(out.status.code(), Some(1), "another adapter is not covered");
}

#[test]
fn the_quantized_base_route_records_and_checks_its_base() {
    let r = routes();
    let record = json(&r.path("runq/adapter/quantized_base.json"));
    assert_eq!(
        record["text"]["sha256"],
        sha256(&r.path("exp/tb-q4_k_m.gguf")).as_str()
    );
    assert!(
        record["text_types"]["Q4K"].as_u64().unwrap() > 0,
        "{record}"
    );
    // The dequantized text weights are not the checkpoint's (they are what Q4_K_M rounds to).
    let a = common::model::load(&r.path("tiny/model.safetensors"));
    let b = common::model::load(&r.path("runq/quantized-base/model.safetensors"));
    let name = "model.text_model.layers.0.self_attn.q_proj.weight";
    let d = common::model::max_diff(&a[name], &b[name]);
    assert!(d > 0.0 && d < 0.5, "max |W - deq(Q4_K(W))| = {d}");

    let bench = |lora: &Path, model: &str, extra: &[&str]| {
        let mut v = vec![
            "bench".to_string(),
            "--model".into(),
            p(&r.path(model)).into(),
            "--lora".into(),
            p(lora).into(),
            "--runs".into(),
            "1".into(),
            "--warmup".into(),
            "0".into(),
            "--threads".into(),
            "2".into(),
        ];
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    // The Q4_K_M route's adapter over the F32 file: another base.
    let lora = r.path("runq.gguf");
    let err = expect(&bench(&lora, "exp/tb-f32.gguf", &[]), 2);
    assert!(
        err.contains(p(&lora)) && err.contains("trained over a base"),
        "{err}"
    );
    // Exporting it against another base is refused too, naming the base.
    let base = r.path("exp/tb-f32.gguf");
    let err = expect(
        &[
            "export-adapter",
            "--adapter",
            p(&r.path("runq/adapter")),
            "--base",
            p(&base),
            "--out",
            p(&r.path("wrong.gguf")),
        ],
        2,
    );
    assert!(err.contains(p(&base)), "{err}");
    assert!(!r.path("wrong.gguf").exists());
    // A missing adapter.
    let missing = r.path("missing.gguf");
    let err = expect(&bench(&missing, "exp/tb-q4_k_m.gguf", &[]), 2);
    assert!(err.contains(p(&missing)), "{err}");
    // A contract other than the adapter's.
    let mut c = json(&r.path("runq/contract.json"));
    c["limits"][0]["max"] = Value::from(9.0);
    let other = r.path("other-contract.json");
    std::fs::write(&other, c.to_string()).unwrap();
    let err = expect(
        &bench(&lora, "exp/tb-q4_k_m.gguf", &["--contract", p(&other)]),
        2,
    );
    assert!(err.contains(p(&lora)) && err.contains("differs"), "{err}");
    // And with its own base it runs, as does a second adapter bound to the same base file.
    expect(&bench(&lora, "exp/tb-q4_k_m.gguf", &[]), 0);
    expect(&bench(&r.path("runq2.gguf"), "exp/tb-q4_k_m.gguf", &[]), 0);
    let base_key = |f: &str| {
        let mut file = std::fs::File::open(r.path(f)).unwrap();
        let c = candle_core::quantized::gguf_file::Content::read(&mut file).unwrap();
        c.metadata[litevla::artifact::ADAPTER_BASE_KEY]
            .to_string()
            .unwrap()
            .clone()
    };
    assert_eq!(base_key("runq.gguf"), base_key("runq2.gguf"));
    assert_ne!(sha256(&r.path("runq.gguf")), sha256(&r.path("runq2.gguf")));
}
