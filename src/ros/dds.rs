//! [`Transport`] over DDS with `ros2-client` (pure Rust, RustDDS): ROS 2 on the wire without a
//! ROS install. Type and topic names follow rosidl's DDS mapping (`rt/cmd_vel`,
//! `geometry_msgs::msg::dds_::Twist_`).

use super::config::NodeConfig;
use super::msg::{CmdMsg, CompressedImage, Image, StringMsg, Twist, TwistStamped};
use super::transport::{Callback, CmdPublisher, Transport};
use crate::{Error, Result};
use futures::StreamExt;
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, WhenFull};
use ros2_client::{
    Context, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher, QosProfile,
};
use serde::de::DeserializeOwned;
use std::net::{IpAddr, Ipv4Addr};

fn ros_err(what: impl std::fmt::Display) -> Error {
    Error::Ros(what.to_string())
}

/// `ROS_DOMAIN_ID`, 0 when unset, as rcl reads it.
pub fn domain_id_from_env() -> Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(s) if !s.trim().is_empty() => s
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|d| *d <= 232)
            .ok_or_else(|| ros_err(format!("ROS_DOMAIN_ID={s:?} is not a domain id (0..=232)"))),
        _ => Ok(0),
    }
}

/// Resolves a topic name against the node namespace, as rcl does for relative names.
pub fn resolve_name(namespace: &str, name: &str) -> String {
    if name.starts_with('/') {
        name.to_string()
    } else {
        format!("{}/{name}", namespace.trim_end_matches('/'))
    }
}

/// Camera QoS: best effort, keep last 1 (matches reliable and SensorDataQoS publishers).
const CAMERA_QOS: QosProfile = QosProfile::subscription_default();

/// Commands: reliable, volatile, keep last 10 (rclcpp's `QoS(10)`); `Fail` so that a full send
/// window costs one tick instead of blocking the heartbeat.
const CMD_QOS: QosProfile = QosProfile::publisher_default()
    .reliability_reliable(WhenFull::Fail)
    .durability(Durability::Volatile)
    .history(History::KeepLast { depth: 10 });

/// Instruction strings: reliable, keep last 10, like `ros2 topic pub`.
const STRING_QOS: QosProfile = CMD_QOS;

pub struct DdsTransport {
    node: Node,
    namespace: String,
}

impl DdsTransport {
    /// Joins `ROS_DOMAIN_ID`; with `localhost_only` (or `ROS_LOCALHOST_ONLY=1`) traffic stays
    /// on 127.0.0.1.
    pub fn new(cfg: &NodeConfig) -> Result<Self> {
        let domain = domain_id_from_env()?;
        let localhost = cfg.localhost_only
            || std::env::var("ROS_LOCALHOST_ONLY").is_ok_and(|v| v.trim() == "1");
        let mut b = DomainParticipantBuilder::new(domain);
        if localhost {
            b = b.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
        }
        let dp = b
            .build()
            .map_err(|e| ros_err(format!("DDS participant on domain {domain}: {e}")))?;
        let ctx = Context::from_domain_participant(dp).map_err(ros_err)?;
        let name = NodeName::new(&cfg.namespace, &cfg.node_name).map_err(|e| {
            ros_err(format!(
                "node name {:?} in namespace {:?}: {e}",
                cfg.node_name, cfg.namespace
            ))
        })?;
        let mut node = ctx
            .new_node(name, NodeOptions::new().enable_rosout(true))
            .map_err(ros_err)?;
        // The spinner carries discovery and graph traffic (what `ros2 node list` sees).
        let spinner = node.spinner().map_err(ros_err)?;
        std::thread::Builder::new()
            .name("ros-spinner".into())
            .spawn(move || {
                if let Err(e) = futures::executor::block_on(spinner.spin()) {
                    tracing::error!("ROS spinner stopped: {e}");
                }
            })
            .map_err(ros_err)?;
        tracing::info!(
            "DDS domain {domain}{}, node {}",
            if localhost { " (localhost only)" } else { "" },
            node.fully_qualified_name()
        );
        Ok(DdsTransport {
            node,
            namespace: cfg.namespace.clone(),
        })
    }

    fn topic(
        &self,
        topic: &str,
        (pkg, ty): (&str, &str),
        qos: &QosProfile,
    ) -> Result<ros2_client::dds::rustdds::Topic> {
        let full = resolve_name(&self.namespace, topic);
        let name = Name::parse(&full).map_err(|e| ros_err(format!("topic {full:?}: {e}")))?;
        self.node
            .create_topic(&name, MessageTypeName::new(pkg, ty), qos)
            .map_err(|e| ros_err(format!("topic {full:?} ({pkg}/{ty}): {e}")))
    }

    /// One thread per subscription delivers samples to `cb` as they arrive.
    fn subscribe<M>(
        &mut self,
        topic: &str,
        ty: (&str, &str),
        qos: &QosProfile,
        mut cb: impl FnMut(M) + Send + 'static,
    ) -> Result<()>
    where
        M: DeserializeOwned + Send + 'static,
    {
        let t = self.topic(topic, ty, qos)?;
        let sub = self
            .node
            .create_subscription::<M>(&t, None)
            .map_err(|e| ros_err(format!("subscribing {topic:?}: {e}")))?;
        let name = topic.to_string();
        std::thread::Builder::new()
            .name(format!("ros-sub {topic}"))
            .spawn(move || {
                futures::executor::block_on(async {
                    let stream = sub.async_stream();
                    futures::pin_mut!(stream);
                    while let Some(r) = stream.next().await {
                        match r {
                            Ok((m, _)) => cb(m),
                            Err(e) => tracing::warn!("{name}: bad sample: {e}"),
                        }
                    }
                })
            })
            .map_err(ros_err)?;
        Ok(())
    }
}

impl Transport for DdsTransport {
    fn subscribe_image(&mut self, topic: &str, cb: Callback<Image>) -> Result<()> {
        self.subscribe(topic, ("sensor_msgs", "Image"), &CAMERA_QOS, cb)
    }

    fn subscribe_compressed_image(
        &mut self,
        topic: &str,
        cb: Callback<CompressedImage>,
    ) -> Result<()> {
        self.subscribe(topic, ("sensor_msgs", "CompressedImage"), &CAMERA_QOS, cb)
    }

    fn subscribe_string(&mut self, topic: &str, mut cb: Callback<String>) -> Result<()> {
        self.subscribe(
            topic,
            ("std_msgs", "String"),
            &STRING_QOS,
            move |m: StringMsg| cb(m.data),
        )
    }

    fn advertise_cmd(&mut self, topic: &str, stamped: bool) -> Result<Box<dyn CmdPublisher>> {
        let ty = if stamped { "TwistStamped" } else { "Twist" };
        let t = self.topic(topic, ("geometry_msgs", ty), &CMD_QOS)?;
        let what = |e: ros2_client::CreateError| ros_err(format!("publisher {topic:?}: {e}"));
        Ok(if stamped {
            Box::new(DdsCmd::Stamped(
                self.node.create_publisher(&t, None).map_err(what)?,
            ))
        } else {
            Box::new(DdsCmd::Plain(
                self.node.create_publisher(&t, None).map_err(what)?,
            ))
        })
    }
}

enum DdsCmd {
    Plain(Publisher<Twist>),
    Stamped(Publisher<TwistStamped>),
}

impl CmdPublisher for DdsCmd {
    fn publish(&mut self, msg: &CmdMsg) -> Result<()> {
        let r = match (self, msg) {
            (DdsCmd::Plain(p), m) => p.publish(m.twist()).map_err(|e| e.to_string()),
            (DdsCmd::Stamped(p), CmdMsg::Stamped(s)) => {
                p.publish(s.clone()).map_err(|e| e.to_string())
            }
            (DdsCmd::Stamped(_), CmdMsg::Twist(_)) => {
                return Err(ros_err("TwistStamped publisher given an unstamped Twist"))
            }
        };
        r.map_err(|e| ros_err(format!("publishing cmd: {e}")))
    }
}
