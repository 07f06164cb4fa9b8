//! The ROS 2 node behind `litevla run`: camera frames in, velocity commands out at a steady
//! heartbeat, whatever the policy's speed. See docs/ros.md.

pub mod config;
pub mod dds;
pub mod msg;
pub mod node;
pub mod transport;

pub use config::NodeConfig;
pub use node::{
    Clock, CmdState, Controller, FakeClock, Frame, FrameSlot, Limits, Node, Report, SystemClock,
};
pub use transport::{CmdPublisher, FakeBus, Transport};
