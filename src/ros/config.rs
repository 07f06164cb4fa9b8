//! Node parameters: defaults, then a TOML or YAML file, then command-line overrides. All three
//! meet as JSON objects and are deserialised once, so every source is validated the same way.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::path::Path;
use std::time::Duration;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NodeConfig {
    pub node_name: String,
    /// ROS namespace; relative topic names resolve under it.
    pub namespace: String,
    /// `sensor_msgs/Image` topic (best effort, depth 1).
    pub image_topic: String,
    /// Optional `sensor_msgs/CompressedImage` topic (jpeg/png), e.g. `camera/image_raw/compressed`.
    pub compressed_image_topic: Option<String>,
    /// The instruction until one arrives on `instruction_topic`.
    pub instruction: Option<String>,
    /// `std_msgs/String` topic that replaces the instruction at run time; `""` disables it.
    pub instruction_topic: Option<String>,
    pub cmd_vel_topic: String,
    /// Publish `geometry_msgs/TwistStamped` (Jazzy's diff_drive_controller) instead of `Twist`.
    pub stamped: bool,
    /// `header.frame_id` of stamped commands.
    pub frame_id: String,
    /// Heartbeat: commands per second on `cmd_vel_topic`.
    pub publish_rate_hz: f64,
    /// Zero when the newest camera frame is older than this.
    pub frame_timeout_s: f64,
    /// Zero when inference has produced no command for this long.
    pub inference_timeout_s: f64,
    /// |linear.x| limit, m/s.
    pub max_linear_speed: f32,
    /// |angular.z| limit, rad/s.
    pub max_angular_speed: f32,
    /// Rate limit on linear.x, m/s^2 (0 disables).
    pub max_linear_accel: f32,
    /// Rate limit on angular.z, rad/s^2 (0 disables).
    pub max_angular_accel: f32,
    /// Seconds between status log lines (0 disables).
    pub status_interval_s: f64,
    /// Keep DDS traffic on 127.0.0.1 (also set by `ROS_LOCALHOST_ONLY=1`).
    pub localhost_only: bool,
}

impl Default for NodeConfig {
    fn default() -> Self {
        NodeConfig {
            node_name: "litevla".into(),
            namespace: "/".into(),
            image_topic: "camera/image_raw".into(),
            compressed_image_topic: None,
            instruction: None,
            instruction_topic: Some("instruction".into()),
            cmd_vel_topic: "cmd_vel".into(),
            stamped: false,
            frame_id: "base_link".into(),
            publish_rate_hz: 100.0,
            frame_timeout_s: 0.5,
            inference_timeout_s: 1.0,
            max_linear_speed: 1.0,
            max_angular_speed: 2.0,
            max_linear_accel: 2.0,
            max_angular_accel: 6.0,
            status_interval_s: 5.0,
            localhost_only: false,
        }
    }
}

fn invalid(origin: &str, msg: impl Into<String>) -> Error {
    Error::Config {
        path: origin.to_string(),
        msg: msg.into(),
    }
}

impl NodeConfig {
    /// Defaults < `file` < `overrides` (a JSON object; nulls mean "not given").
    pub fn resolve(file: Option<&Path>, overrides: Value) -> Result<Self> {
        let mut merged = match serde_json::to_value(NodeConfig::default()) {
            Ok(Value::Object(m)) => m,
            _ => unreachable!("NodeConfig serialises to an object"),
        };
        if let Some(path) = file {
            let origin = path.display().to_string();
            merge(&mut merged, load_file(path)?, &origin)?;
        }
        merge(&mut merged, overrides, "command line")?;
        let origin = file.map_or("command line".to_string(), |p| p.display().to_string());
        let mut cfg: NodeConfig = serde_json::from_value(Value::Object(merged))
            .map_err(|e| invalid(&origin, e.to_string()))?;
        // An empty topic name switches that input off (null already means "not given").
        for t in [&mut cfg.instruction_topic, &mut cfg.compressed_image_topic] {
            if t.as_deref() == Some("") {
                *t = None;
            }
        }
        cfg.validate(&origin)?;
        Ok(cfg)
    }

    pub fn validate(&self, origin: &str) -> Result<()> {
        let positive = [
            ("publish_rate_hz", self.publish_rate_hz),
            ("frame_timeout_s", self.frame_timeout_s),
            ("inference_timeout_s", self.inference_timeout_s),
            ("max_linear_speed", self.max_linear_speed as f64),
            ("max_angular_speed", self.max_angular_speed as f64),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(origin, format!("{name} must be > 0, got {v}")));
            }
        }
        let non_negative = [
            ("max_linear_accel", self.max_linear_accel as f64),
            ("max_angular_accel", self.max_angular_accel as f64),
            ("status_interval_s", self.status_interval_s),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(origin, format!("{name} must be >= 0, got {v}")));
            }
        }
        if self.instruction.is_none() && self.instruction_topic.is_none() {
            return Err(invalid(
                origin,
                "no instruction: give instruction or instruction_topic",
            ));
        }
        Ok(())
    }

    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.publish_rate_hz)
    }
}

fn merge(into: &mut Map<String, Value>, from: Value, origin: &str) -> Result<()> {
    let Value::Object(from) = from else {
        return Err(invalid(origin, "parameters must be a map of name: value"));
    };
    for (k, v) in from {
        if !v.is_null() {
            into.insert(k, v);
        }
    }
    Ok(())
}

/// TOML (`.toml`) or YAML (anything else). YAML may be a ROS 2 params file,
/// `<node_name or /**>: {ros__parameters: {...}}`, or a flat map.
fn load_file(path: &Path) -> Result<Value> {
    let origin = path.display().to_string();
    let text = crate::fsutil::read_text(path)?;
    let value: Value = if path.extension().is_some_and(|e| e == "toml") {
        toml::from_str(&text).map_err(|e| invalid(&origin, e.to_string()))?
    } else {
        serde_yaml_ng::from_str(&text).map_err(|e| invalid(&origin, e.to_string()))?
    };
    let Value::Object(map) = value else {
        return Err(invalid(&origin, "parameters must be a map of name: value"));
    };
    let ros_style: Vec<&Value> = map
        .values()
        .filter_map(|v| v.get("ros__parameters"))
        .collect();
    match ros_style.as_slice() {
        [] => Ok(Value::Object(map)),
        [one] => Ok((*one).clone()),
        _ => Err(invalid(
            &origin,
            "several ros__parameters sections; keep the one for this node",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn command_line_overrides_the_file_which_overrides_the_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let toml = dir.path().join("p.toml");
        std::fs::write(
            &toml,
            "publish_rate_hz = 50.0\nstamped = true\ninstruction = \"a\"\n",
        )
        .unwrap();
        let c = NodeConfig::resolve(
            Some(&toml),
            json!({"publish_rate_hz": 20.0, "frame_id": null}),
        )
        .unwrap();
        assert_eq!(c.publish_rate_hz, 20.0);
        assert!(c.stamped);
        assert_eq!(c.instruction.as_deref(), Some("a"));
        assert_eq!(c.frame_id, "base_link");
    }

    #[test]
    fn ros2_yaml_params_files_are_read() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = dir.path().join("p.yaml");
        std::fs::write(
            &yaml,
            "litevla:\n  ros__parameters:\n    cmd_vel_topic: cmd_vel_nav\n    max_linear_speed: 0.3\n",
        )
        .unwrap();
        let c = NodeConfig::resolve(Some(&yaml), json!({})).unwrap();
        assert_eq!(c.cmd_vel_topic, "cmd_vel_nav");
        assert_eq!(c.max_linear_speed, 0.3);
    }

    #[test]
    fn bad_parameters_name_the_file_and_field() {
        let dir = tempfile::tempdir().unwrap();
        let yaml = dir.path().join("p.yaml");
        std::fs::write(&yaml, "publish_rat_hz: 10\n").unwrap();
        let e = NodeConfig::resolve(Some(&yaml), json!({}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.yaml") && e.contains("publish_rat_hz"), "{e}");
        std::fs::write(&yaml, "publish_rate_hz: 0\n").unwrap();
        let e = NodeConfig::resolve(Some(&yaml), json!({}))
            .unwrap_err()
            .to_string();
        assert!(e.contains("publish_rate_hz must be > 0"), "{e}");
        let e = NodeConfig::resolve(None, json!({"instruction_topic": null}));
        assert!(e.is_ok(), "null means not given");
    }
}
