//! `litevla bench`: end-to-end latency of any [`Policy`], frame file to action, with the
//! paper's table (runs, mean, std, min, max, Hz) plus percentiles, per-stage medians, and peers
//! measured in the same run.

use crate::policy::{Policy, Timings};
use crate::stats::{median, nearest_rank};
use crate::subprocess::{run_json, run_logged};
use crate::{Error, Result};
use indicatif::ProgressBar;
use serde::Serialize;
use std::fmt::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// One measured frame.
#[derive(Debug, Clone)]
pub struct Sample {
    /// Image decode from disk through the parsed action.
    pub total: Duration,
    pub image_load: Duration,
    pub timings: Timings,
    pub tokens: usize,
    pub refused: bool,
}

/// The paper's Table II columns plus percentiles, in milliseconds.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct Summary {
    pub runs: usize,
    pub mean_ms: f64,
    pub std_ms: f64,
    pub min_ms: f64,
    pub max_ms: f64,
    pub hz: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
}

impl Summary {
    /// Population std (the spread of these runs, not an estimate of another sample's).
    pub fn of(ms: &[f64]) -> Result<Self> {
        if ms.is_empty() {
            return Err(Error::Invalid("no runs to summarize".into()));
        }
        let n = ms.len() as f64;
        let mean = ms.iter().sum::<f64>() / n;
        let var = ms.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let mut s = ms.to_vec();
        s.sort_by(f64::total_cmp);
        Ok(Self {
            runs: ms.len(),
            mean_ms: mean,
            std_ms: var.sqrt(),
            min_ms: s[0],
            max_ms: s[s.len() - 1],
            hz: 1000.0 / mean,
            p50_ms: nearest_rank(&s, 0.50),
            p95_ms: nearest_rank(&s, 0.95),
            p99_ms: nearest_rank(&s, 0.99),
        })
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Median milliseconds per stage.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StageMedians {
    pub image_load_ms: f64,
    pub preprocess_ms: f64,
    pub encode_ms: f64,
    pub prefill_ms: f64,
    pub decode_ms: f64,
    pub parse_ms: f64,
}

impl StageMedians {
    fn of(samples: &[Sample]) -> Self {
        let m = |f: &dyn Fn(&Sample) -> Duration| {
            median(&samples.iter().map(|s| ms(f(s))).collect::<Vec<_>>())
        };
        Self {
            image_load_ms: m(&|s| s.image_load),
            preprocess_ms: m(&|s| s.timings.preprocess),
            encode_ms: m(&|s| s.timings.encode),
            prefill_ms: m(&|s| s.timings.prefill),
            decode_ms: m(&|s| s.timings.decode),
            parse_ms: m(&|s| s.timings.parse),
        }
    }

    /// The stage that takes longest, by median.
    pub fn largest(&self) -> (&'static str, f64) {
        [
            ("image_load", self.image_load_ms),
            ("preprocess", self.preprocess_ms),
            ("encode", self.encode_ms),
            ("prefill", self.prefill_ms),
            ("decode", self.decode_ms),
            ("parse", self.parse_ms),
        ]
        .into_iter()
        .fold(("none", f64::MIN), |a, b| if b.1 > a.1 { b } else { a })
    }
}

/// A frame's work split as a peer itself reports it (its log, or the timing hooks of
/// scripts/bench_transformers.py), medians over its runs.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct PeerStages {
    /// Vision encode of the whole frame, every image chunk (mtmd encodes each chunk; litevla
    /// encodes once and feeds both chunks).
    pub encode_ms: f64,
    pub encode_chunks: usize,
    /// The prompt's pass through the language model, without the encodes.
    pub prefill_ms: f64,
    /// One generated token's forward pass, after the first; None when the peer generated at
    /// most one token (nothing to time), so no ratio is made of it.
    pub decode_ms_per_token: Option<f64>,
}

impl PeerStages {
    /// Field-wise medians of `runs` (None when there are none).
    pub fn median_of(runs: &[PeerStages]) -> Option<Self> {
        let m = |f: fn(&PeerStages) -> f64| median(&runs.iter().map(f).collect::<Vec<_>>());
        (!runs.is_empty()).then(|| Self {
            encode_ms: m(|r| r.encode_ms),
            encode_chunks: runs[0].encode_chunks,
            prefill_ms: m(|r| r.prefill_ms),
            decode_ms_per_token: {
                let known: Vec<f64> = runs.iter().filter_map(|r| r.decode_ms_per_token).collect();
                (!known.is_empty()).then(|| median(&known))
            },
        })
    }
}

/// A peer measured in the same run on the same frame.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PeerResult {
    pub name: String,
    /// Median milliseconds per frame (what `note` says it covers).
    pub median_ms: Option<f64>,
    /// ours / peer, by median.
    pub ratio: Option<f64>,
    pub runs_ms: Vec<f64>,
    /// The peer's own stage split, when it reports one.
    pub stages: Option<PeerStages>,
    /// ours / peer per stage: encode (whole frame), prefill, decode per token.
    pub stage_ratios: Option<StageRatios>,
    pub build: Option<String>,
    pub note: String,
}

/// ours / peer for each stage [`PeerStages`] holds.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct StageRatios {
    pub encode: f64,
    pub prefill: f64,
    /// None when the peer's decode per token is unknown.
    pub decode_per_token: Option<f64>,
}

/// One peer's measurement: end-to-end milliseconds per run and, when it reports them, its
/// stage split per run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PeerRuns {
    pub runs_ms: Vec<f64>,
    pub stages: Vec<PeerStages>,
    /// How the peer was built, in its own words (stock: `--version` and its CMake cache; the torch and
    /// transformers versions and torch's CPU capability).
    pub build: Option<String>,
}

/// What was measured, and how.
#[derive(Debug, Clone, Serialize)]
pub struct RunInfo {
    pub model: String,
    pub mmproj: Option<String>,
    pub engine: &'static str,
    pub threads: usize,
    pub warmup: usize,
    pub instruction: String,
    pub frames: Vec<String>,
    /// libgomp's wait policy (read at process start): spinning OpenMP threads collapse on an
    /// oversubscribed CPU, so the figure depends on it (docs/runtime.md).
    pub omp_wait_policy: Option<String>,
    /// The CPU, and the ISA this binary was built for (ours vs a peer's flags decide a ratio).
    pub build: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    #[serde(flatten)]
    pub info: RunInfo,
    pub end_to_end: Summary,
    pub stages: StageMedians,
    pub largest_stage: String,
    pub tokens_mean: f64,
    pub refused: usize,
    pub runs_ms: Vec<f64>,
    pub peers: Vec<PeerResult>,
}

/// `warmup` unmeasured then `runs` measured frames, cycling through `frames`, each read and
/// decoded from disk inside the measurement.
pub fn measure(
    policy: &mut dyn Policy,
    frames: &[PathBuf],
    instruction: &str,
    warmup: usize,
    runs: usize,
    progress: &ProgressBar,
) -> Result<Vec<Sample>> {
    if frames.is_empty() || runs == 0 {
        return Err(Error::Invalid(
            "bench needs at least one frame and one run".into(),
        ));
    }
    progress.set_length((warmup + runs) as u64);
    let mut out = Vec::with_capacity(runs);
    for i in 0..warmup + runs {
        let t0 = Instant::now();
        let frame = crate::model::image::load_frame(&frames[i % frames.len()])?;
        let image_load = t0.elapsed();
        let d = policy.act(&frame, instruction)?;
        let total = t0.elapsed();
        if i >= warmup {
            out.push(Sample {
                total,
                image_load,
                timings: d.timings,
                tokens: d.tokens.len(),
                refused: d.refused.is_some(),
            });
        }
        progress.inc(1);
    }
    Ok(out)
}

/// `a` and `b` measured in four blocks of a quarter of `runs` each, A B B A, each after its
/// warmup: both see the same drift of a shared machine.
pub fn measure_alternating(
    (a, b): (&mut dyn Policy, &mut dyn Policy),
    frames: &[PathBuf],
    instruction: &str,
    (warmup, runs): (usize, usize),
    progress: &ProgressBar,
) -> Result<(Vec<Sample>, Vec<Sample>)> {
    let quarter = runs.div_ceil(4).max(1);
    let hidden = ProgressBar::hidden();
    let (mut sa, mut sb) = (Vec::new(), Vec::new());
    progress.set_length(4 * quarter as u64);
    for block in 0..4 {
        let w = if block < 2 { warmup } else { 0 };
        let (policy, out): (&mut dyn Policy, _) = match block {
            0 | 3 => (&mut *a, &mut sa),
            _ => (&mut *b, &mut sb),
        };
        out.extend(measure(policy, frames, instruction, w, quarter, &hidden)?);
        progress.inc(quarter as u64);
    }
    Ok((sa, sb))
}

impl PeerRuns {
    /// A policy measured in this process, as a peer: its runs and their stage split (one
    /// encode per frame).
    pub fn of_samples(samples: &[Sample]) -> Self {
        Self {
            runs_ms: samples.iter().map(|s| ms(s.total)).collect(),
            stages: samples
                .iter()
                .map(|s| PeerStages {
                    encode_ms: ms(s.timings.encode),
                    encode_chunks: 1,
                    prefill_ms: ms(s.timings.prefill),
                    decode_ms_per_token: (s.tokens > 1)
                        .then(|| ms(s.timings.decode) / (s.tokens - 1) as f64),
                })
                .collect(),
            build: None,
        }
    }
}

impl Report {
    pub fn new(info: RunInfo, samples: &[Sample]) -> Result<Self> {
        let runs_ms: Vec<f64> = samples.iter().map(|s| ms(s.total)).collect();
        let stages = StageMedians::of(samples);
        Ok(Self {
            info,
            end_to_end: Summary::of(&runs_ms)?,
            largest_stage: stages.largest().0.to_string(),
            stages,
            tokens_mean: samples.iter().map(|s| s.tokens as f64).sum::<f64>()
                / samples.len() as f64,
            refused: samples.iter().filter(|s| s.refused).count(),
            runs_ms,
            peers: Vec::new(),
        })
    }

    /// Our decode per generated token after the first (the engine's decode stage runs one
    /// forward pass per token after the prefill's).
    pub fn decode_ms_per_token(&self) -> f64 {
        self.stages.decode_ms / (self.tokens_mean - 1.0).max(1.0)
    }

    /// Lists a peer that was not measured, with why.
    pub fn skip_peer(&mut self, name: &str, why: String) {
        self.add_peer(name, PeerRuns::default(), why);
    }

    /// Adds a peer, with ours / peer by median, end to end and per stage.
    pub fn add_peer(&mut self, name: &str, runs: PeerRuns, note: String) {
        let med = (!runs.runs_ms.is_empty()).then(|| median(&runs.runs_ms));
        let ours = self.end_to_end.p50_ms;
        let stages = PeerStages::median_of(&runs.stages);
        let stage_ratios = stages.map(|p| StageRatios {
            encode: self.stages.encode_ms / p.encode_ms,
            prefill: self.stages.prefill_ms / p.prefill_ms,
            decode_per_token: p
                .decode_ms_per_token
                .map(|d| self.decode_ms_per_token() / d),
        });
        self.peers.push(PeerResult {
            name: name.to_string(),
            median_ms: med,
            ratio: med.map(|m| ours / m),
            runs_ms: runs.runs_ms,
            stages,
            stage_ratios,
            build: runs.build,
            note,
        });
    }

    /// The printed table.
    pub fn table(&self) -> String {
        let e = &self.end_to_end;
        let st = &self.stages;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{} ({}, {} threads, OMP_WAIT_POLICY {}), end to end per frame incl. image decode:",
            self.info.model,
            self.info.engine,
            self.info.threads,
            self.info.omp_wait_policy.as_deref().unwrap_or("unset")
        );
        let _ = writeln!(s, "build: {}", self.info.build);
        let _ = writeln!(
            s,
            "| runs | mean ms | std ms | min ms | max ms | Hz | p50 ms | p95 ms | p99 ms |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
        let _ = writeln!(
            s,
            "| {} | {:.1} | {:.2} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} | {:.1} |",
            e.runs, e.mean_ms, e.std_ms, e.min_ms, e.max_ms, e.hz, e.p50_ms, e.p95_ms, e.p99_ms
        );
        let _ = writeln!(
            s,
            "stage medians (ms): image load {:.1}, preprocess {:.1}, encode {:.1}, prefill {:.1}, decode {:.1} ({:.1} tokens), parse {:.3}; largest: {}",
            st.image_load_ms, st.preprocess_ms, st.encode_ms, st.prefill_ms, st.decode_ms, self.tokens_mean, st.parse_ms, self.largest_stage
        );
        if self.refused > 0 {
            let _ = writeln!(s, "refused: {} of {} decisions", self.refused, e.runs);
        }
        for p in &self.peers {
            match (p.median_ms, p.ratio) {
                (Some(m), Some(r)) => {
                    let _ = writeln!(
                        s,
                        "peer {}: median {m:.1} ms over {} runs; ours / peer = {r:.2}x ({})",
                        p.name,
                        p.runs_ms.len(),
                        p.note
                    );
                    if let (Some(ps), Some(sr)) = (p.stages, p.stage_ratios) {
                        let _ = writeln!(
                            s,
                            "  its stages (ms): encode {:.1} ({} chunks, {:.1} per chunk), prefill {:.1}, decode {} per token; ours / peer: encode {:.2}x, prefill {:.2}x, decode {}",
                            ps.encode_ms,
                            ps.encode_chunks,
                            ps.encode_ms / ps.encode_chunks.max(1) as f64,
                            ps.prefill_ms,
                            ps.decode_ms_per_token
                                .map_or("n/a (one token)".into(), |d| format!("{d:.2}")),
                            sr.encode,
                            sr.prefill,
                            sr.decode_per_token
                                .map_or("n/a".into(), |r| format!("{r:.2}x")),
                        );
                    }
                    if let Some(b) = &p.build {
                        let _ = writeln!(s, "  its build: {b}");
                    }
                }
                _ => {
                    let _ = writeln!(s, "peer {}: skipped ({})", p.name, p.note);
                }
            }
        }
        s
    }
}

/// A histogram of the end-to-end latencies, 30 equal bins from the fastest to the slowest run,
/// with the median and p99 marked.
pub fn histogram_svg(runs_ms: &[f64], title: &str) -> Result<String> {
    const BINS: usize = 30;
    let s = Summary::of(runs_ms)?;
    let width = ((s.max_ms - s.min_ms) / BINS as f64).max(1e-3);
    let mut counts = vec![0u64; BINS];
    for &x in runs_ms {
        counts[(((x - s.min_ms) / width) as usize).min(BINS - 1)] += 1;
    }
    crate::report::chart::histogram(&crate::report::Histogram {
        title: title.into(),
        x: crate::report::Axis::new("end-to-end ms per frame"),
        lo: s.min_ms,
        width,
        series: vec![(format!("{} runs", runs_ms.len()), counts)],
        marks: vec![
            (format!("p50 {:.1} ms", s.p50_ms), s.p50_ms),
            (format!("p99 {:.1} ms", s.p99_ms), s.p99_ms),
        ],
    })
}

/// The bench's HTML page: the latency in one sentence (beside the paper's), the summary, the
/// histogram, and `details` (the full text table) as given.
pub fn page(title: &str, runs_ms: &[f64], details: Option<&str>) -> Result<crate::report::Page> {
    let s = Summary::of(runs_ms)?;
    let mut page = crate::report::Page::new(title);
    page.verdict(
        crate::report::Tone::Info,
        format!(
            "median {:.1} ms per frame (p99 {:.1} ms, p99/p50 {:.3}), {:.1} Hz over {} runs; the paper's Orin figure is 150.5 ms mean, 6.6 Hz",
            s.p50_ms,
            s.p99_ms,
            s.p99_ms / s.p50_ms,
            s.hz,
            s.runs
        ),
    );
    let f = |v: f64| format!("{v:.2}");
    page.table(
        &[
            "runs", "mean ms", "std ms", "min ms", "p50 ms", "p95 ms", "p99 ms", "max ms", "Hz",
        ],
        &[vec![
            s.runs.to_string(),
            f(s.mean_ms),
            f(s.std_ms),
            f(s.min_ms),
            f(s.p50_ms),
            f(s.p95_ms),
            f(s.p99_ms),
            f(s.max_ms),
            format!("{:.2}", s.hz),
        ]],
    );
    page.chart(
        &histogram_svg(runs_ms, title)?,
        "Frames by end-to-end latency (read, decode, encode, prefill, decode tokens).",
    );
    if let Some(d) = details {
        page.section("Details");
        page.code(d);
    }
    Ok(page)
}

/// The work every peer repeats: the same frame file, instruction, answer length and threads.
pub struct PeerWork<'a> {
    pub frame: &'a Path,
    pub instruction: &'a str,
    pub tokens: usize,
    pub threads: usize,
    pub runs: usize,
}

/// Stock `llama-mtmd-cli` on the same pair. Each run's figure is what the CLI itself reports
/// for the work (prompt eval incl. image encodes + token eval), i.e. without process start and
/// model load.
pub struct MtmdCliPeer<'a> {
    pub binary: &'a Path,
    pub text: &'a Path,
    pub mmproj: &'a Path,
    pub n_ctx: u32,
    pub no_repack: bool,
}

impl MtmdCliPeer<'_> {
    pub fn run(&self, work: &PeerWork<'_>) -> Result<PeerRuns> {
        let mut runs = PeerRuns::default();
        for _ in 0..work.runs {
            let r = self.run_once(work)?;
            runs.runs_ms.push(r.total_ms);
            runs.stages.push(r.stages);
        }
        runs.build = stock_build(self.binary);
        Ok(runs)
    }

    fn run_once(&self, w: &PeerWork<'_>) -> Result<MtmdCliRun> {
        let mut cmd = Command::new(self.binary);
        cmd.arg("-m")
            .arg(self.text)
            .arg("--mmproj")
            .arg(self.mmproj);
        cmd.arg("--image").arg(w.frame).arg("-p").arg(w.instruction);
        cmd.args(["-n", &w.tokens.to_string(), "--temp", "0"]);
        cmd.args(["-t", &w.threads.to_string(), "-c", &self.n_ctx.to_string()]);
        // -lv 4 prints the encode timings; no warmup pass (it is not per-frame work).
        cmd.args(["--no-warmup", "-lv", "4"]);
        if self.no_repack {
            cmd.arg("--no-repack");
        }
        let log = run_logged(cmd, self.binary)?.log();
        parse_mtmd_cli(&log).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: no timing lines in its log",
                self.binary.display()
            ))
        })
    }
}

/// One stock-CLI run, from its log.
#[derive(Debug, Clone, PartialEq)]
pub struct MtmdCliRun {
    /// `prompt eval time` + `eval time` (model load and process start excluded).
    pub total_ms: f64,
    pub stages: PeerStages,
}

/// A run's figures from the CLI's `llama_perf_context_print` and mtmd's per-chunk
/// "mtmd batch encoding done in N ms". Its prompt eval clock runs across the whole prompt, so
/// it already holds the vision encodes (checked: their sum is within it); the prefill is the
/// rest. `eval time = X ms / N runs` is N one-token decodes.
pub fn parse_mtmd_cli(log: &str) -> Option<MtmdCliRun> {
    // The number after `key`, and what follows the line's next '/'.
    fn num_after<'a>(line: &'a str, key: &str) -> Option<(f64, &'a str)> {
        let rest = line[line.find(key)? + key.len()..].trim_start_matches([' ', '=']);
        let v = rest.split_whitespace().next()?.parse().ok()?;
        Some((v, &rest[rest.find('/').map_or(rest.len(), |i| i + 1)..]))
    }
    let (mut encode, mut chunks, mut prompt, mut eval) = (0.0, 0, None, None);
    for line in log.lines() {
        if let Some((v, _)) = num_after(line, "mtmd batch encoding done in") {
            encode += v;
            chunks += 1;
        } else if let Some((v, _)) = num_after(line, "prompt eval time") {
            prompt = Some(v);
        } else if let Some((v, per)) = num_after(line, " eval time") {
            // "/ N runs": no count leaves decode per token unknown (0), not the whole run.
            let n = per.split_whitespace().next().and_then(|w| w.parse().ok());
            eval = Some((v, n.unwrap_or(0.0)));
        }
    }
    let prompt: f64 = prompt?;
    // Guards the claim above against a llama.cpp that times the prompt differently.
    if encode > prompt {
        return None;
    }
    let (eval_ms, eval_n) = eval.unwrap_or((0.0, 0.0));
    Some(MtmdCliRun {
        total_ms: prompt + eval_ms,
        stages: PeerStages {
            encode_ms: encode,
            encode_chunks: chunks,
            prefill_ms: prompt - encode,
            decode_ms_per_token: (eval_n > 0.0).then(|| eval_ms / eval_n),
        },
    })
}

/// How a stock CLI was built: its `--version` lines, and the CPU settings of the CMake cache of
/// the build tree it sits in (`build/bin/X` -> `build/CMakeCache.txt`), since the CLI itself
/// never logs its ggml features. `None` when neither says anything.
pub fn stock_build(binary: &Path) -> Option<String> {
    let mut parts = Vec::new();
    if let Ok(out) = Command::new(binary).arg("--version").output() {
        let text = String::from_utf8_lossy(&out.stderr) + String::from_utf8_lossy(&out.stdout);
        parts.extend(
            text.lines()
                .filter(|l| l.starts_with("version:") || l.starts_with("built with"))
                .map(|l| l.trim().to_string()),
        );
    }
    let cache = binary.parent()?.parent()?.join("CMakeCache.txt");
    if let Ok(text) = std::fs::read_to_string(&cache) {
        let flags: Vec<String> = text
            .lines()
            .filter_map(|l| {
                let (key, value) = l.split_once(':')?;
                let value = value.split_once('=')?.1;
                // Always the switches that pick the CPU code; the ISA flags when set (with
                // GGML_NATIVE=ON they stay OFF and -march=native decides).
                const ALWAYS: [&str; 5] = [
                    "CMAKE_BUILD_TYPE",
                    "GGML_NATIVE",
                    "GGML_CPU_ALL_VARIANTS",
                    "GGML_CPU_REPACK",
                    "GGML_OPENMP",
                ];
                let isa = ["GGML_AVX", "GGML_FMA", "GGML_F16C", "GGML_AMX", "GGML_BMI2"]
                    .iter()
                    .any(|p| key.starts_with(p))
                    && value == "ON";
                (ALWAYS.contains(&key) || isa).then(|| format!("{key}={value}"))
            })
            .collect();
        parts.push(format!("{}: {}", cache.display(), flags.join(" ")));
    }
    (!parts.is_empty()).then(|| parts.join("; "))
}

/// HF transformers FP32 on a candle checkpoint via scripts/bench_transformers.py.
pub fn transformers_peer(
    python: &Path,
    script: &Path,
    checkpoint: &str,
    w: &PeerWork<'_>,
) -> Result<PeerRuns> {
    let mut cmd = Command::new(python);
    cmd.arg(script)
        .args(["--model", checkpoint, "--instruction", w.instruction])
        .arg("--image")
        .arg(w.frame)
        .args(["--max-new-tokens", &w.tokens.to_string()])
        .args(["--threads", &w.threads.to_string()])
        .args(["--runs", &w.runs.to_string()]);
    let v = run_json(cmd, script)?;
    let bad = |what: &str| Error::Invalid(format!("{}: no {what} in its output", script.display()));
    let floats = |key: &str| -> Result<Vec<f64>> {
        v[key]
            .as_array()
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .ok_or_else(|| bad(key))
    };
    let runs_ms = floats("runs_ms")?;
    let (encode, prefill, decode) = (
        floats("vision_ms")?,
        floats("prefill_ms")?,
        floats("decode_ms_per_token")?,
    );
    let chunks = v["images"].as_u64().ok_or_else(|| bad("images"))? as usize;
    let stages = (0..runs_ms.len())
        .map(|i| {
            Some(PeerStages {
                encode_ms: *encode.get(i)?,
                encode_chunks: chunks,
                prefill_ms: *prefill.get(i)?,
                // The script writes 0 when a run generated one token.
                decode_ms_per_token: decode.get(i).map(|&d| (d > 0.0).then_some(d))?,
            })
        })
        .collect::<Option<Vec<_>>>()
        .ok_or_else(|| bad("stage figures for every run"))?;
    let build = format!(
        "transformers {}, torch {}, torch CPU capability {}",
        v["transformers"].as_str().unwrap_or("?"),
        v["torch"].as_str().unwrap_or("?"),
        v["cpu_capability"].as_str().unwrap_or("?")
    );
    Ok(PeerRuns {
        runs_ms,
        stages,
        build: Some(build),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_matches_hand_computation() {
        let s = Summary::of(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(s.mean_ms, 2.5);
        assert!((s.std_ms - 1.25f64.sqrt()).abs() < 1e-12);
        assert_eq!(
            (s.min_ms, s.max_ms, s.p50_ms, s.p95_ms),
            (1.0, 4.0, 2.0, 4.0)
        );
        assert_eq!(s.hz, 400.0);
        assert!(Summary::of(&[]).is_err());
    }

    #[test]
    fn mtmd_cli_timings_are_summed_and_split() {
        let log = "mtmd batch encoding done in 1733 ms\nmtmd batch encoding done in 1572 ms\n\
            llama_perf_context_print: prompt eval time =     312.50 ms /   150 tokens\n\
            llama_perf_context_print:        eval time =      26.00 ms /     2 runs\n";
        assert_eq!(
            parse_mtmd_cli(log),
            None,
            "encodes must lie within prompt eval"
        );
        let log = log.replace("312.50", "3651.00");
        let r = parse_mtmd_cli(&log).unwrap();
        assert_eq!(r.total_ms, 3651.0 + 26.0);
        assert_eq!(
            r.stages,
            PeerStages {
                encode_ms: 3305.0,
                encode_chunks: 2,
                prefill_ms: 3651.0 - 3305.0,
                decode_ms_per_token: Some(13.0),
            }
        );
        assert_eq!(parse_mtmd_cli("nothing"), None);
    }

    #[test]
    fn an_unknown_decode_per_token_stays_out_of_the_median_and_the_ratio() {
        let run = |d| PeerStages {
            encode_ms: 10.0,
            encode_chunks: 2,
            prefill_ms: 5.0,
            decode_ms_per_token: d,
        };
        let m = PeerStages::median_of(&[run(None), run(Some(4.0)), run(Some(6.0))]).unwrap();
        assert_eq!(m.decode_ms_per_token, Some(5.0));
        assert_eq!(
            PeerStages::median_of(&[run(None)])
                .unwrap()
                .decode_ms_per_token,
            None
        );
    }

    #[test]
    fn stock_build_reads_version_and_the_cmake_cache_beside_the_binary() {
        use std::os::unix::fs::PermissionsExt;
        let tmp = tempfile::tempdir().unwrap();
        let bin = tmp.path().join("build/bin");
        std::fs::create_dir_all(&bin).unwrap();
        let cli = bin.join("llama-mtmd-cli");
        std::fs::write(
            &cli,
            "#!/bin/sh\necho 'version: 1 (abc)' >&2\necho 'built with GNU 12 for Linux x86_64' >&2\n",
        )
        .unwrap();
        std::fs::set_permissions(&cli, std::fs::Permissions::from_mode(0o755)).unwrap();
        assert_eq!(
            stock_build(&cli).unwrap(),
            "version: 1 (abc); built with GNU 12 for Linux x86_64"
        );
        std::fs::write(
            tmp.path().join("build/CMakeCache.txt"),
            "// comment\nCMAKE_BUILD_TYPE:STRING=Release\nGGML_NATIVE:BOOL=OFF\n\
             GGML_AVX2:BOOL=ON\nGGML_AVX512:BOOL=OFF\nGGML_CUDA_FA:BOOL=ON\n",
        )
        .unwrap();
        let b = stock_build(&cli).unwrap();
        assert!(
            b.ends_with("CMakeCache.txt: CMAKE_BUILD_TYPE=Release GGML_NATIVE=OFF GGML_AVX2=ON"),
            "{b}"
        );
        assert_eq!(stock_build(Path::new("/nonexistent/x")), None);
    }
}
