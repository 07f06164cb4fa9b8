//! Expert-labelled demonstrations for the dataset writer: a closed-loop run at zero latency (one
//! decision per control period), rendered lazily frame by frame, each frame labelled with the
//! expert's command at the state it shows. The run is the expert's own, or a learned policy's
//! (DAgger: the expert labels the states the policy itself visits).

use super::config::SimConfig;
use super::episode::EpisodeSpec;
use super::expert::{expert_command, ExpertPolicy};
use super::render::Renderer;
use super::robot::RobotState;
use super::runner::{run_episode, Latency, Observation, RunResult, SimPolicy};
use crate::action::Action;
use crate::policy::Decision;
use crate::Result;
use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Duration;

/// One demonstration step: what the camera saw and what the expert commanded.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Step index within the episode, from 0.
    pub index: usize,
    /// Simulated capture time (index * control period).
    pub time_s: f32,
    pub frame: RgbImage,
    /// True robot state at capture (privileged; for datasets that record state).
    pub state: RobotState,
    pub instruction: String,
    pub action: Action,
    /// True on the last step: the run stopped at the goal (or the episode timed out, which
    /// [`ExpertDemo::success`] tells).
    pub done: bool,
}

/// A run on one episode and the expert's labels along it; frames are rendered only when `steps`
/// is iterated.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertDemo {
    pub spec: EpisodeSpec,
    pub result: RunResult,
}

impl ExpertDemo {
    /// Runs the expert (cheap: no rendering), perturbed when `expert.perturb_angular` is set.
    pub fn new(spec: EpisodeSpec, cfg: &SimConfig) -> Result<Self> {
        let latency = Latency::Fixed(Duration::ZERO);
        let result = if cfg.expert.perturb_angular > 0.0 {
            run_episode(&spec, cfg, &mut PerturbedExpert::new(&spec, cfg), latency)?
        } else {
            run_episode(&spec, cfg, &mut ExpertPolicy::new(cfg), latency)?
        };
        Ok(ExpertDemo { spec, result })
    }

    /// `policy` drives at zero latency; [`ExpertDemo::steps`] labels the states it reached with the
    /// expert's commands (one DAgger rollout).
    pub fn relabel<P: SimPolicy + ?Sized>(
        spec: EpisodeSpec,
        cfg: &SimConfig,
        policy: &mut P,
    ) -> Result<Self> {
        let result = run_episode(&spec, cfg, policy, Latency::Fixed(Duration::ZERO))?;
        Ok(ExpertDemo { spec, result })
    }

    /// Whether the run reached the goal; the writer should skip expert demos that did not (a
    /// policy's failed run is kept: its states are the ones DAgger needs labelled).
    pub fn success(&self) -> bool {
        self.result.success
    }

    pub fn len(&self) -> usize {
        self.result.decisions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.result.decisions.is_empty()
    }

    /// The steps with frames rendered at `cfg.image_size` through `cfg.camera`: the same
    /// frames a camera policy would get at these states in [`run_episode`].
    pub fn steps<'a>(&'a self, cfg: &'a SimConfig) -> impl ExactSizeIterator<Item = Step> + 'a {
        let renderer = Renderer::new(&self.spec.world, cfg.image_size, &cfg.camera);
        let last = self.len().saturating_sub(1);
        self.result
            .decisions
            .iter()
            .enumerate()
            .map(move |(index, d)| Step {
                index,
                time_s: d.captured_s,
                frame: renderer.render(d.state.pose, index as u64),
                state: d.state,
                instruction: self.spec.instruction.clone(),
                // The expert's command at the state, not the perturbed one that was executed.
                action: expert_command(&self.spec, d.state.pose, cfg),
                done: index == last,
            })
    }
}

/// The expert driving with a held random turn-rate perturbation added to what it executes
/// (see `ExpertConfig::perturb_angular`). Once the expert stops, so does the perturbation, so
/// a demonstration still ends at rest on the goal.
struct PerturbedExpert {
    expert: ExpertPolicy,
    rng: ChaCha8Rng,
    amplitude: f32,
    max_angular: f32,
    offset: f32,
    /// Decisions left before a new offset is drawn.
    left: u64,
    hold: u64,
}

impl PerturbedExpert {
    fn new(spec: &EpisodeSpec, cfg: &SimConfig) -> Self {
        // Decisions per perturbation (the slack keeps 0.5 / 0.1 at 5 in f32).
        let hold = (cfg.expert.perturb_hold_s / cfg.control_period_s - 1e-4)
            .ceil()
            .max(1.0) as u64;
        PerturbedExpert {
            expert: ExpertPolicy::new(cfg),
            // Its own stream: the episode's layout draws stay as they were.
            rng: ChaCha8Rng::seed_from_u64(spec.seed ^ 0xD1A7_5EED),
            amplitude: cfg.expert.perturb_angular,
            max_angular: cfg.robot.max_angular,
            offset: 0.0,
            left: 0,
            hold,
        }
    }
}

impl SimPolicy for PerturbedExpert {
    fn needs_frame(&self) -> bool {
        false
    }

    fn decide(&mut self, obs: &Observation<'_>) -> Result<Decision> {
        let mut d = self.expert.decide(obs)?;
        if self.left == 0 {
            self.offset = self.rng.random_range(-self.amplitude..=self.amplitude);
            self.left = self.hold;
        }
        self.left -= 1;
        if d.action != Action::ZERO {
            d.action.angular_z =
                (d.action.angular_z + self.offset).clamp(-self.max_angular, self.max_angular);
        }
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{episode_seed, sample_episode, Task};
    use sha2::{Digest, Sha256};

    fn cfg() -> SimConfig {
        SimConfig {
            image_size: 48,
            ..SimConfig::default()
        }
    }

    /// Digest of every byte a dataset writer would get for the episode.
    fn digest(seed: u64) -> Vec<u8> {
        let cfg = cfg();
        let demo = ExpertDemo::new(sample_episode(seed, &cfg).unwrap(), &cfg).unwrap();
        let mut h = Sha256::new();
        for s in demo.steps(&cfg) {
            h.update(s.frame.as_raw());
            h.update(s.instruction.as_bytes());
            h.update(s.action.linear_x.to_le_bytes());
            h.update(s.action.angular_z.to_le_bytes());
            h.update([s.done as u8]);
        }
        h.finalize().to_vec()
    }

    #[test]
    fn synthesis_is_deterministic() {
        let seeds: Vec<u64> = (0..3).map(|i| episode_seed(99, i)).collect();
        for &s in &seeds {
            assert_eq!(digest(s), digest(s));
        }
        assert_ne!(digest(seeds[0]), digest(seeds[1]));
    }

    #[test]
    fn steps_are_a_clean_demonstration() {
        let cfg = cfg();
        for i in 0..8 {
            let spec = sample_episode(episode_seed(5, i), &cfg).unwrap();
            let task = spec.task;
            let demo = ExpertDemo::new(spec, &cfg).unwrap();
            assert!(demo.success(), "episode {i}");
            let steps: Vec<Step> = demo.steps(&cfg).collect();
            assert_eq!(steps.len(), demo.len());
            for (k, s) in steps.iter().enumerate() {
                assert_eq!(s.index, k);
                assert!((s.time_s - k as f32 * cfg.control_period_s).abs() < 1e-4);
                assert_eq!(s.done, k + 1 == steps.len());
                assert_eq!(s.frame.dimensions(), (48, 48));
                assert_eq!(s.instruction, demo.spec.instruction);
                assert!(s.action.linear_x.abs() <= cfg.robot.max_linear);
                assert!(s.action.angular_z.abs() <= cfg.robot.max_angular);
            }
            let last = steps.last().unwrap();
            assert_eq!(last.action, Action::ZERO, "episode {i} ends with a stop");
            if let Task::GoTo(_) = task {
                assert!(steps.iter().any(|s| s.action.linear_x > 0.1));
            }
        }
    }

    #[test]
    fn perturbed_demonstrations_label_the_experts_command_and_still_succeed() {
        let clean = cfg();
        let mut noisy = cfg();
        noisy.expert.perturb_angular = 1.0;
        let (mut turning_clean, mut turning_noisy, mut frames_clean, mut frames_noisy) =
            (0, 0, 0, 0);
        let mut executed_differs = false;
        for i in 0..8 {
            let seed = episode_seed(5, i);
            for (c, turning, frames) in [
                (&clean, &mut turning_clean, &mut frames_clean),
                (&noisy, &mut turning_noisy, &mut frames_noisy),
            ] {
                let spec = sample_episode(seed, c).unwrap();
                let demo = ExpertDemo::new(spec, c).unwrap();
                assert!(demo.success(), "episode {i}");
                let steps: Vec<Step> = demo.steps(c).collect();
                assert_eq!(steps.last().unwrap().action, Action::ZERO);
                for (s, d) in steps.iter().zip(&demo.result.decisions) {
                    if c.expert.perturb_angular == 0.0 {
                        // Unperturbed, the label is what was executed: datasets as before.
                        assert_eq!(s.action, d.action, "episode {i} step {}", s.index);
                    } else {
                        // Perturbed, only the turn rate differs, by at most the amplitude.
                        assert_eq!(s.action.linear_x, d.action.linear_x);
                        let gap = (s.action.angular_z - d.action.angular_z).abs();
                        assert!(gap <= c.expert.perturb_angular + 1e-6, "{gap}");
                        executed_differs |= gap > 0.0;
                    }
                }
                *turning += steps
                    .iter()
                    .filter(|s| s.action.angular_z.abs() > 0.1)
                    .count();
                *frames += steps.len();
            }
        }
        assert!(executed_differs, "the perturbation never changed a command");
        // Clean demonstrations face the target most of the time; perturbed ones keep turning.
        let share = |t: usize, n: usize| t as f32 / n as f32;
        assert!(share(turning_clean, frames_clean) < 0.2);
        assert!(share(turning_noisy, frames_noisy) > 0.4);
        let mut bad = cfg();
        bad.expert.perturb_angular = 2.0;
        let msg = bad.validate().unwrap_err().to_string();
        assert!(msg.contains("expert.perturb_angular"), "{msg}");
    }
}
