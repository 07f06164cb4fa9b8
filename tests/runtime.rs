//! Both engines behind `open_policy` pass the same Policy tests on the tiny scaffold: the same
//! actions on the F32 export, contract refusal, context refusal; the llama.cpp engine lays out
//! prompts as candle does and its one-encode image path equals the full encode; `litevla bench`
//! writes its report.

mod common;

use indicatif::ProgressBar;
use litevla::action::{ActionContract, CodecKind, CodecRequest, Interval};
use litevla::export::{export, ExportOptions, Quant};
use litevla::model::scaffold::{write_scaffold, Preset, WeightDtype};
use litevla::model::LoadedModel;
use litevla::runtime::{
    open_policy, EngineOptions, ImageEmbeddingCache, LayoutChunk, LlamaPolicy, PolicySpec,
};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

struct Fixture {
    _tmp: tempfile::TempDir,
    checkpoint: PathBuf,
    /// Contract files and F32 exports carrying them, per codec.
    bins: (PathBuf, PathBuf),
    text: (PathBuf, PathBuf),
    /// An F32 export without an action contract.
    bare: PathBuf,
}

fn contract(lm: &LoadedModel, kind: CodecKind) -> ActionContract {
    let req = CodecRequest {
        kind,
        ..CodecRequest::default()
    };
    let limits = [Interval::new(-0.5, 0.5), Interval::new(-1.5, 1.5)];
    let q = [Interval::new(0.0, 0.5), Interval::new(-1.2, 1.2)];
    ActionContract::build(lm.processor.tokenizer(), &req, limits, Some(q)).unwrap()
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let checkpoint = tmp.path().join("tiny");
        let hidden = ProgressBar::hidden();
        write_scaffold(
            Preset::Tiny,
            &checkpoint,
            3,
            WeightDtype::F32,
            &hidden,
            false,
        )
        .unwrap();
        let lm =
            LoadedModel::load(checkpoint.to_str().unwrap(), &candle_core::Device::Cpu).unwrap();
        let exp = |name: &str, contract: Option<PathBuf>| {
            let opts = ExportOptions {
                model: checkpoint.clone(),
                out_dir: tmp.path().join("export"),
                name: Some(name.into()),
                quant: Quant::F32,
                mmproj_quant: None,
                overrides: vec![],
                contract,
                threads: 2,
                imatrix: None,
            };
            export(&opts, &hidden).unwrap().text
        };
        let per_codec = |kind: CodecKind, name: &str| {
            let path = tmp.path().join(format!("{name}.json"));
            contract(&lm, kind).save(&path).unwrap();
            let gguf = exp(name, Some(path.clone()));
            (path, gguf)
        };
        let bins = per_codec(CodecKind::Bins, "bins");
        let text = per_codec(CodecKind::Text, "text");
        let bare = exp("bare", None);
        Fixture {
            _tmp: tmp,
            checkpoint,
            bins,
            text,
            bare,
        }
    })
}

/// llama.cpp computing as candle does (F32 KV cache, no flash attention), 2 threads.
fn exact() -> EngineOptions {
    EngineOptions {
        threads: Some(2),
        f32_kv_cache: true,
        ..EngineOptions::default()
    }
}

fn spec(model: &Path, contract: Option<&Path>, engine: EngineOptions) -> PolicySpec {
    PolicySpec {
        model: model.to_string_lossy().into_owned(),
        contract: contract.map(Path::to_path_buf),
        engine,
        ..PolicySpec::default()
    }
}

fn frames() -> Vec<image::RgbImage> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/model");
    ["frame_square.png", "frame_wide.png"]
        .iter()
        .map(|f| litevla::model::image::load_frame(&dir.join(f)).unwrap())
        .collect()
}

const INSTRUCTIONS: [&str; 2] = ["drive to the red cube", "stop"];

#[test]
fn both_engines_give_the_same_actions_on_the_f32_export() {
    let f = fixture();
    for (contract, gguf) in [&f.bins, &f.text] {
        let mut candle = open_policy(&spec(&f.checkpoint, Some(contract), exact())).unwrap();
        // The GGUF's own contract (no --contract): it is the one the file was exported with.
        let mut llama = open_policy(&spec(gguf, None, exact())).unwrap();
        for frame in &frames() {
            for instruction in INSTRUCTIONS {
                let c = candle.act(frame, instruction).unwrap();
                let l = llama.act(frame, instruction).unwrap();
                assert_eq!(c.refused, None, "{}", gguf.display());
                assert_eq!(l.tokens, c.tokens, "{} {instruction:?}", gguf.display());
                assert_eq!(l.action, c.action);
                assert_eq!(l.refused, None);
                assert!(l.timings.encode > std::time::Duration::ZERO);
                assert!(l.timings.decode > std::time::Duration::ZERO);
            }
        }
    }
}

#[test]
fn llama_lays_out_the_prompt_as_candle_and_one_encode_equals_two() {
    let f = fixture();
    let lm = LoadedModel::load(f.checkpoint.to_str().unwrap(), &candle_core::Device::Cpu).unwrap();
    let (_, gguf) = &f.bins;
    let mmproj = spec(gguf, None, exact()).mmproj_path().unwrap();
    let mut reuse = LlamaPolicy::open(gguf, &mmproj, None, &exact()).unwrap();
    let full_opts = EngineOptions {
        reuse_tile_embedding: false,
        ..exact()
    };
    let mut full = LlamaPolicy::open(gguf, &mmproj, None, &full_opts).unwrap();
    for frame in &frames() {
        for instruction in INSTRUCTIONS {
            let enc = lm.processor.encode(frame, instruction).unwrap();
            let layout = reuse.layout(frame, instruction).unwrap();
            let mut ids = Vec::new();
            let mut positions = 0;
            for chunk in &layout {
                match chunk {
                    LayoutChunk::Text(t) => {
                        ids.extend(t);
                        positions += t.len();
                    }
                    LayoutChunk::Image {
                        tokens,
                        positions: p,
                    } => {
                        ids.extend(std::iter::repeat_n(lm.config.image_token_id, *tokens));
                        positions += p;
                    }
                }
            }
            assert_eq!(ids, enc.input_ids, "mtmd layout == candle processor");
            assert_eq!(positions, enc.input_ids.len());
            let images = layout
                .iter()
                .filter(|c| matches!(c, LayoutChunk::Image { .. }))
                .count();
            assert_eq!(images, 2, "1x1 grid: tile + overview");
            // Bit-identical: the reused embedding is the very buffer a second encode writes.
            let (ra, fa) = (reuse.image_encodes(), full.image_encodes());
            let a = reuse.prompt_logits(frame, instruction).unwrap();
            let b = full.prompt_logits(frame, instruction).unwrap();
            assert_eq!(a, b, "one encode fed twice == two encodes");
            // And the reuse happened: one encode against two.
            assert_eq!(reuse.image_encodes() - ra, 1, "encodes with reuse");
            assert_eq!(full.image_encodes() - fa, 2, "encodes without reuse");
        }
    }
}

/// The sensitivity sweep's shared cache: a policy on the same mmproj encodes no frame another
/// already encoded, the instructions of a frame share its encode, and the logits are
/// bit-identical to a policy that encodes every frame itself.
#[test]
fn a_shared_image_cache_encodes_each_frame_once_across_policies_with_the_same_logits() {
    let f = fixture();
    let (_, gguf) = &f.bins;
    let mmproj = spec(gguf, None, exact()).mmproj_path().unwrap();
    let cached = EngineOptions {
        image_embeddings: Some(ImageEmbeddingCache::new()),
        ..exact()
    };
    // The cache goes by the mmproj's bytes: a copy elsewhere shares its entries.
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("copy.gguf");
    std::fs::copy(&mmproj, &copy).unwrap();
    let mut plain = LlamaPolicy::open(gguf, &mmproj, None, &exact()).unwrap();
    let mut first = LlamaPolicy::open(gguf, &mmproj, None, &cached).unwrap();
    let mut second = LlamaPolicy::open(gguf, &mmproj, None, &cached).unwrap();
    let mut third = LlamaPolicy::open(gguf, &copy, None, &cached).unwrap();
    for frame in &frames() {
        for instruction in INSTRUCTIONS {
            let want = plain.prompt_logits(frame, instruction).unwrap();
            assert_eq!(first.prompt_logits(frame, instruction).unwrap(), want);
            assert_eq!(second.prompt_logits(frame, instruction).unwrap(), want);
            assert_eq!(third.prompt_logits(frame, instruction).unwrap(), want);
        }
    }
    let n = frames().len() as u64;
    assert_eq!(plain.image_encodes(), n * INSTRUCTIONS.len() as u64);
    assert_eq!(first.image_encodes(), n, "one encode per frame");
    assert_eq!(second.image_encodes(), 0, "every frame from the cache");
    assert_eq!(third.image_encodes(), 0, "the same bytes at another path");
}

/// The sensitivity sweep's scores: `act_scored` decides as `act` does, its first step is the
/// prompt's logits at the allowed tokens, each step's best allowed token is the one chosen, and
/// feeding the answer back (`forced_scores`) reads the very same numbers.
#[test]
fn scored_answers_decide_as_act_and_forcing_the_answer_reads_the_same_scores() {
    let f = fixture();
    for (_, gguf) in [&f.bins, &f.text] {
        let mmproj = spec(gguf, None, exact()).mmproj_path().unwrap();
        let mut p = LlamaPolicy::open(gguf, &mmproj, None, &exact()).unwrap();
        for frame in &frames() {
            for instruction in INSTRUCTIONS {
                let plain = litevla::policy::Policy::act(&mut p, frame, instruction).unwrap();
                let (d, scores) = p.act_scored(frame, instruction).unwrap();
                assert_eq!((&d.tokens, d.action), (&plain.tokens, plain.action));
                assert_eq!(scores.len(), d.tokens.len(), "{}", gguf.display());
                let prompt = p.prompt_logits(frame, instruction).unwrap();
                for (i, step) in scores.iter().enumerate() {
                    let allowed = p.codec().allowed_next(&d.tokens[..i]);
                    assert_eq!(step.len(), allowed.len());
                    if i == 0 {
                        let want: Vec<f32> =
                            allowed.iter().map(|&id| prompt[id as usize]).collect();
                        assert_eq!(step, &want, "first step = the prompt's logits");
                    }
                    let best = (0..step.len())
                        .max_by(|&a, &b| step[a].total_cmp(&step[b]).then(b.cmp(&a)))
                        .unwrap();
                    assert_eq!(allowed[best], d.tokens[i], "step {i}");
                }
                let forced = p.forced_scores(frame, instruction, &d.tokens).unwrap();
                assert_eq!(forced, scores, "teacher forcing == the greedy run");
                let one = p.forced_scores(frame, instruction, &d.tokens[..1]).unwrap();
                assert_eq!(one, scores[..1]);
            }
        }
    }
}

#[test]
fn both_engines_refuse_a_contract_that_differs() {
    let f = fixture();
    let (bins_contract, bins_gguf) = &f.bins;
    let (text_contract, _) = &f.text;
    let err = open_policy(&spec(bins_gguf, Some(text_contract), exact()))
        .err()
        .expect("llama refuses")
        .to_string();
    assert!(err.contains("differs") && err.contains("codec"), "{err}");
    let err = open_policy(&spec(&f.bare, Some(bins_contract), exact()))
        .err()
        .expect("no contract in the GGUF")
        .to_string();
    assert!(err.contains("litevla.contract.json"), "{err}");

    // Candle: the checkpoint's action_contract.json against the adapter's contract.json.
    let tmp = tempfile::tempdir().unwrap();
    let ck = tmp.path().join("ck");
    write_scaffold(
        Preset::Tiny,
        &ck,
        3,
        WeightDtype::F32,
        &ProgressBar::hidden(),
        false,
    )
    .unwrap();
    std::fs::copy(bins_contract, ck.join("action_contract.json")).unwrap();
    let adapter = tmp.path().join("adapter");
    let mut lm = LoadedModel::load(ck.to_str().unwrap(), &candle_core::Device::Cpu).unwrap();
    let lora = litevla::model::lora::LoraAdapter::init(
        &mut lm.model,
        litevla::model::lora::LoraConfig {
            r: 4,
            alpha: 8.0,
            dropout: 0.0,
            targets: Default::default(),
            base_model: ck.display().to_string(),
            use_rslora: false,
        },
        0,
    )
    .unwrap();
    lora.save(&adapter).unwrap();
    std::fs::copy(text_contract, adapter.join("contract.json")).unwrap();
    let candle = PolicySpec {
        adapter: Some(adapter.clone()),
        ..spec(&ck, None, exact())
    };
    let err = open_policy(&candle)
        .err()
        .expect("candle refuses")
        .to_string();
    assert!(err.contains("differs") && err.contains("codec"), "{err}");
    // Agreeing files open, and so does the checkpoint alone.
    std::fs::copy(bins_contract, adapter.join("contract.json")).unwrap();
    open_policy(&candle).unwrap();
    open_policy(&spec(&ck, None, exact())).unwrap();
}

#[test]
fn both_engines_refuse_a_context_too_small() {
    let f = fixture();
    let (contract, gguf) = &f.text;
    for model in [gguf, &f.checkpoint] {
        let small = EngineOptions {
            n_ctx: 40,
            ..exact()
        };
        let err = open_policy(&spec(model, Some(contract), small))
            .err()
            .expect("refused")
            .to_string();
        assert!(
            err.contains("context too small") && err.contains("n_ctx 40"),
            "{err}"
        );
        let too_many = EngineOptions {
            max_new_tokens: Some(13),
            ..exact()
        };
        let err = open_policy(&spec(model, Some(contract), too_many))
            .err()
            .expect("refused")
            .to_string();
        assert!(err.contains("max new tokens 13"), "{err}");
    }
}

#[test]
fn bench_writes_the_report_for_both_engines() {
    let f = fixture();
    let (contract, gguf) = &f.bins;
    let tmp = tempfile::tempdir().unwrap();
    for (model, runs) in [(gguf.clone(), 4), (f.checkpoint.clone(), 2)] {
        let json = tmp.path().join("report.json");
        let svg = tmp.path().join("hist.svg");
        let html = tmp.path().join("bench.html");
        let out = common::bin()
            .arg("bench")
            .arg("--model")
            .arg(&model)
            .arg("--contract")
            .arg(contract)
            .args([
                "--runs",
                &runs.to_string(),
                "--warmup",
                "1",
                "--threads",
                "2",
                "--peers",
            ])
            .arg("--json")
            .arg(&json)
            .arg("--plot")
            .arg(&svg)
            .arg("--html")
            .arg(&html)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            stdout.contains("| runs | mean ms | std ms | min ms | max ms | Hz |"),
            "{stdout}"
        );
        let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        let e = &r["end_to_end"];
        assert_eq!(e["runs"], runs);
        assert_eq!(r["runs_ms"].as_array().unwrap().len(), runs);
        let (min, p50, max) = (
            e["min_ms"].as_f64().unwrap(),
            e["p50_ms"].as_f64().unwrap(),
            e["max_ms"].as_f64().unwrap(),
        );
        assert!(min > 0.0 && min <= p50 && p50 <= max);
        for k in ["mean_ms", "std_ms", "hz", "p95_ms", "p99_ms"] {
            assert!(e[k].is_number(), "{k}");
        }
        for k in [
            "image_load_ms",
            "preprocess_ms",
            "encode_ms",
            "prefill_ms",
            "decode_ms",
            "parse_ms",
        ] {
            assert!(r["stages"][k].as_f64().unwrap() >= 0.0, "{k}");
        }
        assert_eq!(r["tokens_mean"], 3.0, "bins: 2 tokens + end");
        // No peer binaries given: both are listed as skipped, with why.
        let peers = r["peers"].as_array().unwrap();
        assert_eq!(peers.len(), 2);
        assert!(peers
            .iter()
            .all(|p| p["median_ms"].is_null() && p["note"].is_string()));
        let plot = std::fs::read_to_string(&svg).unwrap();
        assert!(plot.starts_with("<svg") && plot.matches("<rect").count() > 1);
        // The median and p99 are marked (and named with their values) on the histogram.
        let p50 = format!("p50 {p50:.1} ms");
        assert!(plot.contains(&p50), "{p50}");
        assert!(tmp.path().join("hist.png").is_file());
        let page = std::fs::read_to_string(&html).unwrap();
        assert!(page.contains("class=\"verdict info\"") && page.contains(&p50));
        assert!(page.contains("peer "), "the text table is on the page");
    }
}

/// What tests/fixtures/bench/llama-mtmd-cli.log says, read off by hand: `prompt eval time` +
/// `eval time` of llama_perf_context_print (see tests/fixtures/bench/README.md).
const LOGGED_PROMPT_EVAL_MS: f64 = 45.51;
const LOGGED_EVAL_MS: f64 = 1.04;

fn bench_fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/bench")
        .join(name)
}

#[test]
fn the_stock_cli_log_parses_to_its_prompt_eval_plus_eval() {
    let log = std::fs::read_to_string(bench_fixture("llama-mtmd-cli.log")).unwrap();
    let r = litevla::runtime::bench::parse_mtmd_cli(&log).unwrap();
    assert_eq!(r.total_ms, LOGGED_PROMPT_EVAL_MS + LOGGED_EVAL_MS);
    // Its two "mtmd batch encoding done in" lines (20 and 16 ms), the rest of the prompt eval,
    // and "eval time = 1.04 ms / 2 runs".
    let s = r.stages;
    assert_eq!((s.encode_ms, s.encode_chunks), (36.0, 2));
    assert!(
        (s.prefill_ms - (LOGGED_PROMPT_EVAL_MS - 36.0)).abs() < 1e-9,
        "{s:?}"
    );
    assert_eq!(s.decode_ms_per_token, Some(LOGGED_EVAL_MS / 2.0));
    // A run that generated one token has no decode per token to compare, not a zero.
    let one = log.replace(" /     2 runs", " /     0 runs");
    assert_ne!(one, log, "the fixture's eval line changed");
    let r = litevla::runtime::bench::parse_mtmd_cli(&one).unwrap();
    assert_eq!(r.stages.decode_ms_per_token, None);
}

/// `bench --peers` with both peers there: stock llama-mtmd-cli on the same pair (the real binary
/// from LITEVLA_LLAMA_MTMD_CLI, else a replay of a log the real one wrote, which checks the
/// files it is given), and HF transformers FP32 (scripts/bench_transformers.py, the reference
/// venv) on the checkpoint the export manifest names.
#[test]
fn bench_peers_measure_stock_llama_mtmd_cli_and_transformers() {
    let f = fixture();
    let (contract, gguf) = &f.bins;
    let real = std::env::var_os("LITEVLA_LLAMA_MTMD_CLI").map(PathBuf::from);
    let cli = real
        .clone()
        .unwrap_or_else(|| bench_fixture("replay-llama-mtmd-cli.sh"));
    let python = common::model::python();
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("report.json");
    let mut cmd = common::bin();
    cmd.args(["bench", "--runs", "2", "--warmup", "1", "--threads", "2"])
        .args(["--peers", "--peer-runs", "2"])
        .arg("--model")
        .arg(gguf)
        .arg("--contract")
        .arg(contract)
        .arg("--llama-mtmd-cli")
        .arg(&cli)
        .arg("--json")
        .arg(&json);
    if let Some(py) = &python {
        cmd.arg("--python").arg(py);
    }
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let ours = r["end_to_end"]["p50_ms"].as_f64().unwrap();
    let peers = r["peers"].as_array().unwrap();
    let check = |p: &serde_json::Value, name: &str| -> f64 {
        assert_eq!(p["name"], name);
        let med = p["median_ms"]
            .as_f64()
            .unwrap_or_else(|| panic!("{name} not measured: {}", p["note"]));
        assert_eq!(p["runs_ms"].as_array().unwrap().len(), 2, "{p}");
        let ratio = p["ratio"].as_f64().unwrap();
        assert!((ratio - ours / med).abs() <= 1e-9 * ratio, "{p}");
        assert!(stdout.contains(&format!("peer {name}: median")), "{stdout}");
        med
    };
    // Each peer's own stage split, and ours / peer per stage from our stage medians.
    let stages = |p: &serde_json::Value| {
        let st = &p["stages"];
        assert_eq!(st["encode_chunks"], 2, "both image chunks: {p}");
        for k in ["encode_ms", "prefill_ms", "decode_ms_per_token"] {
            assert!(st[k].as_f64().unwrap() > 0.0, "{k}: {p}");
        }
        let enc = r["stages"]["encode_ms"].as_f64().unwrap();
        let got = p["stage_ratios"]["encode"].as_f64().unwrap();
        assert!(
            (got - enc / st["encode_ms"].as_f64().unwrap()).abs() <= 1e-9 * got,
            "{p}"
        );
        assert!(stdout.contains("  its stages (ms): encode"), "{stdout}");
    };
    // What each side was built for: ours from rustc's target features and ggml's own feature
    // line; stock's from its --version and build tree, which the replay stand-in lacks.
    let build = r["build"].as_str().unwrap();
    assert!(
        build.contains("rustc target features:") && build.contains("ggml: CPU :"),
        "{build}"
    );
    assert!(stdout.contains("build: CPU "), "{stdout}");
    let mtmd = check(&peers[0], "llama-mtmd-cli");
    stages(&peers[0]);
    if real.is_none() {
        assert!(peers[0]["build"].is_null(), "{}", peers[0]);
        assert_eq!(mtmd, LOGGED_PROMPT_EVAL_MS + LOGGED_EVAL_MS);
        assert_eq!(peers[0]["stages"]["encode_ms"].as_f64(), Some(36.0));
    }
    if python.is_some() {
        assert!(check(&peers[1], "transformers-fp32") > 0.0);
        stages(&peers[1]);
        let note = peers[1]["note"].as_str().unwrap();
        assert!(note.contains(f.checkpoint.to_str().unwrap()), "{note}");
        let build = peers[1]["build"].as_str().unwrap();
        assert!(
            build.starts_with("transformers ") && build.contains("torch CPU capability "),
            "{build}"
        );
    }
}
