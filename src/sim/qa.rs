//! Vision-language questions about a frame, answered from the world's privileged state: the
//! pretraining data of the stand-in base (`litevla pretrain`), never the action task.
//!
//! A scene is a seeded room (as [`sample_episode`] draws it) seen from a seeded camera pose,
//! mostly facing one of its objects. Its questions: where a named object is ("left 25
//! degrees, 1.2 m" or "not in view", also for objects the room does not hold), what is in
//! view, how many objects are in view, and which one is nearest. Answers are plain text.

use super::config::SimConfig;
use super::episode::{sample_episode, segment_distance, wrap_angle};
use super::render::Renderer;
use super::world::{Color, Object, Pose, Shape, World};
use crate::Result;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f32::consts::PI;

/// What a question asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QuestionKind {
    /// "where is the red cube?" about an object in view.
    WhereVisible,
    /// "where is the red cube?" about an object out of view, hidden or not in the room.
    WhereAbsent,
    /// "what is in view?"
    InView,
    /// "how many objects are in view?"
    Count,
    /// "what is the nearest object in view?"
    Nearest,
}

impl QuestionKind {
    pub const ALL: [QuestionKind; 5] = [
        QuestionKind::WhereVisible,
        QuestionKind::WhereAbsent,
        QuestionKind::InView,
        QuestionKind::Count,
        QuestionKind::Nearest,
    ];

    pub fn name(self) -> &'static str {
        match self {
            QuestionKind::WhereVisible => "where_visible",
            QuestionKind::WhereAbsent => "where_absent",
            QuestionKind::InView => "in_view",
            QuestionKind::Count => "count",
            QuestionKind::Nearest => "nearest",
        }
    }
}

/// One question with its answer; `bearing_deg` is the truth behind a `WhereVisible` answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Qa {
    pub kind: QuestionKind,
    pub question: String,
    pub answer: String,
    pub bearing_deg: Option<f32>,
}

/// An object as the camera sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sighting {
    pub object: Object,
    /// Counter-clockwise from the optical axis (positive: left in the image), degrees.
    pub bearing_deg: f32,
    /// From the camera to the object's centre, metres.
    pub distance_m: f32,
}

/// A room seen from one pose.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub seed: u64,
    pub world: World,
    pub pose: Pose,
}

/// How far inside the image edge an object's centre must be to count as in view.
const EDGE_MARGIN_DEG: f32 = 4.0;
/// Closer than this the object fills the frame's bottom edge; such poses are not drawn.
const MIN_DISTANCE_M: f32 = 0.35;

impl Scene {
    /// The scene of `seed`: the room `sample_episode(seed, cfg)` draws (so a world that cannot
    /// place its objects fails here, with that error), seen from a pose that faces a random
    /// object give or take 50 degrees (one scene in ten: any heading).
    pub fn sample(seed: u64, cfg: &SimConfig) -> Result<Scene> {
        let world = sample_episode(seed, cfg)?.world;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9a_5ce2e);
        let r = cfg.robot.radius_m;
        let mut pose = None;
        for _ in 0..500 {
            let x = rng.random_range(r + 0.05..world.width - r - 0.05);
            let y = rng.random_range(r + 0.05..world.depth - r - 0.05);
            if world.contact(x, y, r + 0.05).is_some() {
                continue;
            }
            let o = world.objects[rng.random_range(0..world.objects.len())];
            let d = (o.x - x).hypot(o.y - y);
            if d < MIN_DISTANCE_M + o.size {
                continue;
            }
            let theta = if rng.random::<f32>() < 0.1 {
                rng.random_range(-PI..PI)
            } else {
                let spread = 50f32.to_radians();
                wrap_angle((o.y - y).atan2(o.x - x) + rng.random_range(-spread..=spread))
            };
            pose = Some(Pose { x, y, theta });
            break;
        }
        // The layout guarantees free floor (the robot fits between objects); 500 misses
        // would be a bug in the layout sampler, not bad luck.
        let pose = pose.ok_or_else(|| {
            crate::Error::Invalid(format!("sim qa: no free camera pose in scene {seed}"))
        })?;
        Ok(Scene { seed, world, pose })
    }

    pub fn render(&self, cfg: &SimConfig) -> RgbImage {
        Renderer::new(&self.world, cfg.image_size, &cfg.camera).render(self.pose, self.seed)
    }

    /// Objects in view, left to right: centre within the field of view (less a margin),
    /// not too close, and not behind another object.
    pub fn sightings(&self, cfg: &SimConfig) -> Vec<Sighting> {
        let half = 0.5 * cfg.camera.hfov_deg - EDGE_MARGIN_DEG;
        let p = self.pose;
        let mut out: Vec<Sighting> = self
            .world
            .objects
            .iter()
            .filter_map(|o| {
                let bearing = wrap_angle((o.y - p.y).atan2(o.x - p.x) - p.theta).to_degrees();
                let distance = (o.x - p.x).hypot(o.y - p.y);
                let hidden = self.world.objects.iter().any(|b| {
                    b != o
                        && (b.x - p.x).hypot(b.y - p.y) < distance
                        && segment_distance([p.x, p.y], [o.x, o.y], [b.x, b.y])
                            < b.bounding_radius()
                });
                (bearing.abs() <= half && distance >= MIN_DISTANCE_M && !hidden).then_some(
                    Sighting {
                        object: *o,
                        bearing_deg: bearing,
                        distance_m: distance,
                    },
                )
            })
            .collect();
        out.sort_by(|a, b| b.bearing_deg.total_cmp(&a.bearing_deg));
        out
    }

    /// `n` questions about the scene, drawn with `rng`. The first asks where an object in
    /// view is, when there is one: that is the knowledge steering needs.
    pub fn questions(&self, cfg: &SimConfig, n: usize, rng: &mut ChaCha8Rng) -> Vec<Qa> {
        let seen = self.sightings(cfg);
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let kind = if i == 0 && !seen.is_empty() {
                QuestionKind::WhereVisible
            } else {
                match rng.random_range(0..10) {
                    0..=3 if !seen.is_empty() => QuestionKind::WhereVisible,
                    // Every kind of object in view leaves nothing to ask about as absent.
                    0..=5 if seen.len() < Color::ALL.len() * Shape::ALL.len() => {
                        QuestionKind::WhereAbsent
                    }
                    0..=5 => QuestionKind::Count,
                    6 | 7 => QuestionKind::InView,
                    8 => QuestionKind::Count,
                    _ => QuestionKind::Nearest,
                }
            };
            out.push(self.ask(kind, &seen, rng));
        }
        out
    }

    fn ask(&self, kind: QuestionKind, seen: &[Sighting], rng: &mut ChaCha8Rng) -> Qa {
        let qa = |question: String, answer: String, bearing_deg| Qa {
            kind,
            question,
            answer,
            bearing_deg,
        };
        match kind {
            QuestionKind::WhereVisible => {
                let s = seen[rng.random_range(0..seen.len())];
                qa(
                    where_question(&s.object.name()),
                    format!("{}, {:.1} m", direction(s.bearing_deg), s.distance_m),
                    Some(s.bearing_deg),
                )
            }
            QuestionKind::WhereAbsent => {
                let unseen: Vec<String> = Color::ALL
                    .iter()
                    .flat_map(|c| Shape::ALL.iter().map(move |s| (c, s)))
                    .map(|(c, s)| format!("{} {}", c.name(), s.name()))
                    .filter(|name| !seen.iter().any(|s| &s.object.name() == name))
                    .collect();
                let name = &unseen[rng.random_range(0..unseen.len())];
                qa(where_question(name), "not in view".into(), None)
            }
            QuestionKind::InView => {
                let answer = if seen.is_empty() {
                    "nothing".to_string()
                } else {
                    seen.iter()
                        .map(|s| {
                            format!(
                                "a {} {} {:.1} m",
                                s.object.name(),
                                side(s.bearing_deg),
                                s.distance_m
                            )
                        })
                        .collect::<Vec<_>>()
                        .join(", ")
                };
                qa("what is in view?".into(), answer, None)
            }
            QuestionKind::Count => qa(
                "how many objects are in view?".into(),
                seen.len().to_string(),
                None,
            ),
            QuestionKind::Nearest => {
                let answer = seen
                    .iter()
                    .min_by(|a, b| a.distance_m.total_cmp(&b.distance_m))
                    .map_or("nothing".to_string(), |s| {
                        format!("the {}", s.object.name())
                    });
                qa("what is the nearest object in view?".into(), answer, None)
            }
        }
    }
}

fn where_question(name: &str) -> String {
    format!("where is the {name}?")
}

/// Steps of the bearing in answers: coarse enough to be a few tokens, fine enough to steer by
/// (the expert's turn rate changes by 0.2 rad/s per 5 degrees).
pub const BEARING_STEP_DEG: f32 = 5.0;

/// "ahead", or "left 25 degrees" / "right 10 degrees" in [`BEARING_STEP_DEG`] steps.
pub fn direction(bearing_deg: f32) -> String {
    let steps = (bearing_deg / BEARING_STEP_DEG).round() as i32;
    let deg = steps.unsigned_abs() as f32 * BEARING_STEP_DEG;
    match steps {
        0 => "ahead".into(),
        s if s > 0 => format!("left {deg:.0} degrees"),
        _ => format!("right {deg:.0} degrees"),
    }
}

/// The bearing an answer states ([`direction`] read back), if it states one.
pub fn parse_bearing(answer: &str) -> Option<f32> {
    let head = answer.trim().split(',').next()?.trim();
    if head == "ahead" {
        return Some(0.0);
    }
    let mut words = head.split_whitespace();
    let sign = match words.next()? {
        "left" => 1.0,
        "right" => -1.0,
        _ => return None,
    };
    let deg: f32 = words.next()?.parse().ok()?;
    (words.next()? == "degrees").then_some(sign * deg)
}

/// "left", "ahead" or "right" for the scene listing.
fn side(bearing_deg: f32) -> &'static str {
    if bearing_deg > 10.0 {
        "left"
    } else if bearing_deg < -10.0 {
        "right"
    } else {
        "ahead"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn directions_round_trip_and_name_the_side() {
        assert_eq!(direction(1.0), "ahead");
        assert_eq!(direction(23.0), "left 25 degrees");
        assert_eq!(direction(-12.6), "right 15 degrees");
        for b in [-35.0f32, -10.0, 0.0, 5.0, 30.0] {
            assert_eq!(parse_bearing(&format!("{}, 1.2 m", direction(b))), Some(b));
        }
        assert_eq!(parse_bearing("not in view"), None);
        assert_eq!(parse_bearing("left 2x degrees"), None);
    }

    #[test]
    fn answers_follow_the_privileged_state() {
        let cfg = SimConfig::default();
        let mut scene = Scene::sample(3, &cfg).unwrap();
        // One object straight ahead at 2 m, one 30 degrees to the left at 1 m.
        let mut a = scene.world.objects[0];
        (a.x, a.y) = (3.0, 1.0);
        let mut b = scene.world.objects[1];
        let t = 30f32.to_radians();
        (b.x, b.y) = (1.0 + t.cos(), 1.0 + t.sin());
        scene.world.objects = vec![a, b];
        scene.pose = Pose {
            x: 1.0,
            y: 1.0,
            theta: 0.0,
        };
        let seen = scene.sightings(&cfg);
        assert_eq!(seen.len(), 2);
        assert_eq!(seen[0].object, b, "left to right");
        assert!((seen[0].bearing_deg - 30.0).abs() < 1e-3);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let qs = scene.questions(&cfg, 12, &mut rng);
        assert_eq!(qs[0].kind, QuestionKind::WhereVisible);
        for q in &qs {
            match q.kind {
                QuestionKind::WhereVisible => {
                    let want = if q.question.contains(&a.name()) {
                        "ahead, 2.0 m"
                    } else {
                        "left 30 degrees, 1.0 m"
                    };
                    assert_eq!(q.answer, want, "{q:?}");
                }
                QuestionKind::WhereAbsent => assert_eq!(q.answer, "not in view"),
                QuestionKind::Count => assert_eq!(q.answer, "2"),
                QuestionKind::Nearest => assert_eq!(q.answer, format!("the {}", b.name())),
                QuestionKind::InView => assert_eq!(
                    q.answer,
                    format!("a {} left 1.0 m, a {} ahead 2.0 m", b.name(), a.name())
                ),
            }
        }
        // Turned away: nothing in view; an object behind another is hidden.
        scene.pose.theta = PI;
        assert!(scene.sightings(&cfg).is_empty());
        scene.pose.theta = 0.0;
        scene.world.objects[1].x = 4.0;
        scene.world.objects[1].y = 1.0;
        let seen = scene.sightings(&cfg);
        assert_eq!(seen.len(), 1);
        assert_eq!(seen[0].object, a);
    }

    #[test]
    fn a_room_that_cannot_hold_its_objects_is_an_error() {
        let mut cfg = SimConfig::default();
        cfg.room.min_size_m = 2.5;
        cfg.room.max_size_m = 2.5;
        cfg.room.min_objects = 8;
        cfg.room.max_objects = 8;
        let e = Scene::sample(0, &cfg).unwrap_err().to_string();
        assert!(e.contains("too small for the object count"), "{e}");
    }
}
