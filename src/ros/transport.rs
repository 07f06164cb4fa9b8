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
    images: Topics<Image>,
    compressed: Topics<CompressedImage>,
    strings: Topics<String>,
    published: HashMap<String, Vec<CmdMsg>>,
}

/// In-process transport: messages published on it are delivered synchronously to the
/// callbacks subscribed to the same topic; commands are recorded.
#[derive(Clone, Default)]
pub struct FakeBus(Arc<Mutex<Bus>>);

type Topics<T> = HashMap<String, Vec<Callback<T>>>;

impl FakeBus {
    /// Runs the callbacks of `topic` in the table `pick` selects, outside the lock, as a
    /// middleware thread would run them.
    fn deliver<T: Clone>(&self, pick: fn(&mut Bus) -> &mut Topics<T>, topic: &str, m: &T) {
        let mut cbs = pick(&mut self.0.lock().unwrap())
            .remove(topic)
            .unwrap_or_default();
        cbs.iter_mut().for_each(|cb| cb(m.clone()));
        pick(&mut self.0.lock().unwrap()).insert(topic.into(), cbs);
    }

    fn subscribe<T>(&self, pick: fn(&mut Bus) -> &mut Topics<T>, topic: &str, cb: Callback<T>) {
        pick(&mut self.0.lock().unwrap())
            .entry(topic.into())
            .or_default()
            .push(cb);
    }

    pub fn send_image(&self, topic: &str, m: &Image) {
        self.deliver(|b| &mut b.images, topic, m);
    }

    pub fn send_compressed(&self, topic: &str, m: &CompressedImage) {
        self.deliver(|b| &mut b.compressed, topic, m);
    }

    pub fn send_string(&self, topic: &str, s: &str) {
        self.deliver(|b| &mut b.strings, topic, &s.to_string());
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
        self.subscribe(|b| &mut b.images, topic, cb);
        Ok(())
    }

    fn subscribe_compressed_image(
        &mut self,
        topic: &str,
        cb: Callback<CompressedImage>,
    ) -> Result<()> {
        self.subscribe(|b| &mut b.compressed, topic, cb);
        Ok(())
    }

    fn subscribe_string(&mut self, topic: &str, cb: Callback<String>) -> Result<()> {
        self.subscribe(|b| &mut b.strings, topic, cb);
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
