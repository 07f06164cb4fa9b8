//! `litevla export`: checkpoint -> GGUF text model + mmproj + manifest.

use crate::export::{export, read_overrides, ExportOptions, Quant, TensorOverride};
use anyhow::Context;
use indicatif::ProgressStyle;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// HF-layout checkpoint folder (or hub repo id).
    #[arg(long)]
    pub model: PathBuf,
    /// Output folder.
    #[arg(long, default_value = "export")]
    pub out: PathBuf,
    /// Type of the text model.
    #[arg(long, value_enum)]
    pub quant: Quant,
    /// Type of the vision projector (default: f32 for an f32 export, else f16).
    #[arg(long, value_enum)]
    pub mmproj_quant: Option<Quant>,
    /// PATTERN=TYPE: tensors whose GGUF name matches the regex get TYPE (q8_0, q4_k, q6_k, f16, ...).
    #[arg(long = "tensor-type", value_parser = parse_override)]
    pub tensor_type: Vec<TensorOverride>,
    /// A file of PATTERN=TYPE lines (what `litevla validate --sensitivity` writes as
    /// overrides.txt), applied after the `--tensor-type` flags; the first match wins.
    #[arg(long)]
    pub tensor_type_file: Option<PathBuf>,
    /// Base name of the files (default: the model folder's name).
    #[arg(long)]
    pub name: Option<String>,
    /// Action contract to embed (default: action_contract.json in the model folder, if any).
    #[arg(long)]
    pub contract: Option<PathBuf>,
    /// An importance matrix for the quantizer runs (`litevla calibrate`'s output, or stock
    /// llama-imatrix's GGUF or legacy .dat); its sha256 goes into the manifest.
    #[arg(long)]
    pub imatrix: Option<PathBuf>,
    /// Quantizer threads.
    #[arg(long, default_value_t = 2)]
    pub threads: i32,
}

fn parse_override(s: &str) -> Result<TensorOverride, String> {
    s.parse().map_err(|e: crate::Error| e.to_string())
}

pub fn run(a: ExportArgs) -> anyhow::Result<ExitCode> {
    let bar = crate::progress::bar(0, "export", "tensors").with_style(
        ProgressStyle::with_template("exporting [{bar:40}] {pos}/{len} tensors {elapsed}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let mut overrides = a.tensor_type;
    if let Some(f) = &a.tensor_type_file {
        overrides.extend(read_overrides(f)?);
    }
    let imatrix = a
        .imatrix
        .as_ref()
        .map(|p| crate::calibrate::Imatrix::read(p)?.importance(p, &p.display().to_string()))
        .transpose()?;
    let opts = ExportOptions {
        model: a.model.clone(),
        out_dir: a.out,
        name: a.name,
        quant: a.quant,
        mmproj_quant: a.mmproj_quant,
        overrides,
        contract: a.contract,
        threads: a.threads,
        imatrix,
    };
    let r = export(&opts, &bar).with_context(|| format!("exporting {}", a.model.display()))?;
    bar.finish_and_clear();
    let m = &r.manifest;
    for f in [&m.text, &m.mmproj] {
        let mut counts = BTreeMap::new();
        for t in &f.tensors {
            *counts.entry(t.ggml_type.as_str()).or_insert(0usize) += 1;
        }
        println!(
            "{} ({:.1} MiB): {counts:?}",
            f.digest.path,
            f.digest.bytes as f64 / (1 << 20) as f64
        );
    }
    println!("manifest {} ({:.1}s)", r.manifest_path.display(), m.seconds);
    Ok(ExitCode::SUCCESS)
}
