//! `litevla run`: the ROS 2 node. Camera frames in, `cmd_vel` out at a steady heartbeat.

use super::policy_args::PolicyArgs;
use crate::ros::dds::DdsTransport;
use crate::ros::{Node, NodeConfig, SystemClock};
use crate::runtime::open_policy;
use anyhow::{Context, Result};
use serde::Serialize;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Parameters file: TOML, or YAML (flat, or a ROS 2 `ros__parameters` file). Flags win.
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// On exit, write what the run measured (heartbeat jitter, latency, frames, RSS) as JSON.
    #[arg(long)]
    pub stats: Option<PathBuf>,
    /// Stop after this many seconds (default: until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    #[command(flatten)]
    pub params_given: ParamArgs,
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// Command-line overrides of [`NodeConfig`]; field names are the parameter names.
#[derive(Debug, Default, clap::Args, Serialize)]
pub struct ParamArgs {
    #[arg(long)]
    pub node_name: Option<String>,
    #[arg(long)]
    pub namespace: Option<String>,
    #[arg(long)]
    pub image_topic: Option<String>,
    #[arg(long)]
    pub compressed_image_topic: Option<String>,
    #[arg(long)]
    pub instruction: Option<String>,
    #[arg(long)]
    pub instruction_topic: Option<String>,
    #[arg(long)]
    pub cmd_vel_topic: Option<String>,
    /// Publish geometry_msgs/TwistStamped instead of Twist.
    #[arg(long)]
    #[serde(skip_serializing_if = "is_false")]
    pub stamped: bool,
    #[arg(long)]
    pub frame_id: Option<String>,
    #[arg(long)]
    pub publish_rate_hz: Option<f64>,
    #[arg(long)]
    pub frame_timeout_s: Option<f64>,
    #[arg(long)]
    pub inference_timeout_s: Option<f64>,
    #[arg(long)]
    pub max_linear_speed: Option<f32>,
    #[arg(long)]
    pub max_angular_speed: Option<f32>,
    #[arg(long)]
    pub max_linear_accel: Option<f32>,
    #[arg(long)]
    pub max_angular_accel: Option<f32>,
    #[arg(long)]
    pub status_interval_s: Option<f64>,
    /// Keep DDS traffic on 127.0.0.1.
    #[arg(long)]
    #[serde(skip_serializing_if = "is_false")]
    pub localhost_only: bool,
}

pub fn run(args: RunArgs) -> Result<ExitCode> {
    let overrides = serde_json::to_value(&args.params_given)?;
    let cfg = NodeConfig::resolve(args.params.as_deref(), overrides)?;
    let spec = args.policy.spec();
    let policy =
        open_policy(&spec).with_context(|| format!("loading policy {}", args.policy.model))?;
    let stop = Arc::new(AtomicBool::new(false));
    let s = Arc::clone(&stop);
    // SIGINT and SIGTERM ("termination" feature): the heartbeat loop sees the flag and sends
    // its shutdown zeros.
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))
        .context("installing the SIGINT/SIGTERM handler")?;
    if let Some(secs) = args.duration {
        anyhow::ensure!(
            secs.is_finite() && secs > 0.0,
            "--duration must be > 0 seconds"
        );
        let s = Arc::clone(&stop);
        std::thread::spawn(move || {
            std::thread::sleep(std::time::Duration::from_secs_f64(secs));
            s.store(true, Ordering::Relaxed);
        });
    }
    let mut transport = DdsTransport::new(&cfg)?;
    let node = Node::new(cfg, Arc::new(SystemClock::new()));
    eprintln!(
        "litevla run: {} -> {} at {} Hz (Ctrl-C stops with zeros)",
        node.config().image_topic,
        node.config().cmd_vel_topic,
        node.config().publish_rate_hz
    );
    let report = node.run(&mut transport, policy, stop)?;
    eprintln!(
        "stopped after {:.1} s: {} heartbeats (interval p50 {:.2} ms, p99 {:.2} ms), {} inferences \
         ({:.1} Hz, latency p50 {:.0} ms), frames {} dropped {} rejected {}, refusals {}",
        report.duration_s,
        report.heartbeats,
        report.heartbeat_interval_p50_ms,
        report.heartbeat_interval_p99_ms,
        report.inferences,
        report.inference_hz,
        report.latency_p50_ms,
        report.frames_received,
        report.frames_dropped,
        report.frames_rejected,
        report.refusals
    );
    if let Some(path) = &args.stats {
        let json = serde_json::to_string_pretty(&report)?;
        crate::fsutil::write_atomic(path, json.as_bytes())?;
    }
    Ok(ExitCode::SUCCESS)
}
