#!/usr/bin/env bash
# The demo's pretrained stand-in base, made once and cached outside the clone: the tiny
# scaffold (seed 0, fan-in, as `litevla demo` makes it) pretrained by recipes/pretrain-tiny.toml
# (1800 steps of 16 frames, the vision tower frozen: 16 min 19 s measured on 2 cores with the
# release binary; an estimated 24 min with the test build's, from its 20 frames/s). A base that
# steers needs that many frames (docs/recipes.md, "The demo's pretraining budget"), more than
# the quick demo's 3 minutes hold, so CI pretrains it once, like fetched weights, and the
# steering test fine-tunes from it (`litevla demo --base`).
#
# Usage: scripts/pretrained-base.sh LITEVLA_BIN [CACHE_ROOT]
#   (default CACHE_ROOT: $HOME/.cache/litevla-pretrained). Prints the model folder.
# The cache key is a hash of what decides the base's weights: the recipe, the scaffold and its
# tokenizer, the scenes and their questions, and the pretraining code. A killed run resumes
# from its last checkpoint on the next call; the finished folder appears by rename, so a cache
# entry is always complete.
set -euo pipefail

BIN=$(realpath "$1")
ROOT=${2:-$HOME/.cache/litevla-pretrained}
cd "$(dirname "$0")/.."

# The recipe's comments are not part of it (the file has no `#` inside a value).
key=$( { sed -e 's/#.*//' -e '/^[[:space:]]*$/d' recipes/pretrain-tiny.toml
    cat $(git ls-files src/model/scaffold.rs src/model/scaffold src/pretrain src/sim | sort); } |
    sha256sum | cut -c1-16)
DONE="$ROOT/$key"
if [ -f "$DONE/summary.json" ] && [ -f "$DONE/model/model.safetensors" ]; then
    echo "$DONE/model"
    exit 0
fi

WORK="$ROOT/.$key.partial"
mkdir -p "$WORK"
if [ ! -f "$WORK/base/model.safetensors" ]; then
    "$BIN" scaffold --preset tiny --seed 0 --init fan-in --out "$WORK/base" --force >&2
fi
resume=()
if ls -d "$WORK"/run/checkpoint-* >/dev/null 2>&1; then
    resume=(--resume)
else
    rm -rf "$WORK/run"   # killed before its first checkpoint: nothing to resume
fi
echo "pretrained-base: pretraining the stand-in base into $DONE (16-24 min on 2 cores)" >&2
"$BIN" pretrain --recipe recipes/pretrain-tiny.toml \
    --set "base_model=\"$WORK/base\"" --set "output=\"$WORK/run\"" "${resume[@]}" >&2
rm -rf "$WORK"/run/checkpoint-*   # the resume point, not needed once the run is done
mv "$WORK/run" "$DONE"
rm -rf "$WORK"
echo "$DONE/model"
