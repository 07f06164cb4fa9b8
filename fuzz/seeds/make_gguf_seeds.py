"""Writes the gguf_metadata fuzz seeds with gguf-py (llama.cpp's own writer, PyPI `gguf` 0.19.0):
small GGUF v3 files with every metadata value type, a few tiny tensors of several types, and the
action contract under `litevla.contract.json`, as `litevla export` stores it.

Run from the repository root: python fuzz/seeds/make_gguf_seeds.py
"""
from pathlib import Path

import numpy as np
import gguf

seeds = Path(__file__).parent
contract = (seeds / "action_contract" / "bins.json").read_text()


def write(name, arch, alignment, with_contract):
    w = gguf.GGUFWriter(str(seeds / "gguf_metadata" / name), arch)
    w.add_name("fuzz seed")
    w.add_uint32("general.alignment", alignment)
    w.add_context_length(64)
    w.add_float32(f"{arch}.rope.freq_base", 10000.0)
    w.add_bool("clip.has_vision_encoder", True)
    w.add_int8("seed.i8", -3)
    w.add_uint16("seed.u16", 7)
    w.add_int64("seed.i64", -9)
    w.add_float64("seed.f64", 0.25)
    w.add_array("seed.ints", [1, 2, 3])
    w.add_array("seed.strs", ["<end_of_utterance>", "<global-img>"])
    if with_contract:
        w.add_string("litevla.contract.json", contract)
    w.add_tensor("token_embd.weight", np.arange(6, dtype=np.float32).reshape(2, 3))
    w.add_tensor("output_norm.weight", np.ones(4, dtype=np.float16))
    q8 = gguf.quants.quantize(np.linspace(-1, 1, 32, dtype=np.float32).reshape(1, 32),
                              gguf.GGMLQuantizationType.Q8_0)
    w.add_tensor("blk.0.attn_q.weight", q8, raw_dtype=gguf.GGMLQuantizationType.Q8_0)
    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()


write("text.gguf", "llama", 32, True)
write("mmproj.gguf", "clip", 64, False)
