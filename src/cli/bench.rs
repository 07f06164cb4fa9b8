//! `litevla bench`: end-to-end latency of any policy (GGUF pair or candle checkpoint), with
//! peers measured in the same run.

use super::policy_args::PolicyArgs;
use crate::runtime::bench::{
    histogram_svg, measure, measure_alternating, transformers_peer, MtmdCliPeer, PeerRuns,
    PeerWork, Report, RunInfo,
};
use crate::runtime::{open_policy, PolicySpec};
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Folder of PNG/JPEG frames, used in name order, cycled (default: one rendered frame of
    /// the synthetic world, written to a temp file so decoding it is measured too).
    #[arg(long)]
    pub frames: Option<PathBuf>,
    #[arg(long, default_value_t = 300)]
    pub runs: usize,
    #[arg(long, default_value_t = 10)]
    pub warmup: usize,
    #[arg(long, default_value = "drive to the red cube")]
    pub instruction: String,
    /// Write the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write a histogram of the end-to-end latencies here (SVG, with a PNG twin beside it).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write the report as one self-contained HTML page here.
    #[arg(long)]
    pub html: Option<PathBuf>,
    /// Also measure the peers (stock llama-mtmd-cli, HF transformers FP32) on the first frame.
    #[arg(long)]
    pub peers: bool,
    /// Runs per peer (each is a fresh process).
    #[arg(long, default_value_t = 3)]
    pub peer_runs: usize,
    /// Stock llama-mtmd-cli binary (skipped with a note when absent).
    #[arg(long)]
    pub llama_mtmd_cli: Option<PathBuf>,
    /// Python with torch + transformers, for scripts/bench_transformers.py.
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Candle checkpoint the transformers peer runs (default: the manifest's source, else --model).
    #[arg(long)]
    pub peer_checkpoint: Option<String>,
    /// Another policy measured in this run as a peer, in alternating blocks (A B B A, so a
    /// machine that slows down or speeds up weighs on both alike): e.g. the merged Q4_K_M file
    /// beside a base + `--lora`. Same engine options, without the adapter.
    #[arg(long, value_name = "MODEL")]
    pub versus: Option<String>,
    /// The --versus policy's mmproj (default: the one export wrote beside it).
    #[arg(long, requires = "versus")]
    pub versus_mmproj: Option<PathBuf>,
}

/// Frames in `dir`, by name; or one rendered synthetic frame in `tmp`.
fn frames(dir: Option<&Path>, tmp: &Path) -> Result<Vec<PathBuf>> {
    let Some(dir) = dir else {
        let p = tmp.join("frame.png");
        default_frame()?
            .save(&p)
            .with_context(|| format!("writing {}", p.display()))?;
        return Ok(vec![p]);
    };
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading frames folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    v.sort();
    if v.is_empty() {
        bail!("{}: no .png/.jpg frames", dir.display());
    }
    Ok(v)
}

/// The synthetic world's camera view of its first demonstration episode at the tile size.
fn default_frame() -> Result<image::RgbImage> {
    let cfg = crate::sim::SimConfig::default();
    let spec = crate::sim::sample_episode(crate::sim::episode_seed(0, 0), &cfg)?;
    Ok(crate::sim::Renderer::new(&spec.world, 512, &cfg.camera).render(spec.start, 0))
}

fn progress_bar(what: &'static str) -> ProgressBar {
    crate::progress::bar(0, what, "runs")
        .with_message(what)
        .with_style(
            ProgressStyle::with_template("{msg:>8} [{bar:40}] {pos}/{len} {elapsed} ETA {eta}")
                .expect("valid template")
                .progress_chars("=> "),
        )
}

/// The checkpoint the GGUF was exported from, per the manifest export wrote beside it.
fn manifest_source(text: &Path) -> Option<String> {
    Some(crate::artifact::Manifest::beside(text).ok()??.1.source)
}

pub fn run(a: BenchArgs) -> Result<ExitCode> {
    let tmp = std::env::temp_dir().join(format!("litevla-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    let frames = frames(a.frames.as_deref(), &tmp);
    let result = frames.and_then(|f| bench(&a, &f));
    let _ = std::fs::remove_dir_all(&tmp);
    result
}

fn bench(a: &BenchArgs, frames: &[PathBuf]) -> Result<ExitCode> {
    let spec = a.policy.spec();
    let mut policy = open_policy(&spec).with_context(|| format!("opening {}", a.policy.model))?;
    let versus = a
        .versus
        .as_ref()
        .map(|m| {
            let s = PolicySpec {
                model: m.clone(),
                mmproj: a.versus_mmproj.clone(),
                engine: crate::runtime::EngineOptions {
                    lora: None,
                    ..spec.engine.clone()
                },
                ..Default::default()
            };
            open_policy(&s).with_context(|| format!("opening --versus {m}"))
        })
        .transpose()?;
    let pb = progress_bar("bench");
    let (samples, versus_samples) = match versus {
        None => (
            measure(
                policy.as_mut(),
                frames,
                &a.instruction,
                a.warmup,
                a.runs,
                &pb,
            )?,
            None,
        ),
        Some(mut other) => {
            let (a_s, b_s) = measure_alternating(
                (policy.as_mut(), other.as_mut()),
                frames,
                &a.instruction,
                (a.warmup, a.runs),
                &pb,
            )?;
            (a_s, Some(b_s))
        }
    };
    pb.finish_and_clear();
    drop(policy);
    let gguf = spec.is_gguf();
    let threads = spec.engine.threads();
    let info = RunInfo {
        model: a.policy.model.clone(),
        mmproj: if gguf {
            Some(spec.mmproj_path()?.display().to_string())
        } else {
            None
        },
        engine: if gguf { "llama.cpp" } else { "candle" },
        threads,
        warmup: a.warmup,
        instruction: a.instruction.clone(),
        frames: frames.iter().map(|p| p.display().to_string()).collect(),
        omp_wait_policy: std::env::var("OMP_WAIT_POLICY").ok(),
        build: build_description(gguf),
    };
    let mut report = Report::new(info, &samples)?;
    if let (Some(v), Some(m)) = (&versus_samples, &a.versus) {
        let peer = PeerRuns::of_samples(v);
        let note = "same process and frames, A B B A blocks; ours / it per stage".to_string();
        report.add_peer(&format!("--versus {m}"), peer, note);
    }
    if a.peers {
        let work = PeerWork {
            frame: &frames[0],
            instruction: &a.instruction,
            tokens: samples.iter().map(|s| s.tokens).max().unwrap_or(1),
            threads,
            runs: a.peer_runs.max(1),
        };
        add_peers(a, &spec, &work, &mut report);
    }
    print!("{}", report.table());
    if let Some(p) = &a.json {
        let json = serde_json::to_string_pretty(&report).expect("report serializes");
        crate::fsutil::write_atomic(p, json.as_bytes())?;
    }
    let title = format!("{} end-to-end latency", a.policy.model);
    if let Some(p) = &a.plot {
        crate::report::write_chart(p, &histogram_svg(&report.runs_ms, &title)?)?;
    }
    if let Some(p) = &a.html {
        crate::runtime::bench::page(&title, &report.runs_ms, Some(&report.table()))?.write(p)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// The CPU, the x86 ISA extensions rustc compiled our code for (`-C target-cpu`), and for
/// llama.cpp ggml's own feature line: what a ratio against a peer's build depends on.
fn build_description(llama: bool) -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| {
            c.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let mut isa = Vec::new();
    macro_rules! features {
        ($($f:tt),*) => { $( if cfg!(target_feature = $f) { isa.push($f); } )* };
    }
    features!(
        "avx2",
        "fma",
        "f16c",
        "avx512f",
        "avx512bw",
        "avx512vnni",
        "avx512bf16",
        "amx-tile",
        "neon"
    );
    let mut s = format!("CPU {cpu}; rustc target features: {}", isa.join(" "));
    if llama {
        s += &format!("; ggml: {}", crate::llama_backend::system_info());
        if cfg!(feature = "cuda") {
            let gpus = crate::llama_backend::gpu_devices();
            s += &format!(
                "; GPUs: {}",
                if gpus.is_empty() {
                    "none found".to_string()
                } else {
                    gpus.join(", ")
                }
            );
        }
    }
    s
}

fn add_peers(a: &BenchArgs, spec: &PolicySpec, work: &PeerWork<'_>, report: &mut Report) {
    let pb = progress_bar("peers");
    pb.set_length(2);
    let tokens = work.tokens;
    let cli = "llama-mtmd-cli";
    match (&a.llama_mtmd_cli, spec.is_gguf()) {
        (Some(bin), true) if bin.is_file() => {
            // The engine opened it already, so it resolves.
            let mmproj = spec.mmproj_path().unwrap_or_default();
            let peer = MtmdCliPeer {
                binary: bin,
                text: Path::new(&a.policy.model),
                mmproj: &mmproj,
                n_ctx: a.policy.engine.n_ctx,
                no_repack: spec.engine.no_repack(),
            };
            let note = format!(
                "stock CLI, {tokens} tokens, its own prompt eval (incl. encodes) + eval figures, load excluded"
            );
            match peer.run(work) {
                Ok(ms) => report.add_peer(cli, ms, note),
                Err(e) => report.skip_peer(cli, format!("failed: {e}")),
            }
        }
        (_, false) => report.skip_peer(cli, "needs a GGUF --model".into()),
        _ => report.skip_peer(cli, "no --llama-mtmd-cli binary".into()),
    }
    pb.inc(1);
    let checkpoint = a.peer_checkpoint.clone().or_else(|| {
        if spec.is_gguf() {
            manifest_source(Path::new(&a.policy.model))
        } else {
            Some(a.policy.model.clone())
        }
    });
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/bench_transformers.py");
    let hf = "transformers-fp32";
    match (&a.python, checkpoint) {
        (Some(py), Some(ck)) => {
            let note = format!(
                "HF transformers FP32 on {ck}: image decode + processor + generate of {tokens} tokens"
            );
            match transformers_peer(py, &script, &ck, work) {
                Ok(ms) => report.add_peer(hf, ms, note),
                Err(e) => report.skip_peer(hf, format!("failed: {e}")),
            }
        }
        (None, _) => report.skip_peer(hf, "no --python".into()),
        (_, None) => report.skip_peer(hf, "no checkpoint: pass --peer-checkpoint".into()),
    }
    pb.finish_and_clear();
}
