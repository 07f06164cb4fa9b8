//! The synthetic world: a differential-drive robot in a walled room with coloured cubes
//! and balls, a first-person camera, instructions from templates, a privileged expert
//! that makes demonstrations, and a closed-loop runner that evaluates any policy.
//!
//! Everything is deterministic given a seed and a [`SimConfig`] (defaults documented on
//! its fields). Physics runs at 100 Hz ([`TICK_S`]); the expert decides every
//! `control_period_s` (0.1 s). Dataset writer:
//!
//! ```no_run
//! use litevla::sim::{episode_seed, sample_episode, ExpertDemo, SimConfig};
//! let cfg = SimConfig { image_size: 512, ..SimConfig::default() };
//! for i in 0..10 {
//!     let demo = ExpertDemo::new(sample_episode(episode_seed(42, i), &cfg)?, &cfg)?;
//!     if !demo.success() { continue; }
//!     for step in demo.steps(&cfg) {
//!         let _ = (step.index, &step.frame, &step.instruction, step.action, step.done);
//!     }
//! }
//! # Ok::<(), litevla::Error>(())
//! ```
//!
//! Evaluation: `run_episode(&spec, &cfg, &mut policy, Latency::Measured)` for any
//! [`crate::policy::Policy`], or with [`ExpertPolicy`] for the upper bound; then
//! [`summarize`] and [`write_trajectory_svg`].

mod baseline;
mod config;
pub mod dagger;
mod demo;
mod episode;
pub mod eval;
mod expert;
mod plot;
pub mod qa;
mod render;
mod robot;
mod runner;
pub mod synth;
mod world;

pub use baseline::ConstantPolicy;
pub use config::{
    CameraConfig, ExpertConfig, RobotConfig, RoomConfig, SimConfig, TaskConfig, TICK_S, WORLD_FILE,
};
pub use demo::{ExpertDemo, Step};
pub use episode::{
    episode_seed, sample_episode, EpisodeSpec, Task, GOTO_TEMPLATES, STOP_INSTRUCTIONS,
};
pub use expert::{expert_command, ExpertPolicy};
pub use plot::{trajectory_svg, write_trajectory_svg};
pub use render::Renderer;
pub use robot::{clamp_command, RobotState};
pub use runner::{
    run_episode, summarize, CollisionRecord, DecisionRecord, EvalSummary, Latency, Observation,
    PathPoint, RunResult, SimPolicy,
};
pub use world::{
    Appearance, Color, Contact, FloorPattern, Object, Pose, Shape, WallPattern, World,
};
