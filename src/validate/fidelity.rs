//! Text fidelity of a quantized GGUF against a reference GGUF of the same model (`litevla
//! fidelity`): over every position of a prompt set, how often the top-1 token agrees and the
//! mean KL divergence KL(P_ref || P_cand), as llama.cpp's `llama-perplexity --kl-divergence`
//! defines it (tools/perplexity/perplexity.cpp `log_softmax`: full-vocabulary softmax of both,
//! terms whose reference log-probability is below -16 left out). llama.cpp stores the
//! reference log-probs as 16-bit codes; here they stay F32.

use crate::runtime::text::TextGguf;
use crate::{Error, Result};
use serde::Serialize;
use std::path::Path;

/// The prompt set: one prompt per non-empty line; `#` starts a comment line; `\n` in a line is
/// a newline.
pub fn read_prompts(path: &Path) -> Result<Vec<String>> {
    let text = crate::fsutil::read_text(path)?;
    let prompts: Vec<String> = text
        .lines()
        .map(str::trim_end)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| l.replace("\\n", "\n"))
        .collect();
    if prompts.is_empty() {
        return Err(Error::Invalid(format!("{}: no prompts", path.display())));
    }
    Ok(prompts)
}

/// One position: KL(P_ref || P_cand) and whether the two argmaxes agree.
pub fn position_kl(reference: &[f32], candidate: &[f32]) -> (f64, bool) {
    let (ref_lp, ref_top) = log_softmax(reference);
    let (cand_lp, cand_top) = log_softmax(candidate);
    let kl = ref_lp
        .iter()
        .zip(&cand_lp)
        .filter(|(&r, _)| r > -16.0)
        .map(|(&r, &c)| (r.exp() * (r - c)) as f64)
        .sum();
    (kl, ref_top == cand_top)
}

/// Log-softmax (max-shifted, the sum in f64 as llama.cpp does) and the first argmax.
fn log_softmax(logits: &[f32]) -> (Vec<f32>, usize) {
    let mut top = 0;
    for (i, &x) in logits.iter().enumerate() {
        if x > logits[top] {
            top = i;
        }
    }
    let max = logits[top];
    let sum: f64 = logits.iter().map(|&x| ((x - max) as f64).exp()).sum();
    let lse = max + sum.ln() as f32;
    (logits.iter().map(|&x| x - lse).collect(), top)
}

/// One candidate's figures.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Fidelity {
    pub candidate: String,
    pub positions: usize,
    /// Share of positions whose top-1 token equals the reference's.
    pub top1_agreement: f64,
    pub mean_kl: f64,
    pub max_kl: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct FidelityReport {
    pub reference: String,
    pub prompts: usize,
    pub candidates: Vec<Fidelity>,
}

/// Compare every candidate with the reference on `prompts` (tokenized by the reference; each
/// candidate must tokenize them the same).
pub fn measure(
    reference: &Path,
    candidates: &[&Path],
    prompts: &[String],
    threads: usize,
    progress: &indicatif::ProgressBar,
) -> Result<FidelityReport> {
    let base = TextGguf::open(reference, threads)?;
    let cands: Vec<TextGguf> = candidates
        .iter()
        .map(|p| TextGguf::open(p, threads))
        .collect::<Result<_>>()?;
    for c in &cands {
        if c.n_vocab() != base.n_vocab() {
            return Err(Error::Invalid(format!(
                "{} has {} tokens, the reference {} has {}: not the same model",
                c.path().display(),
                c.n_vocab(),
                reference.display(),
                base.n_vocab()
            )));
        }
    }
    let mut sums = vec![(0usize, 0usize, 0f64, 0f64); cands.len()];
    progress.set_length(prompts.len() as u64);
    for (i, prompt) in prompts.iter().enumerate() {
        let tokens = base.tokenize(prompt);
        if tokens.is_empty() {
            return Err(Error::Invalid(format!(
                "prompt {} is empty once tokenized",
                i + 1
            )));
        }
        let ref_logits = base.logits(&tokens)?;
        for (c, s) in cands.iter().zip(sums.iter_mut()) {
            if c.tokenize(prompt) != tokens {
                return Err(Error::Invalid(format!(
                    "{} tokenizes prompt {} differently from the reference",
                    c.path().display(),
                    i + 1
                )));
            }
            let cand_logits = c.logits(&tokens)?;
            let v = base.n_vocab();
            for (r, q) in ref_logits.chunks_exact(v).zip(cand_logits.chunks_exact(v)) {
                let (kl, same) = position_kl(r, q);
                s.0 += 1;
                s.1 += usize::from(same);
                s.2 += kl;
                s.3 = s.3.max(kl);
            }
        }
        progress.inc(1);
    }
    Ok(FidelityReport {
        reference: reference.display().to_string(),
        prompts: prompts.len(),
        candidates: cands
            .iter()
            .zip(sums)
            .map(|(c, (n, same, kl, max))| Fidelity {
                candidate: c.path().display().to_string(),
                positions: n,
                top1_agreement: same as f64 / n as f64,
                mean_kl: kl / n as f64,
                max_kl: max,
            })
            .collect(),
    })
}

impl FidelityReport {
    /// The Markdown table the docs quote.
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "reference {} ({} prompts)\n\n| candidate | positions | top-1 agreement | mean KL | max KL |\n|---|---|---|---|---|\n",
            self.reference, self.prompts
        );
        for c in &self.candidates {
            s.push_str(&format!(
                "| {} | {} | {:.2} % | {:.6} | {:.4} |\n",
                c.candidate,
                c.positions,
                100.0 * c.top1_agreement,
                c.mean_kl,
                c.max_kl
            ));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kl_is_zero_for_equal_rows_and_matches_a_hand_computation() {
        let a = [1.0f32, 2.0, 3.0];
        let (kl, same) = position_kl(&a, &a);
        assert!(kl.abs() < 1e-9 && same);
        // p = softmax(a), q = softmax(b): KL = sum p (ln p - ln q).
        let b = [3.0f32, 2.0, 1.0];
        let p: Vec<f64> = {
            let z: f64 = a.iter().map(|&x| (x as f64).exp()).sum();
            a.iter().map(|&x| (x as f64).exp() / z).collect()
        };
        let q: Vec<f64> = {
            let z: f64 = b.iter().map(|&x| (x as f64).exp()).sum();
            b.iter().map(|&x| (x as f64).exp() / z).collect()
        };
        let want: f64 = p.iter().zip(&q).map(|(p, q)| p * (p.ln() - q.ln())).sum();
        let (kl, same) = position_kl(&a, &b);
        assert!((kl - want).abs() < 1e-5, "{kl} {want}");
        assert!(!same);
    }

    #[test]
    fn prompts_skip_comments_and_unescape_newlines() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.txt");
        std::fs::write(&p, "# set\nfirst\\nline\n\nsecond\n").unwrap();
        assert_eq!(read_prompts(&p).unwrap(), vec!["first\nline", "second"]);
        std::fs::write(&p, "# only a comment\n").unwrap();
        assert!(read_prompts(&p)
            .unwrap_err()
            .to_string()
            .contains("no prompts"));
    }
}
