//! The node's messages serialise to exactly the CDR bytes that rosbags (an independent ROS 2
//! typestore) produces, through the same serializer adapter RustDDS puts on the wire; and the
//! golden bytes deserialise back to the same values.

use litevla::ros::msg::{
    CompressedImage, Header, Image, StringMsg, Time, Twist, TwistStamped, Vector3,
};
use ros2_client::dds::rustdds::no_key::{DeserializerAdapter, SerializerAdapter};
use ros2_client::dds::rustdds::serialization::{CDRDeserializerAdapter, CDRSerializerAdapter};
use serde::{de::DeserializeOwned, Serialize};
use serde_bytes::ByteBuf;
use std::fmt::Debug;

fn golden(name: &str) -> Vec<u8> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/ros/cdr_golden.json"
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let hex = j[name]
        .as_str()
        .unwrap_or_else(|| panic!("{path}: no {name}"));
    (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
        .collect()
}

/// Encapsulation header (representation id + options) followed by the body, as in a DDS
/// serialized payload.
fn wire<M: Serialize>(m: &M) -> Vec<u8> {
    let rep = <CDRSerializerAdapter<M> as SerializerAdapter<M>>::output_encoding();
    let mut out = rep.to_bytes().to_vec();
    out.extend_from_slice(&[0, 0]);
    out.extend_from_slice(&CDRSerializerAdapter::<M>::to_bytes(m).unwrap());
    out
}

fn check<M: Serialize + DeserializeOwned + PartialEq + Debug>(name: &str, m: &M) {
    let g = golden(name);
    assert_eq!(hex(&wire(m)), hex(&g), "{name}: ours vs rosbags");
    let rep = ros2_client::dds::rustdds::RepresentationIdentifier::from_bytes(&g[..2]).unwrap();
    let back: M = CDRDeserializerAdapter::<M>::from_bytes(&g[4..], rep).unwrap();
    assert_eq!(&back, m, "{name}: rosbags bytes decode to the same message");
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn header(sec: i32, nanosec: u32, frame_id: &str) -> Header {
    Header {
        stamp: Time { sec, nanosec },
        frame_id: frame_id.into(),
    }
}

fn twist() -> Twist {
    Twist {
        linear: Vector3 {
            x: 0.25,
            ..Vector3::default()
        },
        angular: Vector3 {
            z: -1.5,
            ..Vector3::default()
        },
    }
}

#[test]
fn twist_matches_rosbags() {
    check("twist", &twist());
}

#[test]
fn twist_stamped_matches_rosbags() {
    let m = TwistStamped {
        header: header(1765530000, 123456789, "base_link"),
        twist: twist(),
    };
    check("twist_stamped", &m);
}

#[test]
fn image_matches_rosbags() {
    let m = Image {
        header: header(5, 7, "cam"),
        height: 2,
        width: 3,
        encoding: "bgr8".into(),
        is_bigendian: 0,
        step: 9,
        data: ByteBuf::from((0u8..18).collect::<Vec<_>>()),
    };
    check("image", &m);
}

#[test]
fn compressed_image_and_string_match_rosbags() {
    let m = CompressedImage {
        header: header(-3, 999999999, "camera_optical_frame"),
        format: "jpeg".into(),
        data: ByteBuf::from(vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00]),
    };
    check("compressed_image", &m);
    check(
        "string",
        &StringMsg {
            data: "drive to the red cube".into(),
        },
    );
}
