#!/usr/bin/env python3
"""litevla's LoRA fine-tune on PyTorch DDP: the engine behind `litevla fine-tune --engine torch`.

litevla prepares everything this script reads (`OUTPUT/torch/`, docs/torch.md): the train split
as its own processor makes it (token ids, pixel tiles), the step plan (the frames of every
optimizer step and their learning rate, from litevla's sampler and schedule), the optimizer
settings, and the adapter's initial factors (PEFT format, A from the recipe's seed, B zero). So
this file reimplements none of litevla's preprocessing, sampling or schedule; it runs the same
step on another engine:

- the frozen vision tower and connector once per frame (no grad), the text model with the LoRA
  factors on the frames' token ids, lm_head on the rows that predict the answer;
- the loss: the summed NLL of the action tokens and the end token, divided by the step's token
  count over every rank and micro-batch (not a per-rank mean);
- DDP's gradient all-reduce (Accelerate, launched by torchrun or `accelerate launch`), one sync
  per optimizer step (no_sync on the other micro-batches), clipping, AdamW;
- rank 0 writes the run folder in litevla's layout: `adapter/` (PEFT), `metrics.jsonl`,
  `checkpoint-NNNNNN/` (whole or absent), `torch/summary.json`; `--resume` continues from the
  newest checkpoint.

Run it through `litevla fine-tune --engine torch` (which also evaluates and writes the page), or
by the command `litevla fine-tune --engine torch --print-command` prints.
"""
import argparse
import contextlib
import ctypes
import inspect
import json
import os
import shutil
import signal
import sys
import time

import torch
import torch.nn.functional as F
import transformers
from accelerate import Accelerator
from peft import PeftModel, set_peft_model_state_dict
from safetensors.torch import load_file
from transformers import Idefics3ForConditionalGeneration
from transformers.modeling_outputs import BaseModelOutputWithPooling
from transformers.models.idefics3.modeling_idefics3 import Idefics3Model

CHECKPOINT_PREFIX = "checkpoint-"
PLAN_FORMAT = 1
# Runs on transformers 4.x (requirements.txt's 4.54.1) and 5.x, which renamed from_pretrained's
# `torch_dtype` to `dtype` (4.54 knows only the old name).
DTYPE_KW = "dtype" if int(transformers.__version__.split(".")[0]) >= 5 else "torch_dtype"
# 5.x replaced the text model's `image_hidden_states` with `mm_encoder_outputs`; asked once here,
# not on every step.
TAKES_IMAGE_HIDDEN_STATES = "image_hidden_states" in inspect.signature(Idefics3Model.forward).parameters


def fail(msg):
    print(f"litevla torch engine: {msg}", file=sys.stderr)
    sys.exit(2)


def die_with_parent():
    """Linux: this worker is SIGKILLed when its launcher dies, so `kill -9` of
    `litevla fine-tune` (which gives the launcher the same rule) stops every process of the run
    and none is left writing into the run folder a resumed run uses."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def write_atomic(path, text):
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


class Plan:
    """`plan.json` + `plan.safetensors` + `train.safetensors`, as litevla wrote them."""

    def __init__(self, inputs):
        with open(os.path.join(inputs, "plan.json")) as f:
            self.meta = json.load(f)
        if self.meta.get("format") != PLAN_FORMAT:
            fail(f"{inputs}/plan.json is format {self.meta.get('format')}, this script reads {PLAN_FORMAT}")
        t = load_file(os.path.join(inputs, "plan.safetensors"))
        self.schedule = t["schedule"].tolist()  # (steps, frames per step), order (micro, rank, j)
        self.lr = t["lr"].tolist()
        self.examples = self.meta["examples"]
        self.tensors = load_file(os.path.join(inputs, "train.safetensors"))
        m = self.meta
        self.world, self.batch, self.accum = m["world"], m["batch_size"], m["grad_accum"]
        self.total = m["total_steps"]
        if len(self.schedule) != self.total or len(self.lr) != self.total:
            fail(f"{inputs}: the plan has {len(self.schedule)} steps, plan.json says {self.total}")

    def frames(self, step, micro, rank):
        """This rank's frames of one micro-batch: every rank reads the same plan, so all of them
        agree on the step's frames without a shuffle of their own."""
        b = self.batch
        start = (micro * self.world + rank) * b
        return self.schedule[step][start : start + b]

    def step_tokens(self, step):
        return sum(self.examples[i]["n_target"] for i in self.schedule[step])


class TargetLoss(torch.nn.Module):
    """One micro-batch's summed NLL over its target tokens: the module DDP wraps, so its
    backward is what the gradient all-reduce hooks into."""

    def __init__(self, peft):
        super().__init__()
        self.peft = peft

    def forward(self, ids, features, rows, targets):
        inner = self.peft.base_model.model  # Idefics3ForConditionalGeneration with LoRA layers
        h = text_hidden(inner.model, ids, features)
        logits = inner.lm_head(h[rows[0], rows[1]])
        return F.cross_entropy(logits, targets, reduction="sum")


def image_features(model, pixels):
    """The connector's output, (images, seq, hidden). 4.x's get_image_features returns that
    tensor; 5.x returns a BaseModelOutputWithPooling whose last_hidden_state is the vision
    tower's output (before the connector) and whose pooler_output is the connector's output,
    one (images * seq, hidden) tensor per sample."""
    out = model.get_image_features(pixels)
    if torch.is_tensor(out):
        return out
    pooled = torch.cat(list(out.pooler_output), 0)
    return pooled.reshape(out.last_hidden_state.shape[0], -1, pooled.shape[-1])


def text_hidden(model, ids, features):
    """The text model's last hidden states with `features` in the image slots. 5.x takes them as
    `mm_encoder_outputs` (get_image_features' output, of which it reads pooler_output); the old
    keyword lands in its **kwargs, silently unused."""
    if TAKES_IMAGE_HIDDEN_STATES:
        kw = {"image_hidden_states": features}
    else:
        kw = {"mm_encoder_outputs": {"image": BaseModelOutputWithPooling(pooler_output=features)}}
    return model(input_ids=ids, use_cache=False, **kw).last_hidden_state


def adamw(params, c):
    """torch's AdamW with a litevla recipe's [optimizer] settings (lr, beta1, beta2, eps,
    weight_decay)."""
    betas = (c["beta1"], c["beta2"])
    return torch.optim.AdamW(params, lr=c["lr"], betas=betas, eps=c["eps"], weight_decay=c["weight_decay"])


def frame_features(inner, pixels, slots):
    """The connector's output for every image slot of a frame (one tile serves every slot of a
    1x1 grid, as litevla's `fill_slots` does)."""
    f = image_features(inner.model, pixels[None])
    if f.shape[0] != slots:
        f = f.repeat(slots, 1, 1)
    return f


def batch(plan, feats, idx, pad_id, device):
    """Right-padded ids, the frames' features in order, and the (row, position) of every
    position that predicts a target token, with those targets. Under the causal mask no
    position sees the padding after it, as in litevla's batched pass."""
    seqs = [plan.tensors[f"ids.{i}"] for i in idx]
    length = max(s.shape[0] for s in seqs)
    ids = torch.full((len(seqs), length), pad_id, dtype=torch.long)
    rb, rp, targets = [], [], []
    for b, (i, s) in enumerate(zip(idx, seqs)):
        ids[b, : s.shape[0]] = s
        n_prompt = plan.examples[i]["n_prompt"]
        for p in range(n_prompt - 1, s.shape[0] - 1):
            rb.append(b)
            rp.append(p)
        targets.append(s[n_prompt:])
    features = torch.cat([feats[i] for i in idx], 0)
    rows = (torch.tensor(rb, device=device), torch.tensor(rp, device=device))
    return ids.to(device), features, rows, torch.cat(targets).to(device)


def latest_checkpoint(out):
    found = sorted(
        d for d in os.listdir(out) if d.startswith(CHECKPOINT_PREFIX) and d[len(CHECKPOINT_PREFIX) :].isdigit()
    )
    return os.path.join(out, found[-1]) if found else None


def save_adapter(peft, dst):
    """PEFT's own save, the factors only (PEFT would add the full lm_head/embedding weights for
    an lm_head target), written beside `dst` and renamed into place."""
    tmp = f"{dst}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    peft.save_pretrained(tmp, save_embedding_layers=False)
    shutil.rmtree(dst, ignore_errors=True)
    os.replace(tmp, dst)


def save_checkpoint(out, step, peft, opt, state):
    name = f"{CHECKPOINT_PREFIX}{step:06d}"
    tmp = os.path.join(out, f".{name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    peft.save_pretrained(tmp, save_embedding_layers=False)
    torch.save(opt.state_dict(), os.path.join(tmp, "optimizer.pt"))
    shutil.copy(os.path.join(out, "contract.json"), os.path.join(tmp, "contract.json"))
    write_atomic(os.path.join(tmp, "state.json"), json.dumps(state))
    dst = os.path.join(out, name)
    shutil.rmtree(dst, ignore_errors=True)
    os.replace(tmp, dst)


def dropout_seed(seed, step, rank):
    """Dropout masks from (seed, step, rank), so a resumed run draws the ones it would have."""
    return (seed * 1_000_003 + step * 4099 + rank) % (2**63)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--inputs", required=True, help="the folder litevla prepared (OUTPUT/torch)")
    ap.add_argument("--output", required=True, help="the run folder (the recipe's output)")
    ap.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    ap.add_argument("--threads", type=int, default=0, help="torch threads per process (0: torch's)")
    args = ap.parse_args()
    die_with_parent()
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    plan = Plan(args.inputs)
    m = plan.meta
    # Without cpu=True on a machine with no GPU, Accelerate would not join the process group
    # and every rank would train alone, with no gradient sync (docs/torch.md).
    acc = Accelerator(cpu=not torch.cuda.is_available())
    world, rank = acc.num_processes, acc.process_index
    if world != plan.world:
        fail(
            f"{args.inputs} was prepared for {plan.world} processes and this launch has {world}: "
            f"prepare again with --nproc/--nnodes matching the launch"
        )
    main_rank = acc.is_main_process
    out = args.output

    base = Idefics3ForConditionalGeneration.from_pretrained(m["base_model"], **{DTYPE_KW: torch.float32})
    peft = PeftModel.from_pretrained(base, os.path.join(args.inputs, "init-adapter"), is_trainable=True)
    trainable = [n for n, p in peft.named_parameters() if p.requires_grad]
    frozen_path = [n for n in trainable if "vision_model" in n or "connector" in n]
    if frozen_path:
        fail(f"the adapter reaches the vision path ({frozen_path[0]}); the torch engine trains text-model adapters")
    # One process per GPU where there are GPUs (Accelerate picks this rank's), else the CPU.
    device = acc.device
    peft.to(device)
    inner = peft.base_model.model
    pad_id = 0 if inner.config.image_token_id != 0 else 1

    # The frozen vision path once per frame this rank trains on.
    mine = sorted({i for step in range(plan.total) for micro in range(plan.accum) for i in plan.frames(step, micro, rank)})
    t_feat = time.perf_counter()
    peft.eval()
    with torch.no_grad():
        feats = {
            i: frame_features(inner, plan.tensors[f"pixels.{i}"].to(device), plan.examples[i]["slots"])
            for i in mine
        }
    feature_seconds = time.perf_counter() - t_feat

    opt_cfg = m["optimizer"]
    model = TargetLoss(peft)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = adamw(params, opt_cfg)

    start, losses = 0, []
    if args.resume:
        ck = latest_checkpoint(out)
        if ck is not None:
            with open(os.path.join(ck, "state.json")) as f:
                state = json.load(f)
            set_peft_model_state_dict(peft, load_file(os.path.join(ck, "adapter_model.safetensors")))
            opt.load_state_dict(torch.load(os.path.join(ck, "optimizer.pt"), map_location="cpu", weights_only=True))
            start, losses = state["step"], [tuple(x) for x in state["losses"]]
            if main_rank:
                print(f"litevla torch engine: resumed from {ck} at step {start}", file=sys.stderr)
    model, opt = acc.prepare(model, opt)

    metrics_path = os.path.join(out, "metrics.jsonl")
    kept = []
    if main_rank and os.path.exists(metrics_path):
        with open(metrics_path) as f:
            kept = [line for line in f if line.strip() and json.loads(line).get("step", 0) <= start]
    per_step = plan.batch * plan.accum * world
    t0 = time.perf_counter()
    last_print = 0.0
    loss = losses[-1][1] if losses else float("nan")
    model.train()
    for step in range(start, plan.total):
        torch.manual_seed(dropout_seed(m["seed"], step, rank))
        lr = plan.lr[step]
        for g in opt.param_groups:
            g["lr"] = lr
        tokens = plan.step_tokens(step)
        local = torch.zeros((), device=device)
        for micro in range(plan.accum):
            ids, features, rows, targets = batch(plan, feats, plan.frames(step, micro, rank), pad_id, device)
            # One all-reduce per optimizer step: the other micro-batches only accumulate.
            sync = contextlib.nullcontext() if micro == plan.accum - 1 else acc.no_sync(model)
            with sync:
                s = model(ids, features, rows, targets)
                # DDP averages the ranks' gradients; times world, that is the gradient of the
                # step's summed NLL over its global token count.
                acc.backward(s * (world / tokens))
            local = local + s.detach()
        if opt_cfg["max_grad_norm"] > 0:
            acc.clip_grad_norm_(params, opt_cfg["max_grad_norm"])
        opt.step()
        opt.zero_grad(set_to_none=True)
        loss = acc.reduce(local, reduction="sum").item() / tokens
        done = step + 1
        losses.append((done, loss))
        if main_rank:
            seconds = max(time.perf_counter() - t0, 1e-9)
            fps = (done - start) * per_step / seconds
            row = {"step": done, "loss": loss, "lr": lr, "frames_per_s": fps, "engine": "torch", "world": world}
            if done % m["log_every"] == 0 or done == plan.total:
                kept.append(json.dumps(row) + "\n")
                write_atomic(metrics_path, "".join(kept))
            if not args.quiet and (seconds - last_print >= 5.0 or done == plan.total or done == start + 1):
                last_print = seconds
                eta = (plan.total - done) * seconds / (done - start)
                print(
                    f"torch fine-tune: step {done}/{plan.total} loss {loss:.4f} lr {lr:.2e} "
                    f"{fps:.1f} frames/s ETA {eta:.0f} s",
                    file=sys.stderr,
                    flush=True,
                )
        every = m["checkpoint_every"]
        if (every > 0 and done % every == 0) or done == plan.total:
            if main_rank:
                state = {"step": done, "seed": m["seed"], "losses": losses}
                save_checkpoint(out, done, peft, opt, state)
            acc.wait_for_everyone()

    if main_rank:
        save_adapter(peft, os.path.join(out, "adapter"))
        steps_run = plan.total - start
        summary = {
            "steps": plan.total,
            "steps_run": steps_run,
            "final_loss": loss,
            "losses": losses,
            "step_seconds": (time.perf_counter() - t0) / max(steps_run, 1),
            "feature_seconds": feature_seconds,
            "feature_frames": len(mine),
            "world": world,
            "torch": torch.__version__,
            "backend": str(acc.state.backend) if world > 1 else None,
            "lora_params": sum(p.numel() for p in params),
        }
        write_atomic(os.path.join(args.inputs, "summary.json"), json.dumps(summary))
    acc.wait_for_everyone()
    acc.end_training()


if __name__ == "__main__":
    main()
