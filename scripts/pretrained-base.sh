#!/usr/bin/env bash
# Remakes the demo's committed pretrained stand-in base, checkpoints/tiny-pretrained/: the tiny
# scaffold (seed 0, fan-in, as `litevla demo --scaffold` makes it) pretrained by
# recipes/pretrain-tiny.toml (1800 steps of 16 frames, the vision tower frozen; 16 min 19 s
# measured on 2 cores with the release binary, about 24 min with the test build's). The base
# is committed because the same recipe and seed end at different weights on different CPUs
# (2.9 degrees held-out bearing error on an AVX2 EPYC, 7.2 on an AVX-512 one): every machine
# and CI fine-tune the same bytes, and nobody pretrains before the demo.
#
# Usage: scripts/pretrained-base.sh LITEVLA_BIN [OUT]   (default OUT: checkpoints/tiny-pretrained)
# Writes OUT/model/ (HF layout), OUT/summary.json (the pretrain run record), OUT/metrics.jsonl,
# and OUT/provenance.json (recipe sha256, source commit, command, held-out bearing error, CPU,
# every file's sha256; tests/pretrained_base.rs checks the files against it). A killed run
# resumes from its last checkpoint on the next call (OUT.partial); OUT is replaced by rename
# only when the run is done, so it is never half-written.
set -euo pipefail

BIN=$(realpath "$1")
cd "$(dirname "$0")/.."
OUT=${2:-checkpoints/tiny-pretrained}
RECIPE=recipes/pretrain-tiny.toml
WORK="$OUT.partial"
mkdir -p "$WORK"
if [ ! -f "$WORK/base/model.safetensors" ]; then
    "$BIN" scaffold --preset tiny --seed 0 --init fan-in --out "$WORK/base" --force >&2
fi
resume=()
if [ -f "$WORK/run/summary.json" ] && [ -f "$WORK/run/model/model.safetensors" ]; then
    echo "pretrained-base: the run in $WORK/run is finished; writing $OUT" >&2
else
    if ls -d "$WORK"/run/checkpoint-* >/dev/null 2>&1; then
        resume=(--resume)
    else
        rm -rf "$WORK/run"   # killed before its first checkpoint: nothing to resume
    fi
    echo "pretrained-base: pretraining the stand-in base into $OUT (16-24 min on 2 cores)" >&2
    start=$(date +%s)
    "$BIN" pretrain --recipe "$RECIPE" \
        --set "base_model=\"$WORK/base\"" --set "output=\"$WORK/run\"" "${resume[@]}" >&2
    # Wall time of this call only (a resumed run's earlier part is not in it).
    echo $(( $(date +%s) - start )) > "$WORK/wall_seconds"
fi
wall=$(cat "$WORK/wall_seconds" 2>/dev/null || echo 0)

# The committed folder: the model, its run record and loss log, and the provenance.
NEW="$WORK/out"
rm -rf "$NEW" && mkdir -p "$NEW"
cp -r "$WORK/run/model" "$NEW/model"
cp "$WORK/run/summary.json" "$WORK/run/metrics.jsonl" "$NEW/"
commit=$(git rev-parse HEAD)
dirty=$( [ -z "$(git status --porcelain -- src recipes "$RECIPE")" ] && echo false || echo true )
python3 - "$NEW" "$RECIPE" "$commit" "$dirty" "$wall" "$("$BIN" --version)" "${resume[*]:-}" <<'PY'
import hashlib, json, os, platform, sys, time
out, recipe, commit, dirty, wall, version, resumed = sys.argv[1:8]
sha = lambda p: hashlib.sha256(open(p, "rb").read()).hexdigest()
cpu, flags = "unknown", set()
for line in open("/proc/cpuinfo"):
    if line.startswith("model name") and cpu == "unknown":
        cpu = line.split(":", 1)[1].strip()
    if line.startswith("flags") and not flags:
        flags = set(line.split(":", 1)[1].split())
summary = json.load(open(os.path.join(out, "summary.json")))
files = {}
for root, _, names in os.walk(out):
    for n in sorted(names):
        p = os.path.join(root, n)
        files[os.path.relpath(p, out)] = sha(p)
prov = {
    "what": "litevla's demo base: the tiny SmolVLM scaffold pretrained on questions about synthetic scenes",
    "recipe": recipe,
    "recipe_sha256": sha(recipe),
    "source_commit": commit,
    "source_dirty": dirty == "true",
    "litevla": version,
    "command": [
        f"litevla scaffold --preset tiny --seed 0 --init fan-in --out BASE",
        f"litevla pretrain --recipe {recipe} --set base_model=\"BASE\" --set output=\"RUN\""
        + (" (resumed)" if resumed else ""),
    ],
    "steps": summary["steps"],
    "frames": summary["frames"],
    "heldout_bearing_mae_deg": summary["eval"]["bearing_mae_deg"],
    "heldout_bearing_baseline_mae_deg": summary["eval"]["bearing_baseline_mae_deg"],
    "heldout_scenes": summary["eval"]["scenes"],
    "cpu": cpu,
    "cpu_isa": sorted(f for f in flags if f in {"avx2", "fma", "avx512f", "avx512bw", "avx512_bf16", "amx_tile"}),
    "machine": platform.machine(),
    "wall_seconds": int(wall),
    "made": time.strftime("%Y-%m-%d", time.gmtime()),
    "files": files,
}
with open(os.path.join(out, "provenance.json"), "w") as f:
    json.dump(prov, f, indent=2)
    f.write("\n")
PY
rm -rf "$OUT.old"
[ -e "$OUT" ] && mv "$OUT" "$OUT.old"
mv "$NEW" "$OUT"
rm -rf "$OUT.old" "$WORK"
echo "$OUT/model"
