//! `release.json`: its fields, its canonical bytes (sorted keys, no timestamps: the same
//! validation writes the same file), and the check that it covers a GGUF pair.

use crate::artifact::FileDigest;
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The record's file name in the report folder.
pub const RELEASE_FILE: &str = "release.json";

/// Version of the record's layout. Readers refuse other versions rather than guess.
pub const SCHEMA_VERSION: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Pass,
    Fail,
}

/// The FP32 reference the candidate was judged against.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceRef {
    /// As given to `validate --reference` (a folder, a GGUF, or a Hub id).
    pub path: String,
    /// sha256 of the file, or of the checkpoint folder's files ([`crate::artifact::hash_path`]).
    pub sha256: String,
    /// The PEFT adapter applied to it, when one was.
    pub adapter: Option<ReferenceAdapter>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceAdapter {
    pub path: String,
    pub sha256: String,
}

/// The held-out frames the verdict was reached on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataRef {
    pub path: String,
    pub split: String,
    pub stride: usize,
    pub max_frames: usize,
    pub frames: usize,
    /// sha256 of the dataset's metadata files (`dataset.json`, `splits.json`, `frames.jsonl`).
    pub files: BTreeMap<String, String>,
    /// sha256 of the `sha256sum`-style listing (`HASH  IMAGE\n`, image paths relative to the
    /// dataset, in frame order) of the images judged.
    pub frames_sha256: String,
}

/// The gate's headline figures (the full ones are in report.json).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Figures {
    pub token_agreement: f64,
    /// p99 and largest absolute reference/candidate difference per dimension, in its unit.
    pub p99_abs: BTreeMap<String, f64>,
    pub max_abs: BTreeMap<String, f64>,
    pub reference_refusals: usize,
    pub candidate_refusals: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReleaseRecord {
    pub schema_version: u32,
    /// `litevla VERSION` that reached the verdict.
    pub tool: String,
    pub verdict: Verdict,
    /// Every threshold that failed, in words (empty for a pass).
    pub failures: Vec<String>,
    /// The candidate pair: path as validated, size and sha256.
    pub text: FileDigest,
    pub mmproj: FileDigest,
    /// sha256 of the action contract the pair carries (its canonical JSON).
    pub contract_sha256: String,
    pub thresholds: serde_json::Value,
    pub data: DataRef,
    pub reference: ReferenceRef,
    pub figures: Figures,
    /// The importance matrix the text file was quantized with, as its export manifest names it
    /// (sha256, calibration frames' digest); absent when there was none, or no manifest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imatrix: Option<crate::artifact::ImatrixRef>,
    /// The LoRA adapter GGUF the candidate ran with (`--lora`): the verdict is for the three
    /// files together, and covers neither the base alone nor another adapter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lora: Option<FileDigest>,
}

impl ReleaseRecord {
    /// Parses a record; `origin` names it in the error. Unknown fields and other schema
    /// versions are refused.
    pub fn from_json_slice(bytes: &[u8], origin: &str) -> Result<Self> {
        let bad = |msg: String| Error::Config {
            path: origin.to_string(),
            msg,
        };
        let r: ReleaseRecord =
            serde_json::from_slice(bytes).map_err(|e| bad(format!("not a release record: {e}")))?;
        if r.schema_version != SCHEMA_VERSION {
            return Err(bad(format!(
                "release record schema_version {} (this build reads {SCHEMA_VERSION})",
                r.schema_version
            )));
        }
        Ok(r)
    }

    /// The canonical bytes: pretty JSON with every object's keys sorted, and a final newline.
    pub fn to_json(&self) -> String {
        // serde_json's Value map is ordered by key (no `preserve_order` feature here).
        let v = serde_json::to_value(self).expect("a release record serializes");
        serde_json::to_string_pretty(&v).expect("a JSON value serializes") + "\n"
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        crate::fsutil::write_atomic(path, self.to_json().as_bytes())
    }

    /// A pass, or an error naming the record and why it failed.
    pub fn ensure_pass(&self, origin: &Path) -> Result<()> {
        match self.verdict {
            Verdict::Pass => Ok(()),
            Verdict::Fail => Err(Error::Integrity {
                path: origin.display().to_string(),
                msg: format!(
                    "the release record's verdict is FAIL ({}); the gate did not pass {}",
                    self.failures.join("; "),
                    self.text.path
                ),
            }),
        }
    }

    /// A pass whose text and mmproj are the bytes `text` and `mmproj` hold (digests of the
    /// files being loaded); else an error naming the file that differs.
    pub fn ensure_covers(
        &self,
        origin: &Path,
        text: &FileDigest,
        mmproj: &FileDigest,
        lora: Option<&FileDigest>,
    ) -> Result<()> {
        self.ensure_pass(origin)?;
        match (&self.lora, lora) {
            (Some(want), None) => {
                return Err(Error::Integrity {
                    path: origin.display().to_string(),
                    msg: format!(
                        "judged the pair with the LoRA adapter {} (sha256 {}), not the base \
                         alone: load it with --lora",
                        want.path, want.sha256
                    ),
                })
            }
            (None, Some(got)) => {
                return Err(Error::Integrity {
                    path: got.path.clone(),
                    msg: format!(
                        "release record {} judged the pair without an adapter: it does not \
                         cover this one",
                        origin.display()
                    ),
                })
            }
            _ => {}
        }
        let adapter = self.lora.as_ref().zip(lora);
        for (what, want, got) in [
            ("text GGUF", &self.text, text),
            ("mmproj", &self.mmproj, mmproj),
        ]
        .into_iter()
        .chain(adapter.map(|(w, g)| ("LoRA adapter", w, g)))
        {
            if !want.same_bytes(got) {
                return Err(Error::Integrity {
                    path: got.path.clone(),
                    msg: format!(
                        "not the {what} release record {} judged (it records {} with sha256 {}, \
                         {} bytes; this file has sha256 {}, {} bytes): a record for other \
                         files, or the file changed after validation",
                        origin.display(),
                        want.path,
                        want.sha256,
                        want.bytes,
                        got.sha256,
                        got.bytes
                    ),
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn sample() -> ReleaseRecord {
        let d = |p: &str, s: &str| FileDigest {
            path: p.into(),
            bytes: 3,
            sha256: s.into(),
        };
        ReleaseRecord {
            schema_version: SCHEMA_VERSION,
            tool: "litevla 0".into(),
            verdict: Verdict::Pass,
            failures: vec![],
            text: d("export/m-q4_k_m.gguf", "aa"),
            mmproj: d("export/mmproj-m-f16.gguf", "bb"),
            contract_sha256: "cc".into(),
            thresholds: serde_json::json!({"max_disagreement": 0.05}),
            data: DataRef {
                path: "data".into(),
                split: "val".into(),
                stride: 1,
                max_frames: 0,
                frames: 4,
                files: [("frames.jsonl".to_string(), "dd".to_string())].into(),
                frames_sha256: "ee".into(),
            },
            reference: ReferenceRef {
                path: "ckpt".into(),
                sha256: "ff".into(),
                adapter: None,
            },
            figures: Figures {
                token_agreement: 1.0,
                p99_abs: [("linear_x".to_string(), 0.0)].into(),
                max_abs: [("linear_x".to_string(), 0.0)].into(),
                reference_refusals: 0,
                candidate_refusals: 0,
            },
            imatrix: None,
            lora: None,
        }
    }

    #[test]
    fn canonical_json_round_trips_with_sorted_keys() {
        let r = sample();
        let json = r.to_json();
        assert_eq!(
            ReleaseRecord::from_json_slice(json.as_bytes(), "x").unwrap(),
            r
        );
        assert_eq!(json, r.clone().to_json());
        let top: Vec<&str> = json
            .lines()
            .filter(|l| l.starts_with("  \"") && !l.starts_with("   "))
            .map(|l| l.trim().split('"').nth(1).unwrap())
            .collect();
        let mut sorted = top.clone();
        sorted.sort();
        assert_eq!(top, sorted);
        assert!(json.ends_with("}\n"));
    }

    /// The committed fuzz seeds stay valid records in canonical form (fuzz/seeds/release_record).
    #[test]
    fn fuzz_seeds_load() {
        let seeds = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/release_record");
        for (name, verdict) in [("pass.json", Verdict::Pass), ("fail.json", Verdict::Fail)] {
            let bytes = std::fs::read(seeds.join(name)).unwrap();
            let r = ReleaseRecord::from_json_slice(&bytes, name).unwrap();
            assert_eq!(r.verdict, verdict);
            assert_eq!(
                r.to_json().as_bytes(),
                bytes.as_slice(),
                "{name} is canonical"
            );
        }
        // OpenSSL made the key and the signature (docs/fuzzing.md): they verify in ours.
        let record = seeds.join("pass.json");
        let key = crate::release::sign::load_verifying_key(&seeds.join("key.pub.pem")).unwrap();
        crate::release::sign::tests::verify_file(&record, &key).unwrap();
    }

    /// Found by the release_record fuzz target (its input is the seed `long-float.json`): a
    /// figure whose shortest form has 17 digits read back 1 ulp off without serde_json's
    /// `float_roundtrip`, so a record's canonical bytes were not a fixed point.
    #[test]
    fn canonical_bytes_are_a_fixed_point_for_17_digit_floats() {
        let mut r = sample();
        r.figures
            .max_abs
            .insert("linear_x".into(), 0.41333333333333333);
        let json = r.to_json();
        assert!(json.contains("0.41333333333333333"), "{json}");
        let back = ReleaseRecord::from_json_slice(json.as_bytes(), "x").unwrap();
        assert_eq!(back, r);
        let seed =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/release_record/long-float.json");
        let parsed = ReleaseRecord::from_json_slice(&std::fs::read(seed).unwrap(), "seed").unwrap();
        let once = parsed.to_json();
        let twice = ReleaseRecord::from_json_slice(once.as_bytes(), "x")
            .unwrap()
            .to_json();
        assert_eq!(once, twice);
    }

    #[test]
    fn refuses_other_schemas_and_unknown_fields() {
        let mut v = serde_json::to_value(sample()).unwrap();
        v["schema_version"] = 2.into();
        let e = ReleaseRecord::from_json_slice(v.to_string().as_bytes(), "r.json").unwrap_err();
        assert!(e.to_string().contains("schema_version 2"), "{e}");
        let mut v = serde_json::to_value(sample()).unwrap();
        v["extra"] = 1.into();
        let e = ReleaseRecord::from_json_slice(v.to_string().as_bytes(), "r.json").unwrap_err();
        assert!(e.to_string().starts_with("r.json: "), "{e}");
    }

    #[test]
    fn covers_only_its_own_bytes_and_only_a_pass() {
        let r = sample();
        let origin = Path::new("release.json");
        let (t, m) = (r.text.clone(), r.mmproj.clone());
        r.ensure_covers(origin, &t, &m, None).unwrap();
        let other = FileDigest {
            path: "/robot/m.gguf".into(),
            sha256: "00".into(),
            ..t.clone()
        };
        let e = r
            .ensure_covers(origin, &other, &m, None)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("/robot/m.gguf: not the text GGUF"), "{e}");
        let mut fail = r.clone();
        fail.verdict = Verdict::Fail;
        fail.failures = vec!["too much drift".into()];
        let e = fail
            .ensure_covers(origin, &t, &m, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("FAIL (too much drift)"), "{e}");
        // A record of base + adapter covers the three files together, and nothing less or else.
        let lora = FileDigest {
            path: "/robot/skill.gguf".into(),
            ..t.clone()
        };
        let e = r.ensure_covers(origin, &t, &m, Some(&lora)).unwrap_err();
        assert!(e.to_string().contains("without an adapter"), "{e}");
        let mut with = r.clone();
        with.lora = Some(lora.clone());
        with.ensure_covers(origin, &t, &m, Some(&lora)).unwrap();
        let e = with.ensure_covers(origin, &t, &m, None).unwrap_err();
        assert!(e.to_string().contains("load it with --lora"), "{e}");
        let e = with
            .ensure_covers(origin, &t, &m, Some(&other))
            .unwrap_err();
        assert!(e.to_string().contains("not the LoRA adapter"), "{e}");
    }
}
