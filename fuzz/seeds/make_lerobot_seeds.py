"""Writes the lerobot_import fuzz seeds from the LeRobot image fixtures (tests/fixtures/lerobot,
written by HF `datasets` through tests/fixtures/make_lerobot.py): each seed is a little-endian
u16 length, that many bytes of `meta/info.json`, then one data parquet file, the input layout
fuzz/common/lerobot_dir.rs unpacks.

Run from the repository root: python fuzz/seeds/make_lerobot_seeds.py
"""
import struct
from pathlib import Path

root = Path(__file__).resolve().parents[2]
fixtures = root / "tests/fixtures/lerobot"
out = Path(__file__).parent / "lerobot_import"

for name, data in [
    ("v21_image", "data/chunk-000/episode_000000.parquet"),
    ("v30_image", "data/chunk-000/file-000.parquet"),
]:
    info = (fixtures / name / "meta/info.json").read_bytes()
    assert len(info) < 1 << 16, name
    seed = struct.pack("<H", len(info)) + info + (fixtures / name / data).read_bytes()
    (out / f"{name}.bin").write_bytes(seed)
    print("wrote", out / f"{name}.bin", len(seed), "bytes")
