//! The node's logic, apart from any transport: the newest-frame slot, the inference loop, the
//! heartbeat with its safety rules and limits, and the statistics. Time comes from a [`Clock`]
//! so that every safety rule is tested with a fake clock.

use super::config::NodeConfig;
use super::msg::{self, CmdMsg, Header, Time, Twist, TwistStamped};
use super::transport::{CmdPublisher, Transport};
use crate::action::Action;
use crate::policy::{Decision, Policy};
use crate::Result;
use image::RgbImage;
use std::collections::{HashSet, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Monotonic time since some start.
pub trait Clock: Send + Sync {
    fn now(&self) -> Duration;
}

pub struct SystemClock(Instant);

impl SystemClock {
    pub fn new() -> Self {
        SystemClock(Instant::now())
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now(&self) -> Duration {
        self.0.elapsed()
    }
}

/// A clock that moves only when told to.
#[derive(Default)]
pub struct FakeClock(Mutex<Duration>);

impl FakeClock {
    pub fn advance(&self, d: Duration) {
        *self.0.lock().unwrap() += d;
    }
}

impl Clock for FakeClock {
    fn now(&self) -> Duration {
        *self.0.lock().unwrap()
    }
}

/// A camera frame and when it arrived.
pub struct Frame {
    pub image: RgbImage,
    pub received: Duration,
}

#[derive(Default)]
struct SlotState {
    frame: Option<Frame>,
    newest: Option<Duration>,
    received: u64,
    dropped: u64,
    closed: bool,
}

/// Depth-1 mailbox between the camera callback and the inference thread: a new frame replaces
/// one that was not taken yet (counted as dropped), so memory stays at one frame whatever the
/// camera rate.
#[derive(Default)]
pub struct FrameSlot {
    state: Mutex<SlotState>,
    cv: Condvar,
}

impl FrameSlot {
    pub fn put(&self, frame: Frame) {
        let mut s = self.state.lock().unwrap();
        s.received += 1;
        s.newest = Some(frame.received);
        if s.frame.replace(frame).is_some() {
            s.dropped += 1;
        }
        self.cv.notify_one();
    }

    /// The newest frame, waiting up to `timeout`; `None` on timeout or once closed.
    pub fn take(&self, timeout: Duration) -> Option<Frame> {
        let s = self.state.lock().unwrap();
        let (mut s, _) = self
            .cv
            .wait_timeout_while(s, timeout, |s| s.frame.is_none() && !s.closed)
            .unwrap();
        if s.closed {
            return None;
        }
        s.frame.take()
    }

    pub fn close(&self) {
        self.state.lock().unwrap().closed = true;
        self.cv.notify_all();
    }

    /// Arrival time of the newest frame, taken or not.
    pub fn newest(&self) -> Option<Duration> {
        self.state.lock().unwrap().newest
    }

    /// (received, dropped)
    pub fn counts(&self) -> (u64, u64) {
        let s = self.state.lock().unwrap();
        (s.received, s.dropped)
    }
}

/// Why the heartbeat sends what it sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CmdState {
    /// No command yet: zero.
    Start,
    /// The policy's command, clamped and rate-limited.
    Running,
    /// The newest frame is older than `frame_timeout_s`: zero.
    StaleFrame,
    /// No command for `inference_timeout_s`: zero.
    InferenceTimeout,
    /// The parser refused the last output (or it was not finite): zero.
    Refused,
    /// The last inference failed: zero.
    Failed,
    /// Shutting down: zero.
    Shutdown,
}

#[derive(Debug, Clone, Copy)]
struct Latest {
    action: Action,
    at: Duration,
    state: CmdState,
}

/// Velocity and acceleration limits, symmetric around zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub max_speed: [f32; 2],
    /// Per second; 0 disables.
    pub max_accel: [f32; 2],
}

impl Limits {
    pub fn from_config(c: &NodeConfig) -> Self {
        Limits {
            max_speed: [c.max_linear_speed, c.max_angular_speed],
            max_accel: [c.max_linear_accel, c.max_angular_accel],
        }
    }

    /// Clamps `target` to the speed limits, then moves from `prev` towards it by at most
    /// `max_accel * dt`.
    pub fn apply(&self, prev: Action, target: Action, dt: Duration) -> Action {
        let (p, t) = (prev.to_array(), target.to_array());
        let mut out = [0.0f32; 2];
        for i in 0..2 {
            let v = t[i].clamp(-self.max_speed[i], self.max_speed[i]);
            out[i] = if self.max_accel[i] > 0.0 {
                let step = self.max_accel[i] * dt.as_secs_f32();
                v.clamp(p[i] - step, p[i] + step)
            } else {
                v
            };
        }
        Action::from_array(out)
    }
}

/// The heartbeat's decision: the latest valid command, or zero when a safety rule holds.
/// Safety zeros are immediate (not rate-limited): stopping must not wait for a ramp.
pub struct Controller {
    limits: Limits,
    frame_timeout: Duration,
    inference_timeout: Duration,
    latest: Option<Latest>,
    output: Action,
    last_tick: Option<Duration>,
    shutdown: bool,
}

impl Controller {
    pub fn new(cfg: &NodeConfig) -> Self {
        Controller {
            limits: Limits::from_config(cfg),
            frame_timeout: Duration::from_secs_f64(cfg.frame_timeout_s),
            inference_timeout: Duration::from_secs_f64(cfg.inference_timeout_s),
            latest: None,
            output: Action::ZERO,
            last_tick: None,
            shutdown: false,
        }
    }

    /// Records a policy answer produced at `at`.
    pub fn on_decision(&mut self, d: &Decision, at: Duration) {
        let finite = d.action.linear_x.is_finite() && d.action.angular_z.is_finite();
        let state = if d.refused.is_some() || !finite {
            CmdState::Refused
        } else {
            CmdState::Running
        };
        self.latest = Some(Latest {
            action: d.action,
            at,
            state,
        });
    }

    /// Records a failed inference at `at`.
    pub fn on_failure(&mut self, at: Duration) {
        self.latest = Some(Latest {
            action: Action::ZERO,
            at,
            state: CmdState::Failed,
        });
    }

    pub fn shutdown(&mut self) {
        self.shutdown = true;
    }

    /// The command to send at `now`, given the arrival time of the newest frame.
    pub fn tick(&mut self, now: Duration, newest_frame: Option<Duration>) -> (Action, CmdState) {
        let dt = self
            .last_tick
            .map_or(Duration::ZERO, |t| now.saturating_sub(t));
        self.last_tick = Some(now);
        let stale = newest_frame.is_none_or(|f| now.saturating_sub(f) > self.frame_timeout);
        let state = match self.latest {
            _ if self.shutdown => CmdState::Shutdown,
            None => CmdState::Start,
            Some(_) if stale => CmdState::StaleFrame,
            Some(l) if now.saturating_sub(l.at) > self.inference_timeout => {
                CmdState::InferenceTimeout
            }
            Some(l) => l.state,
        };
        self.output = match (state, self.latest) {
            (CmdState::Running, Some(l)) => self.limits.apply(self.output, l.action, dt),
            _ => Action::ZERO,
        };
        (self.output, state)
    }
}

/// Nearest-rank percentile of unsorted samples (zero for none).
pub fn percentile(samples: &[Duration], q: f64) -> Duration {
    let mut v = samples.to_vec();
    v.sort_unstable();
    crate::stats::nearest_rank(&v, q)
}

/// The last `cap` samples, for percentiles over a bounded memory.
#[derive(Debug, Clone)]
pub struct Window {
    cap: usize,
    v: VecDeque<Duration>,
}

impl Window {
    pub fn new(cap: usize) -> Self {
        Window {
            cap,
            v: VecDeque::with_capacity(cap),
        }
    }

    pub fn push(&mut self, d: Duration) {
        if self.v.len() == self.cap {
            self.v.pop_front();
        }
        self.v.push_back(d);
    }

    pub fn percentile(&self, q: f64) -> Duration {
        percentile(&self.v.iter().copied().collect::<Vec<_>>(), q)
    }

    pub fn len(&self) -> usize {
        self.v.len()
    }

    pub fn is_empty(&self) -> bool {
        self.v.is_empty()
    }
}

/// What a run measured; `litevla run --stats FILE` writes it as JSON.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Report {
    pub duration_s: f64,
    pub heartbeats: u64,
    pub publish_failures: u64,
    pub heartbeat_interval_p50_ms: f64,
    pub heartbeat_interval_p99_ms: f64,
    pub heartbeat_interval_max_ms: f64,
    pub inferences: u64,
    pub inference_hz: f64,
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    pub refusals: u64,
    pub failures: u64,
    pub frames_received: u64,
    pub frames_dropped: u64,
    pub frames_rejected: u64,
    /// Heartbeat ticks spent in each state.
    pub ticks_by_state: std::collections::BTreeMap<String, u64>,
    /// Resident set size at the end and its peak (Linux `/proc/self/status`), KiB.
    pub rss_kib: Option<u64>,
    pub rss_peak_kib: Option<u64>,
}

#[derive(Default)]
struct InferStats {
    inferences: u64,
    refusals: u64,
    failures: u64,
    latency: Option<Window>,
}

const LATENCY_WINDOW: usize = 1024;
/// About ten minutes of intervals at 100 Hz.
const INTERVAL_WINDOW: usize = 60_000;
/// Zero commands sent on shutdown, one per heartbeat period.
pub const SHUTDOWN_ZEROS: usize = 5;
/// How long the inference thread waits for a frame before checking for shutdown.
const FRAME_WAIT: Duration = Duration::from_millis(50);

/// The node's shared state; the transport's callbacks and the two threads call into it.
pub struct Node {
    cfg: NodeConfig,
    clock: Arc<dyn Clock>,
    slot: FrameSlot,
    controller: Mutex<Controller>,
    instruction: Mutex<Option<String>>,
    infer: Mutex<InferStats>,
    rejected: Mutex<(u64, HashSet<String>)>,
}

impl Node {
    pub fn new(cfg: NodeConfig, clock: Arc<dyn Clock>) -> Arc<Self> {
        Arc::new(Node {
            controller: Mutex::new(Controller::new(&cfg)),
            instruction: Mutex::new(cfg.instruction.clone()),
            cfg,
            clock,
            slot: FrameSlot::default(),
            infer: Mutex::new(InferStats {
                latency: Some(Window::new(LATENCY_WINDOW)),
                ..Default::default()
            }),
            rejected: Mutex::default(),
        })
    }

    pub fn config(&self) -> &NodeConfig {
        &self.cfg
    }

    /// A frame that cannot be converted is dropped; each distinct problem is logged once.
    fn accept(&self, frame: Result<RgbImage>) {
        match frame {
            Ok(image) => self.slot.put(Frame {
                image,
                received: self.clock.now(),
            }),
            Err(e) => {
                let mut r = self.rejected.lock().unwrap();
                r.0 += 1;
                let msg = e.to_string();
                if r.1.insert(msg.clone()) {
                    tracing::warn!("camera frame rejected: {msg}");
                }
            }
        }
    }

    pub fn on_image(&self, m: &msg::Image) {
        self.accept(msg::image_to_rgb(m));
    }

    pub fn on_compressed(&self, m: &msg::CompressedImage) {
        self.accept(msg::compressed_to_rgb(m));
    }

    pub fn on_instruction(&self, text: String) {
        tracing::info!("instruction: {text:?}");
        *self.instruction.lock().unwrap() = Some(text);
    }

    /// Runs the policy on the newest frame, if one arrives within `wait` and an instruction is
    /// known. Returns whether it ran.
    pub fn infer_once(&self, policy: &mut dyn Policy, wait: Duration) -> bool {
        let Some(frame) = self.slot.take(wait) else {
            return false;
        };
        let Some(instruction) = self.instruction.lock().unwrap().clone() else {
            return false;
        };
        let t0 = Instant::now();
        let result = policy.act(&frame.image, &instruction);
        let latency = t0.elapsed();
        let at = self.clock.now();
        let mut st = self.infer.lock().unwrap();
        st.inferences += 1;
        if let Some(w) = st.latency.as_mut() {
            w.push(latency);
        }
        match result {
            Ok(d) => {
                if let Some(why) = &d.refused {
                    st.refusals += 1;
                    tracing::debug!("output refused: {why}");
                }
                self.controller.lock().unwrap().on_decision(&d, at);
            }
            Err(e) => {
                st.failures += 1;
                tracing::warn!("inference failed: {e}");
                self.controller.lock().unwrap().on_failure(at);
            }
        }
        true
    }

    /// One heartbeat: the message to publish now.
    pub fn tick(&self) -> (CmdMsg, CmdState) {
        let (a, state) = self
            .controller
            .lock()
            .unwrap()
            .tick(self.clock.now(), self.slot.newest());
        let twist = Twist::planar(a);
        let msg = if self.cfg.stamped {
            CmdMsg::Stamped(TwistStamped {
                header: Header {
                    stamp: Time::now(),
                    frame_id: self.cfg.frame_id.clone(),
                },
                twist,
            })
        } else {
            CmdMsg::Twist(twist)
        };
        (msg, state)
    }

    pub fn begin_shutdown(&self) {
        self.controller.lock().unwrap().shutdown();
        self.slot.close();
    }

    fn status_line(&self, since: &mut (Duration, u64)) -> String {
        let now = self.clock.now();
        let st = self.infer.lock().unwrap();
        let dt = now.saturating_sub(since.0).as_secs_f64();
        let hz = if dt > 0.0 {
            (st.inferences - since.1) as f64 / dt
        } else {
            0.0
        };
        *since = (now, st.inferences);
        let lat = st.latency.as_ref().expect("latency window");
        let (received, dropped) = self.slot.counts();
        format!(
            "status: inference {hz:.1} Hz, latency p50 {:.0} ms p99 {:.0} ms, frames {received} \
             (dropped {dropped}, rejected {}), refusals {}, failures {}",
            ms(lat.percentile(0.5)),
            ms(lat.percentile(0.99)),
            self.rejected.lock().unwrap().0,
            st.refusals,
            st.failures
        )
    }

    /// Subscribes, starts the inference thread and runs the heartbeat on this thread until
    /// `stop` is set; then sends [`SHUTDOWN_ZEROS`] zeros and returns what it measured.
    pub fn run(
        self: &Arc<Self>,
        transport: &mut dyn Transport,
        mut policy: Box<dyn Policy + Send>,
        stop: Arc<AtomicBool>,
    ) -> Result<Report> {
        let cfg = &self.cfg;
        let mut publisher = transport.advertise_cmd(&cfg.cmd_vel_topic, cfg.stamped)?;
        // Zero before anything else can happen.
        let (zero, _) = self.tick();
        publisher.publish(&zero)?;
        let n = Arc::clone(self);
        transport.subscribe_image(&cfg.image_topic, Box::new(move |m| n.on_image(&m)))?;
        if let Some(t) = &cfg.compressed_image_topic {
            let n = Arc::clone(self);
            transport.subscribe_compressed_image(t, Box::new(move |m| n.on_compressed(&m)))?;
        }
        if let Some(t) = &cfg.instruction_topic {
            let n = Arc::clone(self);
            transport.subscribe_string(t, Box::new(move |s| n.on_instruction(s)))?;
        }

        let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
        let n = Arc::clone(self);
        let stop_infer = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("inference".into())
            .spawn(move || {
                while !stop_infer.load(Ordering::Relaxed) {
                    n.infer_once(policy.as_mut(), FRAME_WAIT);
                }
                let _ = done_tx.send(());
            })
            .map_err(|e| crate::Error::Invalid(format!("starting the inference thread: {e}")))?;

        let t_start = Instant::now();
        let mut report = Report::default();
        let mut intervals = Window::new(INTERVAL_WINDOW);
        let mut counts = std::collections::HashMap::<CmdState, u64>::new();
        let period = cfg.period();
        let status_every = Duration::from_secs_f64(cfg.status_interval_s);
        let mut next_status = t_start + status_every;
        let mut since = (self.clock.now(), 0);
        let mut last_state = CmdState::Start;
        let mut last_sent: Option<Instant> = None;
        let mut next = Instant::now();
        let mut beat = |msg: &CmdMsg, publisher: &mut Box<dyn CmdPublisher>| {
            let now = Instant::now();
            if let Some(prev) = last_sent.replace(now) {
                intervals.push(now - prev);
            }
            report.heartbeats += 1;
            if let Err(e) = publisher.publish(msg) {
                report.publish_failures += 1;
                tracing::debug!("publish failed: {e}");
            }
        };
        while !stop.load(Ordering::Relaxed) {
            // Absolute deadlines: a late tick does not shift the ones after it; missed ticks
            // are skipped rather than bunched.
            next += period;
            let now = Instant::now();
            if next > now {
                std::thread::sleep(next - now);
            } else {
                next = now;
            }
            let (msg, state) = self.tick();
            *counts.entry(state).or_default() += 1;
            if state != last_state {
                tracing::info!("command state {last_state:?} -> {state:?}");
                last_state = state;
            }
            beat(&msg, &mut publisher);
            if !status_every.is_zero() && Instant::now() >= next_status {
                next_status += status_every;
                eprintln!("{}", self.status_line(&mut since));
            }
        }
        self.begin_shutdown();
        for i in 0..SHUTDOWN_ZEROS {
            let (msg, state) = self.tick();
            *counts.entry(state).or_default() += 1;
            beat(&msg, &mut publisher);
            if i + 1 < SHUTDOWN_ZEROS {
                std::thread::sleep(period);
            }
        }
        // A policy stuck in a long call must not hold the process; it is abandoned.
        if done_rx.recv_timeout(Duration::from_secs(2)).is_err() {
            tracing::warn!("inference thread still busy at shutdown; not waiting for it");
        }

        report.duration_s = t_start.elapsed().as_secs_f64();
        report.heartbeat_interval_p50_ms = ms(intervals.percentile(0.5));
        report.heartbeat_interval_p99_ms = ms(intervals.percentile(0.99));
        report.heartbeat_interval_max_ms = ms(intervals.percentile(1.0));
        let st = self.infer.lock().unwrap();
        let lat = st.latency.as_ref().expect("latency window");
        report.inferences = st.inferences;
        report.inference_hz = st.inferences as f64 / report.duration_s.max(1e-9);
        report.latency_p50_ms = ms(lat.percentile(0.5));
        report.latency_p99_ms = ms(lat.percentile(0.99));
        report.refusals = st.refusals;
        report.failures = st.failures;
        (report.frames_received, report.frames_dropped) = self.slot.counts();
        report.frames_rejected = self.rejected.lock().unwrap().0;
        report.ticks_by_state = counts
            .into_iter()
            .map(|(k, v)| (format!("{k:?}"), v))
            .collect();
        (report.rss_kib, report.rss_peak_kib) = rss_kib();
        Ok(report)
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// (VmRSS, VmHWM) from `/proc/self/status`, where there is one.
pub fn rss_kib() -> (Option<u64>, Option<u64>) {
    let Ok(s) = std::fs::read_to_string("/proc/self/status") else {
        return (None, None);
    };
    let field = |name: &str| {
        s.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
    };
    (field("VmRSS:"), field("VmHWM:"))
}

#[cfg(test)]
mod tests;
