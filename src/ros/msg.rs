//! ROS 2 message types the node speaks, written as serde structs in `.msg` field order, so
//! that CDR (de)serialisation matches rosidl's layout; and the camera-frame conversions.

use crate::action::Action;
use crate::{Error, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Wall-clock time, as ROS stamps it (seconds since the Unix epoch).
    pub fn now() -> Self {
        let d = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Time {
            sec: d.as_secs() as i32,
            nanosec: d.subsec_nanos(),
        }
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Twist`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

impl Twist {
    /// A planar command: body-frame forward speed and yaw rate (REP 103), the rest zero.
    pub fn planar(a: Action) -> Self {
        Twist {
            linear: Vector3 {
                x: a.linear_x as f64,
                ..Vector3::default()
            },
            angular: Vector3 {
                z: a.angular_z as f64,
                ..Vector3::default()
            },
        }
    }
}

/// `geometry_msgs/TwistStamped`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}

/// `sensor_msgs/Image`. `data` is a `ByteBuf` so CDR copies it as one block.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: ByteBuf,
}

/// `sensor_msgs/CompressedImage` (image_transport's `compressed`).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CompressedImage {
    pub header: Header,
    pub format: String,
    pub data: ByteBuf,
}

/// `std_msgs/String`.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StringMsg {
    pub data: String,
}

/// What goes out on the command topic.
#[derive(Debug, Clone, PartialEq)]
pub enum CmdMsg {
    Twist(Twist),
    Stamped(TwistStamped),
}

impl CmdMsg {
    pub fn twist(&self) -> Twist {
        match self {
            CmdMsg::Twist(t) => *t,
            CmdMsg::Stamped(s) => s.twist,
        }
    }
}

/// The raw encodings the node converts (REP 104 / `sensor_msgs/image_encodings.hpp` names).
pub const RAW_ENCODINGS: [&str; 5] = ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"];

fn bad(what: &str, msg: String) -> Error {
    Error::Image {
        path: what.to_string(),
        msg,
    }
}

/// Converts a raw `sensor_msgs/Image` to RGB. Rows honour `step` (drivers pad rows).
pub fn image_to_rgb(msg: &Image) -> Result<RgbImage> {
    let what = format!("sensor_msgs/Image frame_id={:?}", msg.header.frame_id);
    let channels: u32 = match msg.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" => 1,
        other => {
            return Err(bad(
                &what,
                format!(
                    "encoding {other:?} is not supported (supported: {})",
                    RAW_ENCODINGS.join(", ")
                ),
            ))
        }
    };
    let (w, h) = (msg.width, msg.height);
    if w == 0 || h == 0 {
        return Err(bad(&what, format!("empty image {w}x{h}")));
    }
    let row = w as usize * channels as usize;
    let step = msg.step as usize;
    if step < row {
        return Err(bad(
            &what,
            format!("step {step} is smaller than width*channels {row}"),
        ));
    }
    let need = step * (h as usize - 1) + row;
    if msg.data.len() < need {
        return Err(bad(
            &what,
            format!(
                "data has {} bytes, {w}x{h} {} with step {step} needs {need}",
                msg.data.len(),
                msg.encoding
            ),
        ));
    }
    let mut out = Vec::with_capacity(w as usize * h as usize * 3);
    for y in 0..h as usize {
        let src = &msg.data[y * step..y * step + row];
        match msg.encoding.as_str() {
            "rgb8" => out.extend_from_slice(src),
            "bgr8" => src
                .chunks_exact(3)
                .for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            "rgba8" => src
                .chunks_exact(4)
                .for_each(|p| out.extend_from_slice(&p[..3])),
            "bgra8" => src
                .chunks_exact(4)
                .for_each(|p| out.extend_from_slice(&[p[2], p[1], p[0]])),
            _ => src.iter().for_each(|&v| out.extend_from_slice(&[v, v, v])),
        }
    }
    Ok(RgbImage::from_raw(w, h, out).expect("buffer sized w*h*3"))
}

/// Decodes a `sensor_msgs/CompressedImage`. `format` is image_transport's string, e.g.
/// `"jpeg"`, `"png"` or `"bgr8; jpeg compressed bgr8"`; the codec is the word naming it.
pub fn compressed_to_rgb(msg: &CompressedImage) -> Result<RgbImage> {
    let what = format!(
        "sensor_msgs/CompressedImage frame_id={:?}",
        msg.header.frame_id
    );
    let f = msg.format.to_ascii_lowercase();
    let words: Vec<&str> = f
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .collect();
    // compressedDepth wraps 16/32-bit depth maps, not camera colour.
    let depth = words.contains(&"compresseddepth");
    let format = if depth {
        None
    } else if words.iter().any(|w| *w == "jpeg" || *w == "jpg") {
        Some(image::ImageFormat::Jpeg)
    } else if words.contains(&"png") {
        Some(image::ImageFormat::Png)
    } else {
        None
    };
    let Some(format) = format else {
        return Err(bad(
            &what,
            format!(
                "format {:?} is not supported (supported: jpeg, png)",
                msg.format
            ),
        ));
    };
    let img = image::load_from_memory_with_format(&msg.data, format)
        .map_err(|e| bad(&what, format!("decoding {format:?}: {e}")))?;
    Ok(img.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            header: Header::default(),
            height: h,
            width: w,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data: ByteBuf::from(data),
        }
    }

    #[test]
    fn each_raw_encoding_converts_to_the_same_rgb() {
        // 2x1 image: pixel 0 = (10, 20, 30), pixel 1 = (40, 50, 60); rows padded to 16 bytes.
        let want = vec![10, 20, 30, 40, 50, 60];
        let pad = |mut v: Vec<u8>| {
            v.resize(16, 0xEE);
            v
        };
        let cases = [
            ("rgb8", pad(vec![10, 20, 30, 40, 50, 60])),
            ("bgr8", pad(vec![30, 20, 10, 60, 50, 40])),
            ("rgba8", pad(vec![10, 20, 30, 255, 40, 50, 60, 255])),
            ("bgra8", pad(vec![30, 20, 10, 255, 60, 50, 40, 255])),
        ];
        for (enc, data) in cases {
            let img = image_to_rgb(&raw(enc, 2, 1, 16, data)).unwrap();
            assert_eq!(img.into_raw(), want, "{enc}");
        }
        let mono = image_to_rgb(&raw("mono8", 2, 2, 3, vec![7, 9, 0, 11, 13])).unwrap();
        assert_eq!(mono.into_raw(), [7, 7, 7, 9, 9, 9, 11, 11, 11, 13, 13, 13]);
    }

    #[test]
    fn bad_raw_frames_are_refused_with_the_reason() {
        let e = image_to_rgb(&raw("16UC1", 1, 1, 2, vec![0, 0])).unwrap_err();
        assert!(e.to_string().contains("\"16UC1\" is not supported"), "{e}");
        let e = image_to_rgb(&raw("rgb8", 2, 2, 6, vec![0; 11])).unwrap_err();
        assert!(e.to_string().contains("needs 12"), "{e}");
        let e = image_to_rgb(&raw("rgb8", 2, 1, 5, vec![0; 6])).unwrap_err();
        assert!(e.to_string().contains("step 5"), "{e}");
        assert!(image_to_rgb(&raw("rgb8", 0, 1, 0, vec![])).is_err());
    }

    #[test]
    fn compressed_png_and_jpeg_decode() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/model/frame_square.png");
        let png = std::fs::read(&path).unwrap();
        let want = crate::model::image::load_frame(&path).unwrap();
        let msg = |format: &str, data: Vec<u8>| CompressedImage {
            header: Header::default(),
            format: format.into(),
            data: ByteBuf::from(data),
        };
        assert_eq!(compressed_to_rgb(&msg("png", png.clone())).unwrap(), want);
        assert_eq!(
            compressed_to_rgb(&msg("rgb8; png compressed bgr8", png.clone())).unwrap(),
            want
        );
        let mut jpeg = Vec::new();
        image::DynamicImage::ImageRgb8(want.clone())
            .write_to(
                &mut std::io::Cursor::new(&mut jpeg),
                image::ImageFormat::Jpeg,
            )
            .unwrap();
        let got = compressed_to_rgb(&msg("bgr8; jpeg compressed bgr8", jpeg)).unwrap();
        assert_eq!(got.dimensions(), want.dimensions());
        let err: f64 = got
            .as_raw()
            .iter()
            .zip(want.as_raw())
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / want.as_raw().len() as f64;
        assert!(err < 8.0, "mean abs error {err}");
        let e = compressed_to_rgb(&msg("16UC1; compressedDepth png", png)).unwrap_err();
        assert!(e.to_string().contains("not supported"), "{e}");
        assert!(compressed_to_rgb(&msg("jpeg", vec![1, 2, 3])).is_err());
    }

    /// The committed `ros_image` fuzz seeds (`fuzz/seeds/make_ros_seeds.py`) are DDS samples
    /// the node takes apart as RustDDS does and converts: `image_*` raw frames at their
    /// declared size, `compressed_*` PNG and JPEG frames.
    #[test]
    fn fuzz_seeds_parse() {
        use ros2_client::dds::rustdds::no_key::DeserializerAdapter;
        use ros2_client::dds::rustdds::{bytes::Bytes, CDRDeserializerAdapter, SerializedPayload};
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/seeds/ros_image");
        let (mut raw, mut compressed) = (0, 0);
        for f in std::fs::read_dir(&dir).unwrap() {
            let path = f.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            let sample =
                SerializedPayload::from_bytes(&Bytes::from(std::fs::read(&path).unwrap())).unwrap();
            let rep = sample.representation_identifier;
            assert!(CDRDeserializerAdapter::<Image>::supported_encodings().contains(&rep));
            if name.starts_with("image_") {
                let m = CDRDeserializerAdapter::<Image>::from_bytes(&sample.value, rep).unwrap();
                let img = image_to_rgb(&m).unwrap_or_else(|e| panic!("{name}: {e}"));
                assert_eq!(img.dimensions(), (m.width, m.height), "{name}");
                raw += 1;
            } else {
                let m = CDRDeserializerAdapter::<CompressedImage>::from_bytes(&sample.value, rep)
                    .unwrap();
                compressed_to_rgb(&m).unwrap_or_else(|e| panic!("{name}: {e}"));
                compressed += 1;
            }
        }
        assert!(raw >= 5 && compressed >= 3, "{}", dir.display());
    }
}
