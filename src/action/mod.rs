//! The action space: what the policy commands. Everything that speaks "action" uses this module.

pub mod bins;
pub mod codec;
pub mod contract;
mod make;
pub mod refusal;
pub mod spec;
pub mod text;
pub mod vocab;

pub use bins::BinCodec;
pub use codec::{ActionCodec, RefusalCounter, TokenConstraint};
pub use contract::ActionContract;
pub use refusal::Refusal;
pub use spec::{BinTokens, CodecKind, CodecRequest, CodecSpec, Interval};
pub use text::TextCodec;
pub use vocab::Vocab;

use serde::{Deserialize, Serialize};

/// Number of action dimensions (a planar Twist).
pub const DIMS: usize = 2;

/// A planar velocity command, as carried by `geometry_msgs/Twist` (linear.x in m/s,
/// angular.z in rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Action {
    pub linear_x: f32,
    pub angular_z: f32,
}

impl Action {
    /// Dimension names, in the order the codec and datasets use.
    pub const NAMES: [&'static str; DIMS] = ["linear_x", "angular_z"];
    /// Physical units of each dimension.
    pub const UNITS: [&'static str; DIMS] = ["m/s", "rad/s"];
    /// The safe command: stand still.
    pub const ZERO: Action = Action {
        linear_x: 0.0,
        angular_z: 0.0,
    };

    pub fn to_array(self) -> [f32; DIMS] {
        [self.linear_x, self.angular_z]
    }

    pub fn from_array(v: [f32; DIMS]) -> Self {
        Action {
            linear_x: v[0],
            angular_z: v[1],
        }
    }
}
