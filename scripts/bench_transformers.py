#!/usr/bin/env python3
"""HF transformers FP32 peer for `litevla bench --peers`: one frame file -> generated tokens,
end to end (image decode from disk, the HF processor, generate), timed per run.

The frame takes the canonical litevla/mtmd layout: a 1x1 tile grid plus the overview, the same
two tile-size images litevla's engines encode. HF's processor itself never emits a 1x1 grid (it
skips splitting and sends only the overview), so the pixels are built here by HF's own resize
rules (`pixel_stack`) and the prompt by its tile layout (`image_block`). Runs on transformers
4.x (the fixtures' 4.54.1) and 5.x (what a user installs today); the JSON line names the
versions. Greedy, exactly --max-new-tokens tokens (the codec's answer
length). Prints one JSON line:
{"runs_ms": [...], "vision_ms": [...], "prefill_ms": [...], "decode_ms_per_token": [...],
 "prompt_tokens": N, "new_tokens": N, "images": 2, "transformers": V, "torch": V,
 "cpu_capability": C}
(per run: the vision tower's forward; generate's first forward pass less the part of it the vision took (4.x runs the vision inside it, 5.x before it); the mean
of its later forward passes, one token each).
"""

import argparse
import json
import math
import statistics
import time

import torch
import transformers
from PIL import Image
from transformers import AutoProcessor, Idefics3ForConditionalGeneration

import numpy as np


# SmolVLM's image tokens (its tokenizer's added tokens; the processor exposes them under
# names that changed between transformers 4.x and 5.x, the strings did not).
FAKE, IMAGE, GLOBAL = "<fake_token_around_image>", "<image>", "<global-img>"


def image_block(seq_len, rows, cols):
    """The prompt text of one frame: each tile tagged with its grid cell, then the overview.

    The layout of transformers 4.x's private `_prompt_split_image` (which 5.x no longer has)
    and of mtmd's idefics3 path; built here so the peer runs on both major versions.
    """
    text = ""
    for r in range(rows):
        for c in range(cols):
            text += f"{FAKE}<row_{r + 1}_col_{c + 1}>" + IMAGE * seq_len
        text += "\n"
    return text + f"\n{FAKE}{GLOBAL}" + IMAGE * seq_len + FAKE


def even_up(n):
    return n + 1 if n % 2 else n


def pixel_stack(image, tile, rescale, mean, std):
    """Tiles of the refined frame (row-major) then the overview, normalized, (n, 3, S, S).

    HF Idefics3ImageProcessor's resize rules with PIL LANCZOS, written out because its
    resize API changed in transformers 5.x (SizeDict, CHW); on 4.54.1 the result equals the
    fixture script's mtmd_pixel_stack bit for bit (tests/fixtures/make_model_fixtures.py).
    """
    w, h = image.size
    # Stage 1: longest edge = tile, keeping the aspect ratio, the other side rounded up to even.
    if w >= h:
        w1, h1 = tile, even_up(int(tile / (w / h)))
    else:
        w1, h1 = even_up(int(tile * (w / h))), tile
    stage1 = image.resize((max(w1, 1), max(h1, 1)), Image.LANCZOS)
    # Stage 2: each side up to a multiple of the tile (resize_for_vision_encoder).
    aspect = w1 / h1
    if w1 >= h1:
        w2 = math.ceil(w1 / tile) * tile
        h2 = math.ceil(int(w2 / aspect) / tile) * tile
    else:
        h2 = math.ceil(h1 / tile) * tile
        w2 = math.ceil(int(h2 * aspect) / tile) * tile
    refined = stage1.resize((w2, h2), Image.LANCZOS)
    rows, cols = h2 // tile, w2 // tile
    tiles = [refined.crop((c * tile, r * tile, (c + 1) * tile, (r + 1) * tile))
             for r in range(rows) for c in range(cols)]
    tiles.append(refined.resize((tile, tile), Image.LANCZOS))
    mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
    # HF rescales in float64, then casts to float32 before normalizing.
    out = [np.transpose(((np.asarray(t, np.float64) * rescale).astype(np.float32) - mean) / std,
                        (2, 0, 1)) for t in tiles]
    return torch.from_numpy(np.stack(out).astype(np.float32)), rows, cols


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, help="HF-layout checkpoint folder")
    ap.add_argument("--image", required=True)
    ap.add_argument("--instruction", required=True)
    ap.add_argument("--max-new-tokens", type=int, required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    # transformers 5.x renamed `torch_dtype` to `dtype`; 4.x knows only the old name.
    major = int(transformers.__version__.split(".")[0])
    dtype_kw = {"dtype" if major >= 5 else "torch_dtype": torch.float32}
    model = Idefics3ForConditionalGeneration.from_pretrained(args.model, **dtype_kw).eval()
    processor = AutoProcessor.from_pretrained(args.model)
    cfg = model.config
    tile = cfg.vision_config.image_size
    seq_len = int((tile // cfg.vision_config.patch_size) ** 2 / cfg.scale_factor**2)
    tok, ip = processor.tokenizer, processor.image_processor
    messages = [
        {"role": "user", "content": [{"type": "image"}, {"type": "text", "text": args.instruction}]}
    ]
    chat = processor.apply_chat_template(messages, add_generation_prompt=True)
    n = args.max_new_tokens

    # Stage timers (perf_counter intervals, this run): the vision tower's forward, and every
    # forward pass of the whole model (generate's first is the prefill; each later one decodes
    # one token). 4.x runs the vision inside the first pass, 5.x before it (generate prepares the
    # image features first), so the prefill is the first pass less what of it the vision covers.
    vision_iv, forward_iv = [], []

    def timer(into):
        start = [0.0]
        pre = lambda *_: start.__setitem__(0, time.perf_counter())
        post = lambda *_: into.append((start[0], time.perf_counter()))
        return pre, post

    for module, into in [(model.model.vision_model, vision_iv), (model, forward_iv)]:
        pre, post = timer(into)
        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    def ms(a, b):
        return max(0.0, b - a) * 1e3

    runs, prompt_tokens, new_tokens = [], 0, 0
    stages = {"vision_ms": [], "prefill_ms": [], "decode_ms_per_token": []}
    for i in range(args.warmup + args.runs):
        vision_iv.clear()
        forward_iv.clear()
        t0 = time.perf_counter()
        image = Image.open(args.image).convert("RGB")
        pixels, rows, cols = pixel_stack(image, tile, ip.rescale_factor, ip.image_mean, ip.image_std)
        block = image_block(seq_len, rows, cols)
        ids = tok(chat.replace(IMAGE, block, 1), return_tensors="pt").input_ids
        with torch.no_grad():
            out = model.generate(input_ids=ids, pixel_values=pixels[None], max_new_tokens=n,
                                 min_new_tokens=n, do_sample=False, num_beams=1,
                                 pad_token_id=tok.pad_token_id)
        dt = (time.perf_counter() - t0) * 1e3
        prompt_tokens = ids.shape[1]
        new_tokens = out.shape[1] - prompt_tokens
        if i >= args.warmup:
            runs.append(dt)
            (f0, f1), later = forward_iv[0], forward_iv[1:]
            inside = sum(ms(max(a, f0), min(b, f1)) for a, b in vision_iv)
            stages["vision_ms"].append(sum(ms(a, b) for a, b in vision_iv))
            stages["prefill_ms"].append(ms(f0, f1) - inside)
            steps = [ms(a, b) for a, b in later]
            stages["decode_ms_per_token"].append(statistics.mean(steps) if steps else 0.0)
    images = pixels.shape[0]
    print(
        json.dumps(
            {
                "runs_ms": runs,
                **stages,
                "prompt_tokens": prompt_tokens,
                "new_tokens": new_tokens,
                "images": images,
                "transformers": transformers.__version__,
                "torch": torch.__version__,
                # The ISA torch's kernels dispatch to here (AVX2, AVX512, ...).
                "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            }
        )
    )


if __name__ == "__main__":
    main()
