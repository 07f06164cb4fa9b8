//! The node's view of ROS: subscribe to frames and strings, publish commands. The DDS
//! implementation is in `dds.rs`; a ROS-linked one (r2r, rclrs) could sit behind a feature.
//! [`FakeBus`] is an in-process bus for tests of the node logic.

use super::msg::{CmdMsg, CompressedImage, Image};
use crate::Result;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

pub type Callback<T> = Box<dyn FnMut(T) + Send>;

/// Topic names are ROS names, relative ones resolving under the node's namespace.
pub trait Transport {
    /// `sensor_msgs/Image`, best effort, depth 1.
    fn subscribe_image(&mut self, topic: &str, cb: Callback<Image>) -> Result<()>;
    /// `sensor_msgs/CompressedImage`, best effort, depth 1.
    fn subscribe_compressed_image(
        &mut self,
        topic: &str,
        cb: Callback<CompressedImage>,
    ) -> Result<()>;
    /// `std_msgs/String`, reliable.
    fn subscribe_string(&mut self, topic: &str, cb: Callback<String>) -> Result<()>;
    /// `geometry_msgs/Twist` or `TwistStamped`, reliable, depth 10, never blocking.
    fn advertise_cmd(&mut self, topic: &str, stamped: bool) -> Result<Box<dyn CmdPublisher>>;
}

pub trait CmdPublisher: Send {
    fn publish(&mut self, msg: &CmdMsg) -> Result<()>;
}

#[derive(Default)]
struct Bus {
    images: HashMap<String, Vec<Callback<Image>>>,
    compressed: HashMap<String, Vec<Callback<CompressedImage>>>,
    strings: HashMap<String, Vec<Callback<String>>>,
    published: HashMap<String, Vec<CmdMsg>>,
}

/// In-process transport: messages published on it are delivered synchronously to the
/// callbacks subscribed to the same topic; commands are recorded.
#[derive(Clone, Default)]
pub struct FakeBus(Arc<Mutex<Bus>>);

impl FakeBus {
    pub fn send_image(&self, topic: &str, m: &Image) {
        // Callbacks run outside the lock, as a middleware thread would run them.
        let mut cbs = self
            .0
            .lock()
            .unwrap()
            .images
            .remove(topic)
            .unwrap_or_default();
        cbs.iter_mut().for_each(|cb| cb(m.clone()));
        self.0.lock().unwrap().images.insert(topic.into(), cbs);
    }

    pub fn send_compressed(&self, topic: &str, m: &CompressedImage) {
        let mut cbs = self
            .0
            .lock()
            .unwrap()
            .compressed
            .remove(topic)
            .unwrap_or_default();
        cbs.iter_mut().for_each(|cb| cb(m.clone()));
        self.0.lock().unwrap().compressed.insert(topic.into(), cbs);
    }

    pub fn send_string(&self, topic: &str, s: &str) {
        let mut cbs = self
            .0
            .lock()
            .unwrap()
            .strings
            .remove(topic)
            .unwrap_or_default();
        cbs.iter_mut().for_each(|cb| cb(s.to_string()));
        self.0.lock().unwrap().strings.insert(topic.into(), cbs);
    }

    /// Everything published on `topic` so far.
    pub fn published(&self, topic: &str) -> Vec<CmdMsg> {
        self.0
            .lock()
            .unwrap()
            .published
            .get(topic)
            .cloned()
            .unwrap_or_default()
    }
}

impl Transport for FakeBus {
    fn subscribe_image(&mut self, topic: &str, cb: Callback<Image>) -> Result<()> {
        self.0
            .lock()
            .unwrap()
            .images
            .entry(topic.into())
            .or_default()
            .push(cb);
        Ok(())
    }

    fn subscribe_compressed_image(
        &mut self,
        topic: &str,
        cb: Callback<CompressedImage>,
    ) -> Result<()> {
        let mut b = self.0.lock().unwrap();
        b.compressed.entry(topic.into()).or_default().push(cb);
        Ok(())
    }

    fn subscribe_string(&mut self, topic: &str, cb: Callback<String>) -> Result<()> {
        self.0
            .lock()
            .unwrap()
            .strings
            .entry(topic.into())
            .or_default()
            .push(cb);
        Ok(())
    }

    fn advertise_cmd(&mut self, topic: &str, _stamped: bool) -> Result<Box<dyn CmdPublisher>> {
        Ok(Box::new(FakePublisher {
            bus: self.clone(),
            topic: topic.into(),
        }))
    }
}

struct FakePublisher {
    bus: FakeBus,
    topic: String,
}

impl CmdPublisher for FakePublisher {
    fn publish(&mut self, msg: &CmdMsg) -> Result<()> {
        let mut b = self.bus.0.lock().unwrap();
        b.published
            .entry(self.topic.clone())
            .or_default()
            .push(msg.clone());
        Ok(())
    }
}
