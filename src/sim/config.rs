//! Every tunable of the synthetic world, with documented defaults. The whole struct is
//! serializable so a dataset manifest can record exactly which world made it.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Configuration of the world, the robot, the camera, the tasks and the expert.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Side of the square camera image in pixels (512 for SmolVLM-256M, 256 for the tiny
    /// demo model). Default 256.
    pub image_size: u32,
    /// Seconds between decisions: the expert's demonstration rate, and the fastest a policy
    /// is asked in closed loop. Default 0.1 (10 Hz).
    pub control_period_s: f32,
    /// Time limit of one episode in simulated seconds. Default 30.
    pub max_episode_s: f32,
    pub camera: CameraConfig,
    pub robot: RobotConfig,
    pub room: RoomConfig,
    pub task: TaskConfig,
    pub expert: ExpertConfig,
}

/// Pinhole camera mounted on the robot's centre, looking forward.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Horizontal (= vertical, the image is square) field of view. Default 80 degrees.
    pub hfov_deg: f32,
    /// Height of the optical centre above the floor. Default 0.30 m.
    pub height_m: f32,
    /// Tilt; negative looks down. Default -8 degrees.
    pub pitch_deg: f32,
    /// Sensor noise: each channel of each pixel moves by a uniform integer in
    /// [-noise, noise] (8-bit levels), fresh every frame. Off by default because any
    /// noise makes PNG frames about 4x larger (512 px: ~340 KiB instead of ~80 KiB).
    /// Default 0.
    pub noise: u8,
}

/// A disc-shaped differential-drive robot with velocity and acceleration limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    /// Footprint radius used for collisions and goal distance. Default 0.18 m.
    pub radius_m: f32,
    /// |linear_x| limit. Default 0.5 m/s.
    pub max_linear: f32,
    /// |angular_z| limit. Default 1.5 rad/s.
    pub max_angular: f32,
    /// Linear acceleration limit. Default 1.0 m/s^2.
    pub max_linear_accel: f32,
    /// Angular acceleration limit. Default 4.0 rad/s^2.
    pub max_angular_accel: f32,
}

/// Room size and object count, sampled uniformly per episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoomConfig {
    /// Smallest side of the rectangular room. Default 4.0 m.
    pub min_size_m: f32,
    /// Largest side. Default 6.0 m.
    pub max_size_m: f32,
    /// Fewest objects, each a distinct (colour, shape). Default 3.
    pub min_objects: usize,
    /// Most objects (at most 8: 4 colours x 2 shapes). Default 5.
    pub max_objects: usize,
    /// Draw floor and wall textures, colours and lighting per episode (domain
    /// randomization). Off: every room has the same neutral look, so only the layout
    /// varies (the tiny demo model learns that from few frames). Default true.
    pub randomize_appearance: bool,
}

/// What counts as success, and how tasks are drawn.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskConfig {
    /// Success: the robot comes to rest with its edge within this gap of the target's
    /// footprint. Default 0.30 m.
    pub goal_radius_m: f32,
    /// Fraction of episodes whose instruction is "stop". Default 0.1.
    pub stop_fraction: f32,
    /// Length of a "stop" episode; success when the robot has not moved. Default 2.0 s.
    pub stop_hold_s: f32,
    /// The start heading is the bearing to the target plus at most this much, so the
    /// target starts in view (half the field of view is 40 degrees). Default 30 degrees.
    pub max_start_bearing_deg: f32,
    /// Smallest start distance between robot edge and target footprint. Default 1.0 m.
    pub min_start_gap_m: f32,
    /// "At rest" means |v| and the commanded |v| below this. Default 0.02 m/s.
    pub rest_linear: f32,
    /// ... and |omega| below this. Default 0.05 rad/s.
    pub rest_angular: f32,
}

/// Gains of the privileged expert controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExpertConfig {
    /// The expert commands zero once the gap to the target is below this. Default 0.15 m
    /// (half the goal radius, leaving margin for latency).
    pub stop_gap_m: f32,
    /// omega = gain * heading error, clipped. Default 2.5 1/s.
    pub heading_gain: f32,
    /// Speed ramps down linearly over this gap before `stop_gap_m`. Default 0.8 m.
    pub slow_down_m: f32,
    /// Floor of the forward speed while approaching. Default 0.08 m/s.
    pub min_speed: f32,
    /// Above this heading error the expert turns in place. Default 45 degrees.
    pub turn_in_place_deg: f32,
    /// Walls and other objects closer than this push the heading away. Default 0.35 m.
    pub avoid_m: f32,
    /// Strength of that push. Default 0.15.
    pub avoid_gain: f32,
    /// Demonstrations only (`data synth`): while the expert drives, the robot executes its
    /// turn rate plus a perturbation drawn uniformly from [-this, this] rad/s and held for
    /// `perturb_hold_s`, and the frame's label stays the expert's command at the state it
    /// reached (noise injection, as in DART). Without it the expert keeps the target dead
    /// ahead, about 90 % of the turn-rate labels are zero, and a policy that never steers
    /// fits them. Default 0 (off).
    pub perturb_angular: f32,
    /// How long one perturbation is held. Default 0.5 s.
    pub perturb_hold_s: f32,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            image_size: 256,
            control_period_s: 0.1,
            max_episode_s: 30.0,
            camera: CameraConfig::default(),
            robot: RobotConfig::default(),
            room: RoomConfig::default(),
            task: TaskConfig::default(),
            expert: ExpertConfig::default(),
        }
    }
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            hfov_deg: 80.0,
            height_m: 0.30,
            pitch_deg: -8.0,
            noise: 0,
        }
    }
}

impl Default for RobotConfig {
    fn default() -> Self {
        RobotConfig {
            radius_m: 0.18,
            max_linear: 0.5,
            max_angular: 1.5,
            max_linear_accel: 1.0,
            max_angular_accel: 4.0,
        }
    }
}

impl Default for RoomConfig {
    fn default() -> Self {
        RoomConfig {
            min_size_m: 4.0,
            max_size_m: 6.0,
            min_objects: 3,
            max_objects: 5,
            randomize_appearance: true,
        }
    }
}

impl Default for TaskConfig {
    fn default() -> Self {
        TaskConfig {
            goal_radius_m: 0.30,
            stop_fraction: 0.1,
            stop_hold_s: 2.0,
            max_start_bearing_deg: 30.0,
            min_start_gap_m: 1.0,
            rest_linear: 0.02,
            rest_angular: 0.05,
        }
    }
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            stop_gap_m: 0.15,
            heading_gain: 2.5,
            slow_down_m: 0.8,
            min_speed: 0.08,
            turn_in_place_deg: 45.0,
            avoid_m: 0.35,
            avoid_gain: 0.15,
            perturb_angular: 0.0,
            perturb_hold_s: 0.5,
        }
    }
}

/// The world config a synthesized dataset records beside its frames.
pub const WORLD_FILE: &str = "world.toml";

impl SimConfig {
    /// Reads a TOML world config (any subset of the fields; the rest keep their defaults).
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::fsutil::read_text(path)?;
        let cfg: SimConfig = toml::from_str(&text).map_err(|e| Error::Config {
            path: path.display().to_string(),
            msg: e.to_string(),
        })?;
        cfg.validate().map_err(|e| Error::Config {
            path: path.display().to_string(),
            msg: e.to_string(),
        })?;
        Ok(cfg)
    }

    /// The world of a dataset made by `data synth`: its `world.toml`, else the defaults at
    /// the dataset's frame size.
    pub fn of_dataset(dir: &Path, image_size: u32) -> Result<Self> {
        let path = dir.join(WORLD_FILE);
        if path.exists() {
            return Self::load(&path);
        }
        Ok(SimConfig {
            image_size,
            ..SimConfig::default()
        })
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the world config serializes")
    }

    /// Rejects values the world cannot run with, naming the field.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("control_period_s", self.control_period_s),
            ("max_episode_s", self.max_episode_s),
            ("camera.hfov_deg", self.camera.hfov_deg),
            ("camera.height_m", self.camera.height_m),
            ("robot.radius_m", self.robot.radius_m),
            ("robot.max_linear", self.robot.max_linear),
            ("robot.max_angular", self.robot.max_angular),
            ("robot.max_linear_accel", self.robot.max_linear_accel),
            ("robot.max_angular_accel", self.robot.max_angular_accel),
            ("room.min_size_m", self.room.min_size_m),
            ("task.goal_radius_m", self.task.goal_radius_m),
            ("task.stop_hold_s", self.task.stop_hold_s),
            ("task.rest_linear", self.task.rest_linear),
            ("task.rest_angular", self.task.rest_angular),
            ("expert.heading_gain", self.expert.heading_gain),
            ("expert.slow_down_m", self.expert.slow_down_m),
            ("expert.min_speed", self.expert.min_speed),
            ("expert.avoid_m", self.expert.avoid_m),
            ("expert.perturb_hold_s", self.expert.perturb_hold_s),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(format!(
                    "{name} must be a positive number, got {v}"
                )));
            }
        }
        if self.image_size < 16 || self.image_size > 4096 {
            return Err(invalid(format!(
                "image_size must be in 16..=4096, got {}",
                self.image_size
            )));
        }
        if self.camera.hfov_deg >= 170.0 {
            return Err(invalid("camera.hfov_deg must be below 170".into()));
        }
        if self.room.max_size_m < self.room.min_size_m {
            return Err(invalid("room.max_size_m must be >= room.min_size_m".into()));
        }
        if self.room.min_size_m < 2.5 {
            return Err(invalid("room.min_size_m must be at least 2.5 m".into()));
        }
        if self.room.min_objects == 0
            || self.room.max_objects < self.room.min_objects
            || self.room.max_objects > 8
        {
            return Err(invalid(
                "room objects need 1 <= min_objects <= max_objects <= 8".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.task.stop_fraction) {
            return Err(invalid("task.stop_fraction must be in [0, 1]".into()));
        }
        if !(0.0..self.task.goal_radius_m).contains(&self.expert.stop_gap_m) {
            return Err(invalid(
                "expert.stop_gap_m must be in [0, task.goal_radius_m)".into(),
            ));
        }
        let p = self.expert.perturb_angular;
        if !(p.is_finite() && (0.0..=self.robot.max_angular).contains(&p)) {
            return Err(invalid(format!(
                "expert.perturb_angular must be in [0, robot.max_angular], got {p}"
            )));
        }
        if self.expert.min_speed > self.robot.max_linear {
            return Err(invalid(
                "expert.min_speed must not exceed robot.max_linear".into(),
            ));
        }
        Ok(())
    }

    /// Physics ticks (100 Hz) between decisions.
    pub(crate) fn period_ticks(&self) -> u64 {
        seconds_to_ticks(self.control_period_s).max(1)
    }
}

/// The simulator integrates at 100 Hz; commands are held between ticks.
pub const TICK_S: f32 = 0.01;

/// Rounds up, so a latency is never applied early.
pub(crate) fn seconds_to_ticks(s: f32) -> u64 {
    // The small slack keeps 0.1 s at 10 ticks despite 0.1/0.01 = 10.000001 in f32.
    ((s / TICK_S) - 1e-4).ceil().max(0.0) as u64
}

fn invalid(msg: String) -> Error {
    Error::Invalid(format!("sim config: {msg}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip() {
        let cfg = SimConfig::default();
        cfg.validate().unwrap();
        let json = serde_json::to_string(&cfg).unwrap();
        assert_eq!(serde_json::from_str::<SimConfig>(&json).unwrap(), cfg);
        assert_eq!(cfg.period_ticks(), 10);
    }

    #[test]
    fn bad_values_name_the_field() {
        let mut cfg = SimConfig::default();
        cfg.robot.max_linear = f32::NAN;
        let msg = cfg.validate().unwrap_err().to_string();
        assert!(msg.contains("robot.max_linear"), "{msg}");
        let mut cfg = SimConfig::default();
        cfg.room.max_objects = 9;
        assert!(cfg.validate().is_err());
        let err = serde_json::from_str::<SimConfig>(r#"{"imagesize": 3}"#).unwrap_err();
        assert!(err.to_string().contains("imagesize"), "{err}");
    }

    #[test]
    fn ticks_round_up() {
        assert_eq!(seconds_to_ticks(0.0), 0);
        assert_eq!(seconds_to_ticks(0.15), 15);
        assert_eq!(seconds_to_ticks(0.151), 16);
        assert_eq!(seconds_to_ticks(1.0), 100);
    }
}
