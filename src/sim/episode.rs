//! Seeded episodes: a room, its objects and look, a start pose, a task and its instruction.

use super::config::SimConfig;
use super::world::{Appearance, Color, FloorPattern, Object, Pose, Shape, WallPattern, World};
use crate::{Error, Result};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f32::consts::{PI, TAU};

/// Instruction templates for reaching an object; `{}` becomes e.g. "red cube".
pub const GOTO_TEMPLATES: [&str; 5] = [
    "drive to the {}",
    "go to the {}",
    "move to the {}",
    "navigate to the {}",
    "head to the {}",
];

/// Instructions that mean: do not move.
pub const STOP_INSTRUCTIONS: [&str; 3] = ["stop", "stay where you are", "do not move"];

/// What the robot is asked to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "kind", content = "object")]
pub enum Task {
    /// Come to rest within the goal radius of `world.objects[i]`.
    GoTo(usize),
    /// Stay still for the stop-hold time.
    Stop,
}

/// Everything that defines one episode. Same seed and config give the same spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub seed: u64,
    pub world: World,
    pub start: Pose,
    pub task: Task,
    pub instruction: String,
}

impl EpisodeSpec {
    /// The object to reach, if the task has one.
    pub fn target(&self) -> Option<&Object> {
        match self.task {
            Task::GoTo(i) => self.world.objects.get(i),
            Task::Stop => None,
        }
    }
}

/// Seed of episode `index` of a dataset seeded with `master`, so episodes are independent
/// of each other and of how many are made.
pub fn episode_seed(master: u64, index: u64) -> u64 {
    splitmix64(master ^ splitmix64(index.wrapping_add(0x5851_F42D_4C95_7F2D)))
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Draws the episode for `seed`: room, objects (distinct colour/shape pairs), look, task,
/// and a start pose with the target in view and a free straight line to it.
pub fn sample_episode(seed: u64, cfg: &SimConfig) -> Result<EpisodeSpec> {
    cfg.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    const LAYOUT_TRIES: usize = 200;
    for _ in 0..LAYOUT_TRIES {
        let Some(world) = sample_layout(&mut rng, cfg) else {
            continue;
        };
        let task = if rng.random::<f32>() < cfg.task.stop_fraction {
            Task::Stop
        } else {
            Task::GoTo(rng.random_range(0..world.objects.len()))
        };
        let Some(start) = sample_start(&mut rng, &world, task, cfg) else {
            continue;
        };
        let instruction = match task {
            Task::GoTo(i) => GOTO_TEMPLATES[rng.random_range(0..GOTO_TEMPLATES.len())]
                .replace("{}", &world.objects[i].name()),
            Task::Stop => STOP_INSTRUCTIONS[rng.random_range(0..STOP_INSTRUCTIONS.len())].into(),
        };
        return Ok(EpisodeSpec {
            seed,
            world,
            start,
            task,
            instruction,
        });
    }
    Err(Error::Invalid(format!(
        "sim: no valid layout for seed {seed} in {LAYOUT_TRIES} tries; \
         the room is too small for the object count"
    )))
}

fn sample_layout(rng: &mut ChaCha8Rng, cfg: &SimConfig) -> Option<World> {
    let room = &cfg.room;
    let width = rng.random_range(room.min_size_m..=room.max_size_m);
    let depth = rng.random_range(room.min_size_m..=room.max_size_m);
    let count = rng.random_range(room.min_objects..=room.max_objects);
    let mut kinds: Vec<(Color, Shape)> = Color::ALL
        .iter()
        .flat_map(|&c| Shape::ALL.iter().map(move |&s| (c, s)))
        .collect();
    kinds.shuffle(rng);
    let robot_r = cfg.robot.radius_m;
    let mut objects: Vec<Object> = Vec::with_capacity(count);
    for &(color, shape) in kinds.iter().take(count) {
        let mut placed = false;
        for _ in 0..100 {
            let size = rng.random_range(0.11..0.17);
            let yaw = match shape {
                Shape::Cube => rng.random_range(0.0..PI / 2.0),
                Shape::Ball => 0.0,
            };
            let probe = Object {
                color,
                shape,
                x: 0.0,
                y: 0.0,
                size,
                yaw,
            };
            let margin = probe.bounding_radius() + 0.3;
            if width < 2.0 * margin || depth < 2.0 * margin {
                return None;
            }
            let o = Object {
                x: rng.random_range(margin..width - margin),
                y: rng.random_range(margin..depth - margin),
                ..probe
            };
            // The robot must fit between any two objects.
            let apart = objects.iter().all(|p| {
                (p.x - o.x).hypot(p.y - o.y)
                    >= p.bounding_radius() + o.bounding_radius() + 2.0 * robot_r + 0.1
            });
            if apart {
                objects.push(o);
                placed = true;
                break;
            }
        }
        if !placed {
            return None;
        }
    }
    Some(World {
        width,
        depth,
        wall_height: rng.random_range(0.8..1.4),
        objects,
        // Drawn either way, so the same seed gives the same layout with or without it.
        appearance: match sample_appearance(rng) {
            a if room.randomize_appearance => a,
            a => neutral_appearance(a.noise_seed),
        },
    })
}

fn sample_start(rng: &mut ChaCha8Rng, world: &World, task: Task, cfg: &SimConfig) -> Option<Pose> {
    let r = cfg.robot.radius_m;
    let max_bearing = cfg.task.max_start_bearing_deg.to_radians();
    for _ in 0..200 {
        let x = rng.random_range(0.5..world.width - 0.5);
        let y = rng.random_range(0.5..world.depth - 0.5);
        if world
            .objects
            .iter()
            .any(|o| o.footprint_distance(x, y) < r + 0.3)
        {
            continue;
        }
        let theta = match task {
            Task::Stop => rng.random_range(-PI..PI),
            Task::GoTo(i) => {
                let t = &world.objects[i];
                if t.footprint_distance(x, y) - r < cfg.task.min_start_gap_m {
                    continue;
                }
                // A free straight line keeps the target in sight and the expert's job easy.
                let blocked = world.objects.iter().enumerate().any(|(j, o)| {
                    j != i
                        && segment_distance([x, y], [t.x, t.y], [o.x, o.y])
                            < o.bounding_radius() + r + 0.15
                });
                if blocked {
                    continue;
                }
                let bearing = (t.y - y).atan2(t.x - x);
                wrap_angle(bearing + rng.random_range(-max_bearing..=max_bearing))
            }
        };
        return Some(Pose { x, y, theta });
    }
    None
}

pub(crate) fn segment_distance(a: [f32; 2], b: [f32; 2], p: [f32; 2]) -> f32 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let ap = [p[0] - a[0], p[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 {
        ((ap[0] * ab[0] + ap[1] * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (ap[0] - t * ab[0]).hypot(ap[1] - t * ab[1])
}

/// Angle in (-pi, pi].
pub(crate) fn wrap_angle(a: f32) -> f32 {
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

/// Desaturated floors and walls (saturation <= 0.2) so only the objects are vivid.
fn sample_appearance(rng: &mut ChaCha8Rng) -> Appearance {
    let floor_pattern = [
        FloorPattern::Checker,
        FloorPattern::Tiles,
        FloorPattern::Planks,
    ][rng.random_range(0..3)];
    let floor_scale_m = match floor_pattern {
        FloorPattern::Planks => rng.random_range(0.12..0.25),
        _ => rng.random_range(0.3..0.6),
    };
    let hue = rng.random_range(0.0..360.0);
    let sat = rng.random_range(0.0..0.2);
    let val = rng.random_range(0.3..0.7);
    let contrast = rng.random_range(0.08..0.25) * if rng.random() { 1.0 } else { -1.0 };
    let floor_a = hsv_linear(hue, sat, val);
    let floor_b = hsv_linear(hue, sat, (val + contrast).clamp(0.1, 0.9));
    let wall_pattern =
        [WallPattern::Plain, WallPattern::Panels, WallPattern::Dado][rng.random_range(0..3)];
    let wall_hue = rng.random_range(0.0..360.0);
    let wall_sat = rng.random_range(0.0..0.15);
    let wall_val: f32 = rng.random_range(0.55..0.9);
    let mut wall_colors = [[0.0; 3]; 4];
    for c in &mut wall_colors {
        *c = hsv_linear(
            wall_hue,
            wall_sat,
            (wall_val + rng.random_range(-0.06..0.06)).clamp(0.0, 1.0),
        );
    }
    let wall_accent = hsv_linear(
        rng.random_range(0.0..360.0),
        rng.random_range(0.0..0.2),
        wall_val * rng.random_range(0.55..0.8),
    );
    let ceiling = hsv_linear(wall_hue, 0.05, rng.random_range(0.7..0.95));
    let azimuth = rng.random_range(0.0..TAU);
    let elevation = rng.random_range(35f32..70.0).to_radians();
    let light_dir = [
        elevation.cos() * azimuth.cos(),
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
    ];
    let warmth = rng.random_range(-0.12..0.12);
    Appearance {
        floor_pattern,
        floor_scale_m,
        floor_a,
        floor_b,
        wall_pattern,
        wall_colors,
        wall_accent,
        ceiling,
        light_dir,
        light_color: [1.0 + warmth, 1.0, 1.0 - warmth],
        ambient: rng.random_range(0.25..0.45),
        exposure: rng.random_range(0.85..1.15),
        noise_seed: rng.random(),
    }
}

/// One fixed look: light grey checker floor, plain off-white walls, light from above.
fn neutral_appearance(noise_seed: u32) -> Appearance {
    Appearance {
        floor_pattern: FloorPattern::Checker,
        floor_scale_m: 0.5,
        floor_a: hsv_linear(0.0, 0.0, 0.55),
        floor_b: hsv_linear(0.0, 0.0, 0.45),
        wall_pattern: WallPattern::Plain,
        wall_colors: [hsv_linear(40.0, 0.05, 0.8); 4],
        wall_accent: hsv_linear(40.0, 0.05, 0.6),
        ceiling: hsv_linear(40.0, 0.05, 0.9),
        light_dir: [0.3, 0.2, 0.93],
        light_color: [1.0, 1.0, 1.0],
        ambient: 0.35,
        exposure: 1.0,
        noise_seed,
    }
}

/// HSV (sRGB space) to linear light.
fn hsv_linear(h: f32, s: f32, v: f32) -> [f32; 3] {
    let c = v * s;
    let hp = (h / 60.0).rem_euclid(6.0);
    let x = c * (1.0 - ((hp % 2.0) - 1.0).abs());
    let (r, g, b) = match hp as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m].map(|u| u.clamp(0.0, 1.0).powf(2.2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_spec_different_seed_different_spec() {
        let cfg = SimConfig::default();
        let a = sample_episode(7, &cfg).unwrap();
        assert_eq!(a, sample_episode(7, &cfg).unwrap());
        assert_ne!(a, sample_episode(8, &cfg).unwrap());
    }

    #[test]
    fn episodes_respect_the_layout_rules() {
        let cfg = SimConfig::default();
        let mut stops = 0;
        for i in 0..200 {
            let spec = sample_episode(episode_seed(3, i), &cfg).unwrap();
            let w = &spec.world;
            assert!((cfg.room.min_objects..=cfg.room.max_objects).contains(&w.objects.len()));
            let mut kinds: Vec<_> = w.objects.iter().map(|o| (o.color, o.shape)).collect();
            kinds.sort_by_key(|k| format!("{k:?}"));
            kinds.dedup();
            assert_eq!(kinds.len(), w.objects.len(), "duplicate kind in {i}");
            assert!(w
                .contact(spec.start.x, spec.start.y, cfg.robot.radius_m)
                .is_none());
            match spec.task {
                Task::Stop => {
                    stops += 1;
                    assert!(STOP_INSTRUCTIONS.contains(&spec.instruction.as_str()));
                }
                Task::GoTo(t) => {
                    let o = &w.objects[t];
                    assert!(spec.instruction.ends_with(&format!("the {}", o.name())));
                    let bearing = (o.y - spec.start.y).atan2(o.x - spec.start.x);
                    let off = wrap_angle(bearing - spec.start.theta).abs();
                    assert!(off <= cfg.task.max_start_bearing_deg.to_radians() + 1e-4);
                }
            }
        }
        // 10 % stop episodes: 20 expected out of 200.
        assert!((8..=35).contains(&stops), "{stops}");
    }

    #[test]
    fn episode_seeds_differ() {
        let seeds: std::collections::HashSet<u64> = (0..1000).map(|i| episode_seed(0, i)).collect();
        assert_eq!(seeds.len(), 1000);
        assert_ne!(episode_seed(0, 1), episode_seed(1, 0));
    }

    #[test]
    fn wrap_angle_range() {
        for a in [-10.0f32, -PI, 0.0, PI, 3.5, 10.0] {
            let w = wrap_angle(a);
            assert!(w > -PI - 1e-6 && w <= PI + 1e-6, "{a} -> {w}");
            assert!(((w - a) / TAU - ((w - a) / TAU).round()).abs() < 1e-5);
        }
    }
}
