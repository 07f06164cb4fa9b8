//! The room, its objects and its look: plain data, sampled once per episode.

use serde::{Deserialize, Serialize};

/// A planar pose: position in metres (room frame, origin at a corner, walls at x = 0,
/// x = width, y = 0, y = depth) and heading in radians (0 = +x, counter-clockwise).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub x: f32,
    pub y: f32,
    pub theta: f32,
}

impl Pose {
    pub fn distance(&self, other: &Pose) -> f32 {
        (self.x - other.x).hypot(self.y - other.y)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Color {
    Red,
    Green,
    Blue,
    Yellow,
}

impl Color {
    pub const ALL: [Color; 4] = [Color::Red, Color::Green, Color::Blue, Color::Yellow];

    pub fn name(self) -> &'static str {
        match self {
            Color::Red => "red",
            Color::Green => "green",
            Color::Blue => "blue",
            Color::Yellow => "yellow",
        }
    }

    /// Linear-light albedo: saturated, so no floor or wall (saturation <= 0.2) looks alike.
    pub(crate) fn albedo(self) -> [f32; 3] {
        match self {
            Color::Red => [0.80, 0.035, 0.03],
            Color::Green => [0.04, 0.50, 0.06],
            Color::Blue => [0.035, 0.10, 0.80],
            Color::Yellow => [0.85, 0.68, 0.03],
        }
    }

    /// sRGB for plots.
    pub(crate) fn plot_rgb(self) -> [u8; 3] {
        match self {
            Color::Red => [0xe0, 0x30, 0x2a],
            Color::Green => [0x2f, 0xa8, 0x3a],
            Color::Blue => [0x2a, 0x55, 0xe0],
            Color::Yellow => [0xf0, 0xc8, 0x1e],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    Cube,
    Ball,
}

impl Shape {
    pub const ALL: [Shape; 2] = [Shape::Cube, Shape::Ball];

    pub fn name(self) -> &'static str {
        match self {
            Shape::Cube => "cube",
            Shape::Ball => "ball",
        }
    }
}

/// An object resting on the floor. `size` is the cube's half edge or the ball's radius;
/// `yaw` turns a cube about the vertical axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Object {
    pub color: Color,
    pub shape: Shape,
    pub x: f32,
    pub y: f32,
    pub size: f32,
    pub yaw: f32,
}

impl Object {
    /// "red cube", as the instructions say it.
    pub fn name(&self) -> String {
        format!("{} {}", self.color.name(), self.shape.name())
    }

    pub fn height(&self) -> f32 {
        2.0 * self.size
    }

    /// Distance from a floor point to the object's footprint (0 inside): a disc for a
    /// ball, a turned square for a cube.
    pub fn footprint_distance(&self, x: f32, y: f32) -> f32 {
        let (dx, dy) = (x - self.x, y - self.y);
        match self.shape {
            Shape::Ball => (dx.hypot(dy) - self.size).max(0.0),
            Shape::Cube => {
                let (s, c) = self.yaw.sin_cos();
                let lx = (c * dx + s * dy).abs() - self.size;
                let ly = (-s * dx + c * dy).abs() - self.size;
                lx.max(0.0).hypot(ly.max(0.0))
            }
        }
    }

    /// Unit vector from the footprint's nearest point toward (x, y); for a point inside,
    /// from the centre.
    pub(crate) fn away_from(&self, x: f32, y: f32) -> [f32; 2] {
        let (dx, dy) = (x - self.x, y - self.y);
        let v = match self.shape {
            Shape::Ball => [dx, dy],
            Shape::Cube => {
                let (s, c) = self.yaw.sin_cos();
                let (lx, ly) = (c * dx + s * dy, -s * dx + c * dy);
                let qx = lx - lx.clamp(-self.size, self.size);
                let qy = ly - ly.clamp(-self.size, self.size);
                let (qx, qy) = if qx == 0.0 && qy == 0.0 {
                    (lx, ly)
                } else {
                    (qx, qy)
                };
                [c * qx - s * qy, s * qx + c * qy]
            }
        };
        normalize2(v)
    }

    /// Radius of a vertical cylinder about the centre that contains the object.
    pub(crate) fn bounding_radius(&self) -> f32 {
        match self.shape {
            Shape::Ball => self.size,
            Shape::Cube => self.size * std::f32::consts::SQRT_2,
        }
    }
}

pub(crate) fn normalize2(v: [f32; 2]) -> [f32; 2] {
    let n = v[0].hypot(v[1]);
    if n > 0.0 {
        [v[0] / n, v[1] / n]
    } else {
        [1.0, 0.0]
    }
}

/// How the floor is patterned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FloorPattern {
    Checker,
    Tiles,
    Planks,
}

/// How the walls are patterned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WallPattern {
    Plain,
    Panels,
    Dado,
}

/// Per-episode look: textures and lighting. Colours are linear light.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Appearance {
    pub floor_pattern: FloorPattern,
    /// Tile, checker or plank width in metres.
    pub floor_scale_m: f32,
    pub floor_a: [f32; 3],
    pub floor_b: [f32; 3],
    pub wall_pattern: WallPattern,
    /// Colour of each wall: x = 0, x = width, y = 0, y = depth.
    pub wall_colors: [[f32; 3]; 4],
    /// Second wall colour (panel seams, the lower part of a dado).
    pub wall_accent: [f32; 3],
    pub ceiling: [f32; 3],
    /// Unit vector toward the (directional) light.
    pub light_dir: [f32; 3],
    pub light_color: [f32; 3],
    pub ambient: f32,
    /// Multiplier before tone mapping.
    pub exposure: f32,
    /// Seeds the texture noise and the per-frame sensor noise.
    pub noise_seed: u32,
}

/// The static world of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    pub width: f32,
    pub depth: f32,
    pub wall_height: f32,
    pub objects: Vec<Object>,
    pub appearance: Appearance,
}

/// What a disc touched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "kind", content = "index")]
pub enum Contact {
    Wall,
    Object(usize),
}

impl World {
    /// Distance from a point to the nearest wall.
    pub fn wall_distance(&self, x: f32, y: f32) -> f32 {
        x.min(self.width - x).min(y).min(self.depth - y)
    }

    /// What a disc of `radius` centred at (x, y) overlaps, walls first.
    pub fn contact(&self, x: f32, y: f32, radius: f32) -> Option<Contact> {
        if self.wall_distance(x, y) < radius {
            return Some(Contact::Wall);
        }
        self.objects
            .iter()
            .position(|o| o.footprint_distance(x, y) < radius)
            .map(Contact::Object)
    }

    /// Walls as (distance, unit vector pointing into the room) from a point.
    pub(crate) fn walls_from(&self, x: f32, y: f32) -> [(f32, [f32; 2]); 4] {
        [
            (x, [1.0, 0.0]),
            (self.width - x, [-1.0, 0.0]),
            (y, [0.0, 1.0]),
            (self.depth - y, [0.0, -1.0]),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(yaw: f32) -> Object {
        Object {
            color: Color::Red,
            shape: Shape::Cube,
            x: 1.0,
            y: 1.0,
            size: 0.1,
            yaw,
        }
    }

    #[test]
    fn footprint_distance_of_turned_cube() {
        let c = cube(0.0);
        assert!((c.footprint_distance(1.5, 1.0) - 0.4).abs() < 1e-6);
        assert_eq!(c.footprint_distance(1.05, 0.95), 0.0);
        // Turned 45 degrees, the corner points along +x at sqrt(2) * 0.1.
        let c = cube(std::f32::consts::FRAC_PI_4);
        let d = c.footprint_distance(1.5, 1.0);
        assert!(
            (d - (0.5 - 0.1 * std::f32::consts::SQRT_2)).abs() < 1e-5,
            "{d}"
        );
        let a = c.away_from(1.5, 1.0);
        assert!((a[0] - 1.0).abs() < 1e-5 && a[1].abs() < 1e-5, "{a:?}");
    }

    #[test]
    fn contact_with_walls_and_objects() {
        let mut w = crate::sim::sample_episode(1, &crate::sim::SimConfig::default())
            .unwrap()
            .world;
        (w.width, w.depth) = (4.0, 3.0);
        w.objects = vec![cube(0.3)];
        assert_eq!(w.contact(0.1, 2.0, 0.18), Some(Contact::Wall));
        assert_eq!(w.contact(3.0, 2.9, 0.18), Some(Contact::Wall));
        assert_eq!(w.contact(1.2, 1.0, 0.18), Some(Contact::Object(0)));
        assert_eq!(w.contact(2.0, 2.0, 0.18), None);
    }
}
