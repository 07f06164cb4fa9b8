#!/usr/bin/env python3
"""HF transformers FP32 peer for `litevla bench --peers`: one frame file -> generated tokens,
end to end (image decode from disk, the HF processor, generate), timed per run.

The frame takes the canonical litevla/mtmd layout: a 1x1 tile grid plus the overview, the same
two tile-size images litevla's engines encode. HF's processor itself never emits a 1x1 grid (it
skips splitting and sends only the overview), so the pixels come from the HF image processor's
own resize/rescale/normalize steps as the model fixtures build them (tests/fixtures/
make_model_fixtures.py, reused). Greedy, exactly --max-new-tokens tokens (the codec's answer
length). Prints one JSON line:
{"runs_ms": [...], "vision_ms": median, "prompt_tokens": N, "new_tokens": N, "images": 2}.
"""

import argparse
import json
import os
import statistics
import sys
import time

import torch
from PIL import Image
from transformers import AutoProcessor, Idefics3ForConditionalGeneration
from transformers.models.idefics3.processing_idefics3 import _prompt_split_image

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures"))
from make_model_fixtures import mtmd_pixel_stack  # noqa: E402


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

    model = Idefics3ForConditionalGeneration.from_pretrained(
        args.model, torch_dtype=torch.float32
    ).eval()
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

    vision_ms = []

    def vision_hook(_module, _inputs, _output):
        vision_ms.append((time.perf_counter() - vision_start[0]) * 1e3)

    vision_start = [0.0]
    model.model.vision_model.register_forward_pre_hook(
        lambda *_: vision_start.__setitem__(0, time.perf_counter())
    )
    model.model.vision_model.register_forward_hook(vision_hook)

    runs, prompt_tokens, new_tokens = [], 0, 0
    for i in range(args.warmup + args.runs):
        t0 = time.perf_counter()
        image = Image.open(args.image).convert("RGB")
        pixels, rows, cols, _ = mtmd_pixel_stack(ip, image, tile)
        block = _prompt_split_image(seq_len, rows, cols, processor.fake_image_token,
                                    processor.image_token, processor.global_image_tag)
        ids = tok(chat.replace(processor.image_token, block, 1), return_tensors="pt").input_ids
        with torch.no_grad():
            out = model.generate(input_ids=ids, pixel_values=pixels[None], max_new_tokens=n,
                                 min_new_tokens=n, do_sample=False, num_beams=1,
                                 pad_token_id=tok.pad_token_id)
        dt = (time.perf_counter() - t0) * 1e3
        prompt_tokens = ids.shape[1]
        new_tokens = out.shape[1] - prompt_tokens
        if i >= args.warmup:
            runs.append(dt)
    images = pixels.shape[0]
    print(
        json.dumps(
            {
                "runs_ms": runs,
                "vision_ms": statistics.median(vision_ms[args.warmup:]),
                "prompt_tokens": prompt_tokens,
                "new_tokens": new_tokens,
                "images": images,
            }
        )
    )


if __name__ == "__main__":
    main()
