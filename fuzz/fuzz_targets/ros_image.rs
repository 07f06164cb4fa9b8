//! Arbitrary bytes as a DDS sample on the node's camera topics, taken apart as its subscriptions
//! take one (RustDDS: `SerializedPayload::from_bytes`, then `CDRDeserializerAdapter` when it
//! supports the representation) into a `sensor_msgs/Image` and a `sensor_msgs/CompressedImage`,
//! then converted as the node converts frames (`ros::msg::image_to_rgb`, `compressed_to_rgb`).
//! A message that decodes, written back with RustDDS's CDR writer (what a publisher sends),
//! decodes to the same message; an accepted raw frame has the size the message declares and
//! every pixel from its row (`step`) and column of `data`; an accepted compressed frame has the
//! size its PNG or JPEG header declares.
#![no_main]

use image::{ImageFormat, ImageReader, RgbImage};
use libfuzzer_sys::fuzz_target;
use litevla::ros::msg::{compressed_to_rgb, image_to_rgb, CompressedImage, Image};
use ros2_client::dds::rustdds::bytes::Bytes;
use ros2_client::dds::rustdds::no_key::DeserializerAdapter;
use ros2_client::dds::rustdds::serialization::to_writer_with_rep_id;
use ros2_client::dds::rustdds::{CDRDeserializerAdapter, SerializedPayload};
use serde::{de::DeserializeOwned, Serialize};
use std::fmt::Debug;
use std::io::Cursor;

/// The message a subscription hands the node, or `None` where RustDDS drops the sample.
fn receive<M>(sample: &SerializedPayload) -> Option<M>
where
    M: DeserializeOwned + Serialize + PartialEq + Debug,
{
    let rep = sample.representation_identifier;
    if !CDRDeserializerAdapter::<M>::supported_encodings().contains(&rep) {
        return None;
    }
    let m = CDRDeserializerAdapter::<M>::from_bytes(&sample.value, rep).ok()?;
    let mut again = Vec::new();
    to_writer_with_rep_id(&mut again, &m, rep).expect("a decoded message serializes");
    let back = CDRDeserializerAdapter::<M>::from_bytes(&again, rep)
        .unwrap_or_else(|e| panic!("{m:?} written back does not decode: {e}"));
    assert_eq!(back, m, "CDR round trip");
    Some(m)
}

/// Each output pixel is the input pixel at `y * step + x * channels`, channels reordered to RGB
/// (mono repeated); written apart from `image_to_rgb`'s row loop.
fn check_raw(m: &Image, img: &RgbImage) {
    assert_eq!(img.dimensions(), (m.width, m.height), "declared size");
    let (channels, order) = match m.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" => (1, [0, 0, 0]),
        other => panic!("accepted encoding {other:?}"),
    };
    for (x, y, px) in img.enumerate_pixels() {
        let at = y as usize * m.step as usize + x as usize * channels;
        let want = order.map(|c| m.data.get(at + c).copied());
        assert_eq!(
            px.0.map(Some),
            want,
            "pixel ({x}, {y}) of {} {}x{} step {} ({} bytes)",
            m.encoding,
            m.width,
            m.height,
            m.step,
            m.data.len()
        );
    }
}

/// The size in the PNG or JPEG header, read without decoding the pixels.
fn header_size(data: &[u8]) -> Option<(u32, u32)> {
    [ImageFormat::Png, ImageFormat::Jpeg]
        .into_iter()
        .find_map(|f| {
            ImageReader::with_format(Cursor::new(data), f)
                .into_dimensions()
                .ok()
        })
}

fuzz_target!(|data: &[u8]| {
    let Ok(sample) = SerializedPayload::from_bytes(&Bytes::copy_from_slice(data)) else {
        return;
    };
    if let Some(m) = receive::<Image>(&sample) {
        if let Ok(img) = image_to_rgb(&m) {
            check_raw(&m, &img);
        }
    }
    if let Some(m) = receive::<CompressedImage>(&sample) {
        if let Ok(img) = compressed_to_rgb(&m) {
            assert_eq!(
                header_size(&m.data),
                Some(img.dimensions()),
                "format {:?}",
                m.format
            );
        }
    }
});
