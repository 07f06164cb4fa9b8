#!/usr/bin/env python3
"""The fine-tune step of `litevla bench-train`, in PyTorch + PEFT, for the same checkpoint,
sequence, LoRA setting and thread count. `litevla bench-train --python PATH` runs this script
and compares; by hand:

    python scripts/bench_train_torch.py --checkpoint DIR --inputs step.safetensors \
        --settings step.json --threads 2 --steps 10 --warmup 2

`step.safetensors` (written by the bench) holds the input ids (prompt + action tokens) and the
processor's pixel values; `step.json` the LoRA and AdamW settings and n_prompt. The step is the
one litevla's trainer takes with a frozen vision tower: the connector output is computed once
(not timed), then each step runs the text model on those features, lm_head on the rows that
predict the action tokens, cross-entropy, backward into the LoRA factors, gradient clipping
and AdamW. Prints one JSON line: per-step seconds, median, peak RSS (VmHWM). With
`--vision-runs N` it also times N more vision tower + connector forwards under no_grad (the
feature cache's pass) and reports how far its features are from litevla's (`features` in
step.safetensors).
"""
import argparse
import json
import os
import statistics
import sys
import time

import peft
import torch
import transformers
from peft import LoraConfig, get_peft_model
from safetensors.torch import load_file
from transformers import Idefics3ForConditionalGeneration

# The torch engine's transformers 4.x / 5.x shims and optimizer, so both run the same step.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python"))
from litevla_torch_train import DTYPE_KW, adamw, image_features, text_hidden  # noqa: E402


def peak_rss():
    """VmHWM of this process. Not getrusage's ru_maxrss: Linux keeps that across execve, so a
    child of the bench would report the bench's own peak when it is larger."""
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return None


def sync(device):
    """A GPU's kernels return before they ran: wait for them before reading the clock."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--inputs", required=True)
    ap.add_argument("--settings", required=True)
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--vision-runs", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    s = json.load(open(args.settings))
    # litevla's --device, which PyTorch names the same way ("cpu", "cuda:N").
    device = torch.device(s.get("device", "cpu"))
    t = {k: v.to(device) for k, v in load_file(args.inputs).items()}
    ids = t["input_ids"].to(torch.long)[None]
    pixels = t["pixel_values"][None]
    n_prompt, n_target = s["n_prompt"], ids.shape[1] - s["n_prompt"]

    base = Idefics3ForConditionalGeneration.from_pretrained(args.checkpoint, **{DTYPE_KW: torch.float32})
    cfg = LoraConfig(
        r=s["r"],
        lora_alpha=s["alpha"],
        lora_dropout=s["dropout"],
        target_modules=s["target_modules"],
        bias="none",
        task_type="CAUSAL_LM",
    )
    model = get_peft_model(base, cfg).to(device)
    model.train()
    inner = model.base_model.model  # Idefics3ForConditionalGeneration with LoRA layers
    with torch.no_grad():
        features = image_features(inner.model, pixels)
        vision_times = []
        for _ in range(args.vision_runs):
            t0 = time.perf_counter()
            image_features(inner.model, pixels)
            sync(device)
            vision_times.append(time.perf_counter() - t0)
    ours = t.get("features")
    vision_diff = None
    if ours is not None:
        vision_diff = (features.reshape(ours.shape) - ours).abs().max().item()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = adamw(params, s)
    target = ids[0, n_prompt:]

    def step():
        h = text_hidden(inner.model, ids, features)
        logits = inner.lm_head(h[0, n_prompt - 1 : n_prompt - 1 + n_target])
        loss = torch.nn.functional.cross_entropy(logits, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if s["max_grad_norm"] > 0:
            torch.nn.utils.clip_grad_norm_(params, s["max_grad_norm"])
        opt.step()
        return loss.item()

    times, losses = [], []
    for i in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        losses.append(step())
        dt = time.perf_counter() - t0
        if i >= args.warmup:
            times.append(dt)
    print(
        json.dumps(
            {
                "engine": f"torch {torch.__version__}",
                "transformers": transformers.__version__,
                "peft": peft.__version__,
                "device": str(device),
                "threads": torch.get_num_threads(),
                "attn_implementation": inner.config._attn_implementation,
                "seq_len": ids.shape[1],
                "lora_params": sum(p.numel() for p in params),
                "step_seconds": times,
                "median_s": statistics.median(times),
                "first_loss": losses[0],
                "peak_rss_bytes": peak_rss(),
                "vision_seconds": vision_times,
                "vision_median_s": statistics.median(vision_times) if vision_times else None,
                "vision_max_abs_diff": vision_diff,
            }
        )
    )


if __name__ == "__main__":
    main()
