//! One step of a demonstration (a line of `frames.jsonl`), its parser and the checks every
//! reader and writer applies.

use super::manifest::Camera;
use super::problem::ProblemKind;
use crate::action::{Action, Interval, DIMS};
use image::{ImageDecoder, RgbImage};
use serde::Serialize;
use serde_json::{Map, Value};
use std::collections::HashSet;
use std::path::{Component, Path};

/// What one step records, apart from its image.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub episode: u64,
    /// 0-based index within the episode.
    pub step: u64,
    pub instruction: String,
    pub action: Action,
    /// Set on the last step of an episode when the recorder knows it ended (goal reached).
    pub done: Option<bool>,
}

impl Record {
    /// Problems of the values themselves (not of their place in the dataset).
    pub fn problems(&self, limits: Option<&[Interval; DIMS]>) -> Vec<ProblemKind> {
        let mut out = Vec::new();
        if self.instruction.trim().is_empty() {
            out.push(ProblemKind::EmptyInstruction);
        }
        for (d, v) in self.action.to_array().into_iter().enumerate() {
            if !v.is_finite() {
                out.push(ProblemKind::NonFinite {
                    dim: Action::NAMES[d],
                    value: v as f64,
                });
            } else if let Some(l) = limits.map(|l| l[d]) {
                if !(l.min..=l.max).contains(&v) {
                    out.push(ProblemKind::OutOfRange {
                        dim: Action::NAMES[d],
                        value: v,
                        min: l.min,
                        max: l.max,
                    });
                }
            }
        }
        out
    }
}

/// A parsed line of `frames.jsonl`.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// 1-based line number in `frames.jsonl`.
    pub line: usize,
    /// Image path relative to the dataset folder, `/`-separated.
    pub image: String,
    pub record: Record,
}

/// The JSON shape of a line, for writing.
#[derive(Serialize)]
pub struct LineOut<'a> {
    pub episode: u64,
    pub step: u64,
    pub image: &'a str,
    pub instruction: &'a str,
    pub action: [f32; DIMS],
    #[serde(skip_serializing_if = "Option::is_none")]
    pub done: Option<bool>,
}

const FIELDS: [&str; 6] = ["episode", "step", "image", "instruction", "action", "done"];

/// `text` with bare `NaN`/`Infinity` (as Python's `json.dumps` writes) outside strings replaced
/// by `null`, or `None` when it has none.
fn without_non_finite_literals(text: &str) -> Option<String> {
    let (mut in_string, mut escaped, mut found) = (false, false, false);
    let (mut out, mut word) = (String::with_capacity(text.len()), String::new());
    for c in text.chars().chain(std::iter::once('\n')) {
        if in_string {
            match (escaped, c) {
                (true, _) => escaped = false,
                (false, '\\') => escaped = true,
                (false, '"') => in_string = false,
                _ => {}
            }
        } else if c.is_ascii_alphabetic() {
            word.push(c);
            continue;
        } else {
            if word == "NaN" || word == "Infinity" {
                found = true;
                word = "null".into();
            }
            out.push_str(&word);
            word.clear();
            in_string = c == '"';
        }
        out.push(c);
    }
    out.pop();
    found.then_some(out)
}

pub(crate) fn image_path_problem(path: &str) -> Option<ProblemKind> {
    let p = Path::new(path);
    let ok = !path.is_empty() && p.components().all(|c| matches!(c, Component::Normal(_)));
    (!ok).then(|| ProblemKind::BadImagePath(path.to_string()))
}

fn take_u64(o: &Map<String, Value>, field: &'static str, p: &mut Vec<ProblemKind>) -> Option<u64> {
    match o.get(field) {
        None => p.push(ProblemKind::MissingField(field)),
        Some(v) => match v.as_u64() {
            Some(n) => return Some(n),
            None => p.push(ProblemKind::WrongType {
                field,
                expected: "a non-negative integer",
            }),
        },
    }
    None
}

fn take_string(
    o: &Map<String, Value>,
    field: &'static str,
    p: &mut Vec<ProblemKind>,
) -> Option<String> {
    match o.get(field) {
        None => p.push(ProblemKind::MissingField(field)),
        Some(Value::String(s)) => return Some(s.clone()),
        Some(_) => p.push(ProblemKind::WrongType {
            field,
            expected: "a string",
        }),
    }
    None
}

fn take_action(o: &Map<String, Value>, p: &mut Vec<ProblemKind>) -> Option<Action> {
    let wrong = ProblemKind::WrongType {
        field: "action",
        expected: "an array of numbers",
    };
    let Some(v) = o.get("action") else {
        p.push(ProblemKind::MissingField("action"));
        return None;
    };
    let Some(items) = v.as_array() else {
        p.push(wrong);
        return None;
    };
    if items.len() != DIMS {
        p.push(ProblemKind::ActionLength {
            expected: DIMS,
            got: items.len(),
        });
        return None;
    }
    let mut out = [0f32; DIMS];
    for (d, item) in items.iter().enumerate() {
        let Some(x) = item.as_f64() else {
            p.push(wrong);
            return None;
        };
        // Values past f32's range become infinite here and are reported by `Record::problems`.
        out[d] = x as f32;
    }
    Some(Action::from_array(out))
}

/// A line that did not parse: its problems, and where it sits (episode, step, done) when that
/// much could be read, so order checks go on without a cascade of follow-up errors.
#[derive(Debug, Clone, PartialEq)]
pub struct LineError {
    pub problems: Vec<ProblemKind>,
    pub position: Option<(u64, u64, Option<bool>)>,
}

fn position(o: &Map<String, Value>) -> Option<(u64, u64, Option<bool>)> {
    let get = |k: &str| o.get(k).and_then(Value::as_u64);
    Some((
        get("episode")?,
        get("step")?,
        o.get("done").and_then(Value::as_bool),
    ))
}

/// Parses one line. `limits` enables the range check (absent when the manifest is unusable).
/// Public for the fuzz target (`fuzz/fuzz_targets/dataset_row.rs`).
pub fn parse_line(
    text: &str,
    line: usize,
    limits: Option<&[Interval; DIMS]>,
) -> Result<Row, LineError> {
    let value: Value = match serde_json::from_str(text) {
        Ok(v) => v,
        Err(e) => {
            let (kind, position) = match without_non_finite_literals(text) {
                Some(clean) => (
                    ProblemKind::NonFiniteLiteral,
                    serde_json::from_str::<Map<String, Value>>(&clean)
                        .ok()
                        .and_then(|o| position(&o)),
                ),
                None => (ProblemKind::InvalidJson(e.to_string()), None),
            };
            return Err(LineError {
                problems: vec![kind],
                position,
            });
        }
    };
    let Value::Object(o) = value else {
        return Err(LineError {
            problems: vec![ProblemKind::InvalidJson(
                "a line must be a JSON object".into(),
            )],
            position: None,
        });
    };
    let mut p: Vec<ProblemKind> = o
        .keys()
        .filter(|k| !FIELDS.contains(&k.as_str()))
        .map(|k| ProblemKind::UnknownField(k.clone()))
        .collect();
    let episode = take_u64(&o, "episode", &mut p);
    let step = take_u64(&o, "step", &mut p);
    let image = take_string(&o, "image", &mut p);
    let instruction = take_string(&o, "instruction", &mut p);
    let action = take_action(&o, &mut p);
    let done = match o.get("done") {
        None | Some(Value::Null) => None,
        Some(Value::Bool(b)) => Some(*b),
        Some(_) => {
            p.push(ProblemKind::WrongType {
                field: "done",
                expected: "true or false",
            });
            None
        }
    };
    if let Some(bad) = image.as_deref().and_then(image_path_problem) {
        p.push(bad);
    }
    if let (Some(episode), Some(step), Some(image), Some(instruction), Some(action)) =
        (episode, step, image, instruction, action)
    {
        let record = Record {
            episode,
            step,
            instruction,
            action,
            done,
        };
        p.extend(record.problems(limits));
        if p.is_empty() {
            return Ok(Row {
                line,
                image,
                record,
            });
        }
    }
    Err(LineError {
        problems: p,
        position: position(&o),
    })
}

/// Checks that episodes are contiguous and their steps count 0, 1, 2... with nothing after a
/// done step. Fed rows in file order.
#[derive(Debug, Default)]
pub(crate) struct SequenceTracker {
    current: Option<Current>,
    finished: HashSet<u64>,
    /// A row could not be placed: take the next one as given instead of judging it.
    lost: bool,
}

#[derive(Debug)]
struct Current {
    episode: u64,
    /// Line of each step seen, by step. A map, not a vector filled up to the step: a step
    /// number is input, and a huge one must not size an allocation (found by fuzzing).
    lines: std::collections::BTreeMap<u64, usize>,
    /// The step that should come next.
    next: u64,
    done: bool,
}

impl SequenceTracker {
    /// Notes that a row's position is unknown (an unparsable line).
    pub(crate) fn lost(&mut self) {
        self.lost = true;
    }

    pub(crate) fn observe(&mut self, line: usize, r: &Record) -> Option<ProblemKind> {
        self.observe_at(line, r.episode, r.step, r.done)
    }

    pub(crate) fn observe_at(
        &mut self,
        line: usize,
        episode: u64,
        step: u64,
        done: Option<bool>,
    ) -> Option<ProblemKind> {
        let forgive = std::mem::take(&mut self.lost);
        if self.current.as_ref().is_none_or(|c| c.episode != episode) {
            if let Some(c) = self.current.take() {
                self.finished.insert(c.episode);
            }
            if self.finished.contains(&episode) {
                return Some(ProblemKind::EpisodeNotContiguous(episode));
            }
            self.current = Some(Current {
                episode,
                lines: Default::default(),
                next: 0,
                done: false,
            });
        }
        let c = self.current.as_mut().expect("set above");
        let expected = c.next;
        if step < expected {
            // A step that was jumped over counts as the jump's: the first seen at or after it.
            let first_line = c.lines.range(step..).next().map_or(line, |(_, &l)| l);
            return Some(ProblemKind::DuplicateStep {
                episode,
                step,
                first_line,
            });
        }
        if c.done {
            return Some(ProblemKind::AfterDone { episode, step });
        }
        c.done = done == Some(true);
        // After a gap, later steps are judged against where the episode now is.
        c.lines.insert(step, line);
        c.next = step.saturating_add(1);
        (step != expected && !forgive).then_some(ProblemKind::StepOrder {
            episode,
            step,
            expected,
        })
    }
}

/// Decodes an image the way every reader must: 8-bit RGB of the manifest's size, nothing else.
pub(crate) fn decode_rgb(
    path: &Path,
    shown: &str,
    camera: Option<Camera>,
) -> Result<RgbImage, ProblemKind> {
    let unreadable = |e: image::ImageError| ProblemKind::UnreadableImage {
        path: shown.to_string(),
        msg: e.to_string(),
    };
    let reader = match image::ImageReader::open(path) {
        Ok(r) => r,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ProblemKind::MissingImage(shown.to_string()))
        }
        Err(e) => return Err(unreadable(e.into())),
    };
    let decoder = reader
        .with_guessed_format()
        .map_err(|e| unreadable(e.into()))?
        .into_decoder()
        .map_err(unreadable)?;
    if decoder.color_type() != image::ColorType::Rgb8 {
        return Err(ProblemKind::WrongImageMode {
            path: shown.to_string(),
            mode: format!("{:?}", decoder.color_type()),
        });
    }
    let (width, height) = decoder.dimensions();
    if let Some(c) = camera.filter(|c| (c.width, c.height) != (width, height)) {
        return Err(ProblemKind::WrongImageSize {
            path: shown.to_string(),
            width,
            height,
            expected_width: c.width,
            expected_height: c.height,
        });
    }
    let img = image::DynamicImage::from_decoder(decoder).map_err(unreadable)?;
    Ok(img.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"episode":3,"step":0,"image":"images/000003/000000.png","instruction":"go","action":[0.1,-0.2]}"#;

    fn limits() -> [Interval; DIMS] {
        [Interval::new(-0.5, 0.5), Interval::new(-1.0, 1.0)]
    }

    #[test]
    fn parses_a_good_line() {
        let r = parse_line(GOOD, 7, Some(&limits())).unwrap();
        assert_eq!(r.line, 7);
        assert_eq!(r.record.episode, 3);
        assert_eq!(r.record.action, Action::from_array([0.1, -0.2]));
        assert_eq!(r.record.done, None);
    }

    #[test]
    fn reports_every_problem_of_a_line() {
        let line =
            r#"{"step":"x","image":"../up.png","instruction":" ","action":[0.1,9],"extra":1}"#;
        let p = parse_line(line, 1, Some(&limits())).unwrap_err().problems;
        assert!(
            p.contains(&ProblemKind::UnknownField("extra".into())),
            "{p:?}"
        );
        assert!(p.contains(&ProblemKind::MissingField("episode")), "{p:?}");
        assert!(p
            .iter()
            .any(|k| matches!(k, ProblemKind::WrongType { field: "step", .. })));
        assert!(p.iter().any(|k| matches!(k, ProblemKind::BadImagePath(_))));
    }

    #[test]
    fn nan_literals_are_found_outside_strings_only() {
        assert_eq!(
            without_non_finite_literals(r#"{"a":[NaN, 1]}"#).as_deref(),
            Some(r#"{"a":[null, 1]}"#)
        );
        assert!(without_non_finite_literals(r#"{"a":-Infinity}"#).is_some());
        assert_eq!(
            without_non_finite_literals(r#"{"i":"NaN \" Infinity"}"#),
            None
        );
    }

    #[test]
    fn nan_line_keeps_its_position() {
        let line = r#"{"episode":1,"step":2,"image":"a.png","instruction":"go","action":[NaN,0]}"#;
        let e = parse_line(line, 1, None).unwrap_err();
        assert_eq!(e.problems, vec![ProblemKind::NonFiniteLiteral]);
        assert_eq!(e.position, Some((1, 2, None)));
    }

    #[test]
    fn tracker_orders_steps() {
        let rec = |episode, step, done| Record {
            episode,
            step,
            instruction: "i".into(),
            action: Action::ZERO,
            done,
        };
        let mut t = SequenceTracker::default();
        assert_eq!(t.observe(1, &rec(0, 0, None)), None);
        assert_eq!(t.observe(2, &rec(0, 1, None)), None);
        assert_eq!(
            t.observe(3, &rec(0, 1, None)),
            Some(ProblemKind::DuplicateStep {
                episode: 0,
                step: 1,
                first_line: 2
            })
        );
        assert!(matches!(
            t.observe(4, &rec(0, 3, Some(true))),
            Some(ProblemKind::StepOrder { expected: 2, .. })
        ));
        assert!(matches!(
            t.observe(5, &rec(0, 4, None)),
            Some(ProblemKind::AfterDone { .. })
        ));
        assert_eq!(t.observe(6, &rec(1, 0, None)), None);
        assert_eq!(
            t.observe(7, &rec(0, 5, None)),
            Some(ProblemKind::EpisodeNotContiguous(0))
        );
    }

    /// A step number is input: a huge one is a step-order problem, not an allocation of its
    /// size (the LeRobot fuzzer's find: a frame index of 2^44 aborted the import), and a step
    /// jumped over reports the line that jumped.
    #[test]
    fn a_huge_step_is_a_problem_not_an_allocation() {
        let rec = |step| Record {
            episode: 0,
            step,
            instruction: "i".into(),
            action: Action::ZERO,
            done: None,
        };
        let mut t = SequenceTracker::default();
        assert_eq!(t.observe(1, &rec(0)), None);
        assert!(matches!(
            t.observe(2, &rec(1 << 44)),
            Some(ProblemKind::StepOrder { expected: 1, .. })
        ));
        assert!(matches!(
            t.observe(3, &rec(u64::MAX)),
            Some(ProblemKind::StepOrder { .. })
        ));
        assert_eq!(
            t.observe(4, &rec(7)),
            Some(ProblemKind::DuplicateStep {
                episode: 0,
                step: 7,
                first_line: 2
            })
        );
    }

    /// The committed fuzz seeds (`fuzz/seeds/dataset_row`) parse, but for the NaN one, which
    /// is reported with its position.
    #[test]
    fn fuzz_seeds_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/dataset_row");
        let mut n = 0;
        for f in std::fs::read_dir(&dir).unwrap() {
            let path = f.unwrap().path();
            let text = std::fs::read_to_string(&path).unwrap();
            let got = parse_line(&text, 1, Some(&limits()));
            if path.ends_with("nan.json") {
                let e = got.unwrap_err();
                assert_eq!(e.problems, vec![ProblemKind::NonFiniteLiteral]);
                assert_eq!(e.position, Some((1, 2, None)));
            } else {
                got.unwrap_or_else(|e| panic!("{}: {e:?}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 3, "{}", dir.display());
    }
}
