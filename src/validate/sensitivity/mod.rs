//! `litevla validate --sensitivity`: quantize one tensor at a time while the rest stays F32,
//! measure how far that alone moves the actions from the FP32 reference, rank the tensors, and
//! promote the most sensitive ones to more bits until a Q4_K_M export passes the gate at the
//! smallest size. The result is a `--tensor-type` overrides file `litevla export` reads.
//!
//! Every file is made by llama.cpp's own quantizer from the F32 GGUF pair, as `litevla export`
//! makes its files, so the recommended pair is byte for byte what the export command writes.
//! llama.cpp honours `--tensor-type` only when the file's ftype is a quantized one (with an F32
//! or F16 ftype the default type is not quantized and overrides are skipped), and the first
//! matching pattern wins; so "this tensor at TYPE, the rest F32" is ftype Q4_K_M with the
//! overrides `^tensor$=TYPE` then `.*=f32`.

mod report;

pub use report::{reproduce_command, write_sensitivity};

use super::fidelity::position_kl;
use super::{
    drift, each_frame, open_checked, quality, run_policies, verdict, Quality, Thresholds, ValFrame,
};
use crate::action::{ActionCodec, ActionContract, DIMS};
use crate::data::Split;
use crate::export::quantize::{bits_per_weight, quantize, type_name, Importance, TensorOverride};
use crate::export::{quantizable, tensor_types};
use crate::policy::{Decision, Policy};
use crate::runtime::{EngineOptions, ImageEmbeddingCache, LlamaPolicy, PolicySpec, ReleaseGate};
use crate::{Error, Result};
use candle_core::quantized::GgmlDType;
use indicatif::ProgressBar;
use llama_cpp_sys_2 as sys;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub struct SensitivityOptions {
    pub reference: PolicySpec,
    /// The F32 GGUF pair of the same model: the quantizer's input.
    pub f32_text: PathBuf,
    pub f32_mmproj: PathBuf,
    /// Every tensor's type in the sweep and in the base the promotions start from (a
    /// `--tensor-type` name). None: what llama.cpp's Q4_K_M mixture gives each tensor.
    pub group_type: Option<String>,
    pub group_by: GroupBy,
    pub thresholds: Thresholds,
    pub engine: EngineOptions,
    /// Report folder; the recommended pair is written here too.
    pub out: PathBuf,
    /// An importance matrix for every quantizer run (`--imatrix`): the sweep then ranks tensors
    /// as the calibrated export quantizes them.
    pub imatrix: Option<Importance>,
}

/// What the sweep quantizes at a time: one tensor (285 groups on SmolVLM-256M, one quantized
/// file and one pass over the frames each), or one layer's tensors together (45 there), which
/// ranks layers instead of tensors for a sixth of the cost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum GroupBy {
    #[default]
    Tensor,
    Layer,
}

impl GroupBy {
    /// The group a tensor belongs to: itself without `.weight`, or with `Layer` its block
    /// (`blk.3`, `v.blk.0`); tensors outside the blocks (embeddings, output, projector) are
    /// groups of their own either way.
    pub fn key(self, tensor: &str) -> String {
        let stem = tensor.strip_suffix(".weight").unwrap_or(tensor);
        if self == GroupBy::Layer {
            let parts: Vec<&str> = stem.split('.').collect();
            if let Some(i) = parts.iter().position(|p| *p == "blk") {
                if parts.len() > i + 2 && parts[i + 1].parse::<usize>().is_ok() {
                    return parts[..i + 2].join(".");
                }
            }
        }
        stem.to_string()
    }

    /// The groups, for titles: "tensors" or "layers".
    pub fn plural(self) -> &'static str {
        match self {
            GroupBy::Tensor => "tensors",
            GroupBy::Layer => "layers",
        }
    }

    /// The heading of the ranked table.
    fn heading(self) -> &'static str {
        match self {
            GroupBy::Tensor => "Tensors, most sensitive first",
            GroupBy::Layer => "Layers, most sensitive first",
        }
    }
}

/// Which file of the pair a tensor lives in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Part {
    Text,
    Mmproj,
}

/// What a candidate's actions did against the reference's, in brief.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Moved {
    /// Fraction of frames whose action tokens differ from the reference's.
    pub disagreement: f64,
    /// p99 absolute difference per dimension (`Action::NAMES` order), physical units.
    pub p99_abs: [f64; DIMS],
    /// Mean distance in codec steps, summed over the dimensions (breaks ranking ties).
    pub mean_bins: f64,
    /// Mean KL divergence (nats) of the candidate's distribution over the codec's allowed
    /// tokens from the F32 pair's, per answer step at which the candidate had answered as the
    /// reference so far: how far it moved below the decision boundary (ranks what flips no
    /// frame). 0 in reports written before it was measured.
    #[serde(default)]
    pub mean_kl: f64,
    pub refusals: usize,
}

/// One tensor of a group, at its type in the sweep (the base file's type for it, after
/// llama.cpp's shape fallbacks).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Member {
    pub tensor: String,
    pub ggml_type: String,
}

/// One tensor, or one layer's tensors, quantized alone.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Group {
    /// The tensor's GGUF name without `.weight` (`blk.3.attn_v`, `v.blk.0.ffn_down`,
    /// `mm.model.fc`), or the layer's (`blk.3`, `v.blk.0`).
    pub group: String,
    pub part: Part,
    /// In the source file's order; one with `--group-by tensor`.
    pub tensors: Vec<Member>,
    /// Bytes its file shrinks by against F32.
    pub bytes_saved: u64,
    pub moved: Moved,
}

impl Group {
    /// `q4_k`, or for a mixed layer each type with its count (`q5_0 x5, q6_k x2`).
    pub fn types(&self) -> String {
        let mut counts: Vec<(&str, usize)> = Vec::new();
        for m in &self.tensors {
            match counts.iter_mut().find(|(t, _)| *t == m.ggml_type) {
                Some((_, n)) => *n += 1,
                None => counts.push((&m.ggml_type, 1)),
            }
        }
        if let [(t, _)] = counts[..] {
            return t.to_string();
        }
        counts.sort();
        let parts: Vec<String> = counts.iter().map(|(t, n)| format!("{t} x{n}")).collect();
        parts.join(", ")
    }
}

/// One GGUF pair judged against the reference.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Candidate {
    pub name: String,
    pub text_bytes: u64,
    pub mmproj_bytes: u64,
    /// The `--tensor-type` overrides it was made with (ftype Q4_K_M), first match wins.
    pub overrides: Vec<String>,
    pub moved: Moved,
    pub pass: bool,
    pub failures: Vec<String>,
}

impl Candidate {
    pub fn bytes(&self) -> u64 {
        self.text_bytes + self.mmproj_bytes
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sensitivity {
    pub tool_version: String,
    pub reference: String,
    pub f32_text: String,
    pub f32_mmproj: String,
    pub data: String,
    pub split: String,
    pub frames: usize,
    pub thresholds: Thresholds,
    /// `q4_k_m` (each tensor's type in llama.cpp's Q4_K_M mixture) or the `--type` asked.
    pub group_type: String,
    pub group_by: GroupBy,
    /// Most sensitive first: disagreement, then mean distance in codec steps, then mean KL of
    /// the action tokens, then the smaller tensor (the cheaper promotion).
    pub groups: Vec<Group>,
    /// F32, Q8_0, Q4_K_M (both files of each made by the quantizer), and the base of the
    /// promotions when `--type` is given.
    pub files: Vec<Candidate>,
    /// Every promotion the search tried, in order.
    pub search: Vec<Candidate>,
    /// The smallest passing candidate (the base itself when it passes); None: none passed.
    pub recommended: Option<Candidate>,
    /// The recommended pair as written into the report folder.
    pub outputs: Vec<String>,
    /// The importance matrix every text quantizer run used (`--imatrix`, as given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imatrix: Option<String>,
}

/// The reference's decisions (one pass, shared by every candidate) and how to judge others.
struct Judge<'a> {
    frames: &'a [ValFrame],
    reference: Vec<Decision>,
    /// The F32 pair's allowed-token logits along the reference's answers, by frame and step:
    /// what each candidate's own are compared with.
    baseline: Vec<Vec<Vec<f32>>>,
    reference_quality: Quality,
    contract: ActionContract,
    codec: Box<dyn ActionCodec + Send + Sync>,
    opts: &'a SensitivityOptions,
    /// The frames' image embeddings by mmproj bytes: every candidate whose mmproj another
    /// already used (the text groups keep the F32 file; a search file that promotes only text
    /// tensors writes the base's mmproj again) reuses them instead of encoding each frame anew.
    images: ImageEmbeddingCache,
}

impl<'a> Judge<'a> {
    fn new(opts: &'a SensitivityOptions, frames: &'a [ValFrame]) -> Result<Self> {
        let (mut p, contract) = open_checked(&opts.reference, None)?;
        let codec = contract.codec()?;
        let name = opts.reference.model.as_str();
        let reference = run_policies(
            &mut [(name, p.as_mut() as &mut dyn Policy)],
            frames,
            &ProgressBar::hidden(),
        )?
        .remove(0);
        let reference_quality = quality(name, &reference, frames, codec.as_ref());
        // The user's F32 pair is checked against its export manifest, as every loaded pair is;
        // the sweep's own files in the work folder have none.
        crate::runtime::integrity::check_pair(
            &opts.f32_text,
            &opts.f32_mmproj,
            None,
            &ReleaseGate::default(),
        )?;
        let mut judge = Judge {
            frames,
            reference,
            baseline: Vec::new(),
            reference_quality,
            contract,
            codec,
            opts,
            images: ImageEmbeddingCache::new(),
        };
        let mut f32_pair = judge.open(&opts.f32_text, &opts.f32_mmproj)?;
        judge.baseline = each_frame(frames, |img, f, i| {
            f32_pair
                .forced_scores(img, &f.instruction, &judge.reference[i].tokens)
                .map_err(|e| Error::Invalid(format!("f32 on {}: {e}", f.image.display())))
        })?;
        Ok(judge)
    }

    fn open(&self, text: &Path, mmproj: &Path) -> Result<LlamaPolicy> {
        let engine = EngineOptions {
            image_embeddings: Some(self.images.clone()),
            ..self.opts.engine.clone()
        };
        LlamaPolicy::open(text, mmproj, Some(&self.contract), &engine)
            .map_err(|e| Error::Invalid(format!("loading {}: {e}", text.display())))
    }

    /// Mean KL(F32 || candidate) over the allowed tokens, at each step where the candidate's
    /// answer so far is the reference's (after a first different token the two read different
    /// prompts, and the flip is counted by the disagreement instead).
    fn answer_kl(&self, decisions: &[Decision], scores: &[Vec<Vec<f32>>]) -> f64 {
        let (mut sum, mut n) = (0.0, 0usize);
        for ((d, s), (r, b)) in decisions
            .iter()
            .zip(scores)
            .zip(self.reference.iter().zip(&self.baseline))
        {
            for (i, (base, cand)) in b.iter().zip(s).enumerate() {
                if d.tokens.get(..i) != r.tokens.get(..i) {
                    break;
                }
                sum += position_kl(base, cand).0;
                n += 1;
            }
        }
        if n == 0 {
            0.0
        } else {
            sum / n as f64
        }
    }

    fn moved(&self, name: &str, text: &Path, mmproj: &Path) -> Result<(Moved, Vec<String>)> {
        let mut p = self.open(text, mmproj)?;
        let (decisions, scores): (Vec<Decision>, Vec<_>) = each_frame(self.frames, |img, f, _| {
            p.act_scored(img, &f.instruction)
                .map_err(|e| Error::Invalid(format!("{name} on {}: {e}", f.image.display())))
        })?
        .into_iter()
        .unzip();
        let codec = self.codec.as_ref();
        let d = drift(("reference", &self.reference), (name, &decisions), codec);
        let q = quality(name, &decisions, self.frames, codec);
        let v = verdict(&d, &self.reference_quality, &q, &self.opts.thresholds);
        let moved = Moved {
            disagreement: 1.0 - d.token_agreement,
            p99_abs: std::array::from_fn(|i| d.dims[i].p99_abs),
            mean_bins: d.dims.iter().map(|x| x.mean_bins).sum(),
            mean_kl: self.answer_kl(&decisions, &scores),
            refusals: q.refusals,
        };
        Ok((moved, v.failures))
    }

    fn candidate(
        &self,
        name: &str,
        (text, mmproj): (&Path, &Path),
        overrides: &[TensorOverride],
    ) -> Result<Candidate> {
        let (moved, failures) = self.moved(name, text, mmproj)?;
        Ok(Candidate {
            name: name.into(),
            text_bytes: file_len(text)?,
            mmproj_bytes: file_len(mmproj)?,
            overrides: overrides.iter().map(TensorOverride::spec).collect(),
            moved,
            pass: failures.is_empty(),
            failures,
        })
    }
}

fn file_len(p: &Path) -> Result<u64> {
    Ok(std::fs::metadata(p).map_err(|e| Error::io(p, e))?.len())
}

/// The smallest `k` in 1..=n with `pass(k)`, assuming that once `k` passes every larger `k`
/// does (more tensors at more bits): doubling, then bisection, O(log n) evaluations.
fn smallest_passing(
    n: usize,
    mut pass: impl FnMut(usize) -> Result<bool>,
) -> Result<Option<usize>> {
    let (mut fail, mut k) = (0, 1);
    let mut ok = loop {
        if k > n {
            return Ok(None);
        }
        if pass(k)? {
            break k;
        }
        fail = k;
        k = if k == n { n + 1 } else { (2 * k).min(n) };
    };
    while ok - fail > 1 {
        let mid = fail + (ok - fail) / 2;
        if pass(mid)? {
            ok = mid;
        } else {
            fail = mid;
        }
    }
    Ok(Some(ok))
}

/// Most sensitive first: disagreement, then mean distance in codec steps, then mean KL of the
/// action tokens; equally sensitive, the cheaper promotion (the smaller tensor) first.
fn rank(groups: &mut [Group]) {
    groups.sort_by(|a, b| {
        b.moved
            .disagreement
            .total_cmp(&a.moved.disagreement)
            .then(b.moved.mean_bins.total_cmp(&a.moved.mean_bins))
            .then(b.moved.mean_kl.total_cmp(&a.moved.mean_kl))
            .then(a.bytes_saved.cmp(&b.bytes_saved))
            .then(a.group.cmp(&b.group))
    });
}

fn parse_type(name: &str) -> Result<GgmlDType> {
    Ok(format!(".*={name}").parse::<TensorOverride>()?.dtype())
}

/// Runs the sweep and the promotion search; writes the recommended pair into `opts.out`.
pub fn sensitivity(
    opts: &SensitivityOptions,
    frames: &[ValFrame],
    data: (&str, Split),
    bar: &ProgressBar,
) -> Result<Sensitivity> {
    std::fs::create_dir_all(&opts.out).map_err(|e| Error::io(&opts.out, e))?;
    let work = opts.out.join("work");
    std::fs::create_dir_all(&work).map_err(|e| Error::io(&work, e))?;
    // The sweep quantizes one file per tensor and each run warns once per overridden tensor
    // (overrides it asked for): llama.cpp's log is cut to errors meanwhile.
    let r =
        crate::llama_backend::with_llama_log_errors_only(|| sweep(opts, frames, data, &work, bar));
    let _ = std::fs::remove_dir_all(&work);
    r
}

fn sweep(
    opts: &SensitivityOptions,
    frames: &[ValFrame],
    data: (&str, Split),
    work: &Path,
    bar: &ProgressBar,
) -> Result<Sensitivity> {
    let threads = opts.engine.threads() as i32;
    let f32_pair = (opts.f32_text.as_path(), opts.f32_mmproj.as_path());
    let src = |p: Part| match p {
        Part::Text => f32_pair.0,
        Part::Mmproj => f32_pair.1,
    };
    // One imatrix serves both files (looked up by tensor name).
    let imatrix = opts.imatrix.as_ref();
    // Quantizes both files of the pair into `dir/stem*.gguf`.
    let make = |stem: &str, ftype: sys::llama_ftype, ov: &[TensorOverride]| -> Result<_> {
        let text = work.join(format!("{stem}.gguf"));
        let mmproj = work.join(format!("mmproj-{stem}.gguf"));
        quantize(f32_pair.0, &text, ftype, ov, imatrix, threads)?;
        quantize(f32_pair.1, &mmproj, ftype, ov, imatrix, threads)?;
        Ok((text, mmproj))
    };
    let q4km = sys::LLAMA_FTYPE_MOSTLY_Q4_K_M;
    let base_overrides: Vec<TensorOverride> = match &opts.group_type {
        Some(t) => vec![format!(".*={t}").parse()?],
        None => Vec::new(),
    };

    bar.set_length(0);
    bar.set_message("reference");
    let judge = Judge::new(opts, frames)?;
    let mut files = Vec::new();
    bar.set_message("f32 / q8_0 / q4_k_m");
    files.push(judge.candidate("f32", f32_pair, &[])?);
    for (name, ftype) in [("q8_0", sys::LLAMA_FTYPE_MOSTLY_Q8_0), ("q4_k_m", q4km)] {
        let (t, m) = make(name, ftype, &[])?;
        files.push(judge.candidate(name, (&t, &m), &[])?);
    }
    let base_stem = match &opts.group_type {
        Some(t) => {
            let (t_, m) = make("base", q4km, &base_overrides)?;
            files.push(judge.candidate(&format!("all {t}"), (&t_, &m), &base_overrides)?);
            "base"
        }
        None => "q4_k_m",
    };
    let base = files.last().expect("base").clone();

    // The groups: every tensor the quantizer may change, at its type in the base file, alone
    // or with the rest of its layer.
    let mut groups: Vec<(Part, String, Vec<Member>)> = Vec::new();
    for part in [Part::Text, Part::Mmproj] {
        let base_file = match part {
            Part::Text => work.join(format!("{base_stem}.gguf")),
            Part::Mmproj => work.join(format!("mmproj-{base_stem}.gguf")),
        };
        let base_types = tensor_types(&base_file)?;
        for (name, (_, ndims)) in tensor_types(src(part))? {
            let (ty, _) = base_types.get(&name).ok_or_else(|| Error::Tensor {
                path: base_file.display().to_string(),
                name: name.clone(),
                msg: "missing from the quantized file".into(),
            })?;
            if !quantizable(&name, ndims) || *ty == GgmlDType::F32 {
                continue;
            }
            let ggml_type = type_name(*ty).ok_or_else(|| Error::Tensor {
                path: base_file.display().to_string(),
                name: name.clone(),
                msg: format!("type {ty:?} in the base file has no --tensor-type name"),
            })?;
            let key = opts.group_by.key(&name);
            let member = Member {
                tensor: name,
                ggml_type: ggml_type.into(),
            };
            match groups.iter_mut().find(|(p, k, _)| *p == part && *k == key) {
                Some((_, _, members)) => members.push(member),
                None => groups.push((part, key, vec![member])),
            }
        }
    }
    bar.set_length(groups.len() as u64);
    bar.set_position(0);
    let mut rows = Vec::new();
    for (part, group, tensors) in groups {
        bar.set_message(group.clone());
        let mut ov = tensors
            .iter()
            .map(|m| TensorOverride::exact(&m.tensor, &m.ggml_type))
            .collect::<Result<Vec<_>>>()?;
        ov.push(".*=f32".parse()?);
        let one = work.join(format!(
            "group-{}",
            src(part).file_name().unwrap_or_default().to_string_lossy()
        ));
        quantize(src(part), &one, q4km, &ov, imatrix, threads)?;
        let pair = match part {
            Part::Text => (one.as_path(), f32_pair.1),
            Part::Mmproj => (f32_pair.0, one.as_path()),
        };
        let (moved, _) = judge.moved(&group, pair.0, pair.1)?;
        let bytes_saved = file_len(src(part))?.saturating_sub(file_len(&one)?);
        let _ = std::fs::remove_file(&one);
        // Off a terminal, where the bar draws nothing: a line per group shows a long sweep's
        // findings in a log as they come.
        crate::progress::note(format_args!(
            "sensitivity {}/{}: {group} {:.1} % of frames moved, mean KL {:.3e}",
            bar.position() + 1,
            bar.length().unwrap_or(0),
            100.0 * moved.disagreement,
            moved.mean_kl
        ));
        rows.push(Group {
            group,
            part,
            tensors,
            bytes_saved,
            moved,
        });
        bar.inc(1);
    }
    rank(&mut rows);

    // Promotions: the most sensitive groups' tensors to q8_0 (those below it), then, if all of
    // them at q8_0 still fail, to f16 on top of that. The Q4_K_M mixture picks attn_v and
    // ffn_down types by counting the tensors of that kind it decides itself, so an override on
    // one shifts the others; pinning those at their base type keeps the rest of the file as it
    // was.
    let pins: Vec<&Member> = rows
        .iter()
        .flat_map(|g| &g.tensors)
        .filter(|m| {
            base_overrides.is_empty()
                && (m.tensor.contains("attn_v.") || m.tensor.contains("ffn_down."))
        })
        .collect();
    let bits = |ty: &str| parse_type(ty).map(bits_per_weight).unwrap_or(0.0);
    let mut search = Vec::new();
    let mut recommended = base.pass.then(|| base.clone());
    let mut fixed: Vec<&Group> = Vec::new();
    for target in ["q8_0", "f16"] {
        if recommended.is_some() {
            break;
        }
        let target_bits = bits(target);
        let ladder: Vec<&Group> = rows
            .iter()
            .filter(|g| g.tensors.iter().any(|m| bits(&m.ggml_type) < target_bits))
            .collect();
        // The top `k` groups' tensors below `target` at `target`, the tensors an earlier
        // ladder promoted at its type, the pins, the base; and the names of the tensors moved
        // off their base type.
        let config = |k: usize| -> Result<(Vec<TensorOverride>, Vec<&str>)> {
            let mut ov = Vec::new();
            let mut moved: Vec<&str> = Vec::new();
            let promotions = ladder[..k]
                .iter()
                .map(|g| (g, target))
                .chain(fixed.iter().map(|g| (g, "q8_0")));
            for (g, to) in promotions {
                for m in &g.tensors {
                    if bits(&m.ggml_type) < bits(to) && !moved.contains(&m.tensor.as_str()) {
                        ov.push(TensorOverride::exact(&m.tensor, to)?);
                        moved.push(&m.tensor);
                    }
                }
            }
            for m in pins.iter().filter(|m| !moved.contains(&m.tensor.as_str())) {
                ov.push(TensorOverride::exact(&m.tensor, &m.ggml_type)?);
            }
            ov.extend(base_overrides.iter().cloned());
            Ok((ov, moved))
        };
        let found = smallest_passing(ladder.len(), |k| {
            let name = format!("top {k} -> {target}");
            bar.set_message(name.clone());
            let (ov, moved) = config(k)?;
            let (t, m) = make("promoted", q4km, &ov)?;
            // Everything not promoted must keep its base type.
            for (part, file) in [(Part::Text, &t), (Part::Mmproj, &m)] {
                let got = tensor_types(file)?;
                for m in rows
                    .iter()
                    .filter(|g| g.part == part)
                    .flat_map(|g| &g.tensors)
                    .filter(|m| !moved.contains(&m.tensor.as_str()))
                {
                    let ty = got.get(&m.tensor).and_then(|g| type_name(g.0));
                    if ty != Some(m.ggml_type.as_str()) {
                        return Err(Error::Tensor {
                            path: file.display().to_string(),
                            name: m.tensor.clone(),
                            msg: format!(
                                "{ty:?} after promoting {moved:?}, {} in the base (llama.cpp's mixture shifted)",
                                m.ggml_type
                            ),
                        });
                    }
                }
            }
            let c = judge.candidate(&name, (&t, &m), &ov)?;
            let pass = c.pass;
            search.push(c);
            Ok(pass)
        })?;
        if let Some(k) = found {
            let name = format!("top {k} -> {target}");
            recommended = search.iter().find(|c| c.name == name).cloned();
        } else {
            fixed = ladder;
        }
    }

    let mut outputs = Vec::new();
    if let Some(r) = &recommended {
        let ov = r
            .overrides
            .iter()
            .map(|s| s.parse())
            .collect::<Result<Vec<TensorOverride>>>()?;
        let name = crate::artifact::export_name(f32_pair.0);
        for (from, to) in [
            (f32_pair.0, format!("{name}-q4_k_m.gguf")),
            (f32_pair.1, format!("mmproj-{name}-q4_k_m.gguf")),
        ] {
            let to = opts.out.join(to);
            quantize(from, &to, q4km, &ov, imatrix, threads)?;
            outputs.push(to.display().to_string());
        }
    }
    Ok(Sensitivity {
        tool_version: env!("CARGO_PKG_VERSION").into(),
        reference: opts.reference.model.clone(),
        f32_text: f32_pair.0.display().to_string(),
        f32_mmproj: f32_pair.1.display().to_string(),
        data: data.0.into(),
        split: format!("{:?}", data.1).to_lowercase(),
        frames: frames.len(),
        thresholds: opts.thresholds.clone(),
        group_type: opts.group_type.clone().unwrap_or_else(|| "q4_k_m".into()),
        group_by: opts.group_by,
        groups: rows,
        files,
        search,
        recommended,
        outputs,
        imatrix: opts.imatrix.as_ref().map(|im| im.given_as.clone()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn group(name: &str, disagreement: f64, mean_bins: f64, bytes_saved: u64) -> Group {
        scored(name, disagreement, mean_bins, 0.0, bytes_saved)
    }

    fn scored(name: &str, disagreement: f64, mean_bins: f64, kl: f64, bytes: u64) -> Group {
        Group {
            group: name.into(),
            part: Part::Text,
            tensors: vec![Member {
                tensor: format!("{name}.weight"),
                ggml_type: "q4_k".into(),
            }],
            bytes_saved: bytes,
            moved: Moved {
                disagreement,
                p99_abs: [0.0; DIMS],
                mean_bins,
                mean_kl: kl,
                refusals: 0,
            },
        }
    }

    #[test]
    fn a_layer_groups_its_blocks_tensors_and_leaves_the_rest_alone() {
        for (tensor, alone, layer) in [
            ("blk.3.attn_v.weight", "blk.3.attn_v", "blk.3"),
            ("v.blk.11.ffn_down.weight", "v.blk.11.ffn_down", "v.blk.11"),
            ("token_embd.weight", "token_embd", "token_embd"),
            ("output.weight", "output", "output"),
            ("mm.model.fc.weight", "mm.model.fc", "mm.model.fc"),
            ("blk.x.attn_q.weight", "blk.x.attn_q", "blk.x.attn_q"),
            ("blk.7", "blk.7", "blk.7"),
        ] {
            assert_eq!(GroupBy::Tensor.key(tensor), alone, "{tensor}");
            assert_eq!(GroupBy::Layer.key(tensor), layer, "{tensor}");
        }
        let mut g = group("blk.0", 0.0, 0.0, 1);
        assert_eq!(g.types(), "q4_k");
        for ty in ["q6_k", "q4_k", "q6_k"] {
            g.tensors.push(Member {
                tensor: "t".into(),
                ggml_type: ty.into(),
            });
        }
        assert_eq!(g.types(), "q4_k x2, q6_k x2");
    }

    #[test]
    fn ranking_puts_disagreement_then_distance_then_kl_then_the_cheaper_tensor_first() {
        let mut g = vec![
            group("a", 0.0, 0.0, 10),
            group("b", 0.1, 0.5, 10),
            group("c", 0.1, 2.0, 10),
            group("d", 0.5, 0.0, 10),
            group("e", 0.1, 0.5, 5),
            group("f", 0.0, 0.0, 10),
            scored("g", 0.0, 0.0, 1e-3, 20),
            scored("h", 0.0, 0.0, 2e-3, 20),
            scored("i", 0.1, 0.5, 1e-4, 20),
        ];
        rank(&mut g);
        let order: Vec<&str> = g.iter().map(|g| g.group.as_str()).collect();
        assert_eq!(order, ["d", "c", "i", "e", "b", "h", "g", "a", "f"]);
    }

    #[test]
    fn search_finds_the_smallest_passing_prefix_in_few_steps() {
        for n in [1usize, 2, 7, 64, 290] {
            for want in 1..=n {
                let mut calls = 0;
                let got = smallest_passing(n, |k| {
                    calls += 1;
                    Ok(k >= want)
                })
                .unwrap();
                assert_eq!(got, Some(want), "n {n}");
                let log = (n as f64).log2().ceil() as usize;
                assert!(calls <= 2 * log + 2, "n {n} want {want}: {calls} calls");
            }
            assert_eq!(smallest_passing(n, |_| Ok(false)).unwrap(), None);
        }
        assert_eq!(smallest_passing(0, |_| Ok(true)).unwrap(), None);
        assert!(smallest_passing(3, |_| Err(Error::Invalid("x".into()))).is_err());
    }
}
