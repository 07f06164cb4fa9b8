"""Writes the ros_image fuzz seeds: DDS samples (the 4-byte encapsulation header, then the CDR
body) of `sensor_msgs/Image` in each raw encoding the node converts, little- and big-endian, and
of `sensor_msgs/CompressedImage` holding PNG and JPEG frames from tests/fixtures/image.

The CDR writer below is checked first against rosbags' bytes in tests/fixtures/ros/cdr_golden.json
(an independent ROS 2 typestore), so it needs only the standard library.

Run from the repository root: python fuzz/seeds/make_ros_seeds.py
"""
import json
import struct
from pathlib import Path

root = Path(__file__).resolve().parents[2]
out = Path(__file__).parent / "ros_image"
images = root / "tests/fixtures/image"


class Cdr:
    """XCDR1 (what ROS 2 sends): each primitive aligned to its size from the body's start."""

    def __init__(self, little):
        self.little = little
        self.b = bytearray()

    def put(self, fmt, v):
        size = struct.calcsize(fmt)
        self.b += b"\0" * (-len(self.b) % size)
        self.b += struct.pack(("<" if self.little else ">") + fmt, v)

    def string(self, s):
        d = s.encode() + b"\0"
        self.put("I", len(d))
        self.b += d

    def octets(self, d):
        self.put("I", len(d))
        self.b += d

    def header(self, sec, nanosec, frame_id):
        self.put("i", sec)
        self.put("I", nanosec)
        self.string(frame_id)

    def sample(self):
        # Representation id CDR_LE = 00 01, CDR_BE = 00 00; options 00 00.
        return bytes([0, 1 if self.little else 0, 0, 0]) + bytes(self.b)


def image(stamp, frame_id, height, width, encoding, step, data, little=True):
    c = Cdr(little)
    c.header(*stamp, frame_id)
    c.put("I", height)
    c.put("I", width)
    c.string(encoding)
    c.put("B", 0 if little else 1)
    c.put("I", step)
    c.octets(data)
    return c.sample()


def compressed(stamp, frame_id, fmt, data):
    c = Cdr(True)
    c.header(*stamp, frame_id)
    c.string(fmt)
    c.octets(data)
    return c.sample()


golden = json.loads((root / "tests/fixtures/ros/cdr_golden.json").read_text())
assert image((5, 7), "cam", 2, 3, "bgr8", 9, bytes(range(18))).hex() == golden["image"]
assert (
    compressed((-3, 999999999), "camera_optical_frame", "jpeg", bytes([0xFF, 0xD8, 0xFF, 0xE0, 0]))
    .hex()
    == golden["compressed_image"]
)


def pixels(n):
    return bytes((i * 37 + 11) % 256 for i in range(n))


seeds = {
    "image_bgr8.cdr": image((5, 7), "cam", 2, 3, "bgr8", 9, bytes(range(18))),
    # Rows padded past width * channels, as drivers pad them.
    "image_mono8_padded.cdr": image((1, 2), "camera", 3, 5, "mono8", 8, pixels(24)),
    "image_rgb8.cdr": image((1765530000, 5), "camera_optical_frame", 2, 4, "rgb8", 12, pixels(24)),
    "image_bgra8.cdr": image((0, 0), "", 1, 3, "bgra8", 12, pixels(12)),
    "image_rgba8_be.cdr": image((9, 9), "cam", 2, 2, "rgba8", 8, pixels(16), little=False),
    "compressed_png.cdr": compressed((3, 4), "cam", "png", (images / "in_5x3.png").read_bytes()),
    "compressed_palette_png.cdr": compressed(
        (3, 4), "cam", "rgba8; png compressed rgba8", (images / "alpha_palette.png").read_bytes()
    ),
    "compressed_jpeg.cdr": compressed(
        (3, 4), "cam", "bgr8; jpeg compressed bgr8", (images / "photo.jpg").read_bytes()
    ),
}
for name, data in seeds.items():
    (out / name).write_bytes(data)
print("wrote", len(seeds), "seeds to", out)
