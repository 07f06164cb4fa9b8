#!/usr/bin/env python3
"""Where in a checkpoint the turn rate is readable: probes trained on its frozen activations.

For each frame of a litevla dataset (train / val split of splits.json) this fits, on the train
episodes, and reports the validation MAE of angular_z against the constant (train median):
  - an attention-pool readout (learned query, 64-wide keys and values, ReLU head) over the
    connector's image tokens and over the vision tower's patches;
  - ridge regression over the flattened connector output (best of 4 strengths, on val);
  - ridge regression over the hidden state at the last prompt position, after each text layer
    (what the answer token sees; best of 3 strengths).
One tile per frame (the frame at the tower's size), so a dataset's frames must be that size.
Used for docs/recipes.md "Why the policy does not steer".

    python research/probes/probe_steering.py --data D --model CHECKPOINT [--steps 800]
"""
import argparse
import json

import numpy as np
import torch
from PIL import Image
from transformers import AutoProcessor, Idefics3ForConditionalGeneration


def ridge(xa, ya, xb, lam):
    mu, sd = xa.mean(0), xa.std(0) + 1e-6
    a, b = (xa - mu) / sd, (xb - mu) / sd
    ym = ya.mean()
    if a.shape[1] > a.shape[0]:  # dual form
        alpha = np.linalg.solve(a @ a.T + lam * np.eye(len(a)), ya - ym)
        return b @ (a.T @ alpha) + ym
    w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (ya - ym))
    return b @ w + ym


def attention_probe(feats, y, train, steps, seed=0):
    torch.manual_seed(seed)
    f = (feats - feats[train].mean((0, 1))) / feats[train].std()
    dim = f.shape[-1]
    query = torch.nn.Parameter(torch.zeros(dim))
    wk, wv = torch.nn.Linear(dim, 64), torch.nn.Linear(dim, 64)
    head = torch.nn.Sequential(torch.nn.ReLU(), torch.nn.Linear(64, 1))
    params = [query, *wk.parameters(), *wv.parameters(), *head.parameters()]
    opt = torch.optim.Adam(params, 1e-3)

    def predict(x):
        att = torch.softmax(wk(x) @ wk(query[None])[0] / 8, 1)
        return head((att[..., None] * wv(x)).sum(1))[:, 0]

    idx = torch.nonzero(train).squeeze(1)
    for _ in range(steps):
        b = idx[torch.randint(len(idx), (64,))]
        loss = (predict(f[b]) - y[b]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return (predict(f[~train]) - y[~train]).abs().mean().item()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--model", required=True)
    ap.add_argument("--steps", type=int, default=800)
    args = ap.parse_args()
    proc = AutoProcessor.from_pretrained(args.model)
    model = Idefics3ForConditionalGeneration.from_pretrained(args.model).eval()
    tile = model.config.vision_config.image_size
    proc.image_processor.size = {"longest_edge": tile}  # one tile, no split
    rows = [json.loads(line) for line in open(f"{args.data}/frames.jsonl")]
    val = set(json.load(open(f"{args.data}/splits.json"))["val"])
    patches, tokens, last = [], [], []
    with torch.no_grad():
        for r in rows:
            im = Image.open(f"{args.data}/{r['image']}").convert("RGB")
            if im.size != (tile, tile):
                raise SystemExit(f"{r['image']}: {im.size}, the probe needs {tile}x{tile} frames")
            msgs = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": r["instruction"]}]}]
            text = proc.apply_chat_template(msgs, add_generation_prompt=True)
            x = proc(text=text, images=[im], return_tensors="pt")
            pv = x["pixel_values"][0]
            vis = model.model.vision_model(pixel_values=pv).last_hidden_state
            patches.append(vis[-1])
            tokens.append(model.model.connector(vis)[-1])
            out = model(**x, output_hidden_states=True)
            last.append(torch.stack([h[0, -1] for h in out.hidden_states]))
    patches, tokens, last = torch.stack(patches), torch.stack(tokens), torch.stack(last).numpy()
    y = torch.tensor([r["action"][1] for r in rows], dtype=torch.float32)
    train = torch.tensor([r["episode"] not in val for r in rows])
    yn, tn = y.numpy(), train.numpy()
    const = float(np.abs(np.median(yn[tn]) - yn[~tn]).mean())
    report = {"frames": len(rows), "val_frames": int((~tn).sum()), "constant_mae": const}
    report["attention_probe_connector"] = attention_probe(tokens, y, train, args.steps)
    report["attention_probe_tower"] = attention_probe(patches, y, train, args.steps)
    flat = tokens.reshape(len(rows), -1).numpy()
    report["ridge_connector"] = min(
        float(np.abs(ridge(flat[tn], yn[tn], flat[~tn], lam) - yn[~tn]).mean()) for lam in (1e2, 1e3, 1e4, 1e5)
    )
    report["ridge_last_position_by_layer"] = [
        min(float(np.abs(ridge(last[tn, i], yn[tn], last[~tn, i], lam) - yn[~tn]).mean()) for lam in (1, 10, 100))
        for i in range(last.shape[1])
    ]
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
