#!/usr/bin/env bash
# The CUDA build (scripts/build-cuda.sh) checked on a machine without a GPU, where it must say
# so and run on the CPU: the quick demo's policy (trained and exported by the CPU build,
# `litevla demo --quick`) validated by both binaries on the same frames. With no GPU the F32
# GGUF's answers must equal the CPU build's field by field (the same llama.cpp CPU code runs);
# the Q4_K_M figures are reported. Then `litevla bench` of the Q4_K_M pair with the CUDA binary,
# whose stderr must carry the no-device warning and whose report names the GPUs found (none).
# On a machine with a GPU the comparison is reported, not required equal (GPU kernels round
# differently), and the bench runs on the GPU.
#
#   scripts/test-cuda.sh [--frames N] [--work DIR]
# Writes WORK/cuda.json (the comparison); exit 1 when, without a GPU, the F32 answers differ or
# the warning is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/validate-builds.sh
read_check_args "$@"
[ ${#rest[@]} = 0 ] || { echo "test-cuda.sh: unknown argument ${rest[0]}" >&2; exit 2; }
target="${CARGO_TARGET_DIR:-$HOME/.cache/litevla-cuda-target}"
# Both builds come from one target folder (they share every dependency but llama.cpp), each
# brought up to date, so a binary from older sources is never the one tested. They link to the
# same path, so the CPU one is copied aside first.
cargo build --release --target-dir "$target"
cpu="$work/litevla-cpu"
cp "$target/release/litevla" "$cpu"
CARGO_TARGET_DIR="$target" scripts/build-cuda.sh
cuda="$target/release/litevla"
gpu=0
command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1 && gpu=1
t0=$(date +%s)

echo "== the quick demo's policy, CPU build"
"$cpu" demo --quick --out "$work/demo"   # skips stages already done in WORK
d="$work/demo"
for q in f32 q4_k_m; do
    echo "== validate $q: CPU build"
    validate_with "$cpu" cpu "$q"
    echo "== validate $q: CUDA build"
    validate_with "$cuda" cuda "$q"
done
t1=$(date +%s)
echo "== bench q4_k_m: CUDA build"
"$cuda" bench --model "$d/export/demo-q4_k_m.gguf" --frames "$d/data/demo/images/000000" --runs 20 \
    --warmup 2 --json "$work/cuda-bench.json" 2> >(tee "$work/cuda-bench.stderr" >&2)
t2=$(date +%s)

read -r p50 gpus < <(python3 -c '
import json, sys
r = json.load(open(sys.argv[1]))
print(r["end_to_end"]["p50_ms"], r["build"].split("GPUs: ")[-1].replace(" ", "_"))' "$work/cuda-bench.json")
if [ "$gpu" = 0 ] && ! grep -q "found no CUDA device" "$work/cuda-bench.stderr"; then
    echo "test-cuda.sh: no GPU here, but the CUDA binary did not say so" >&2
    exit 1
fi
rc=0
python3 scripts/compare_validates.py "$work" cpu cuda "$work/cuda.json" gpu_present="$gpu" \
    validate_s=$((t1 - t0)) bench_s=$((t2 - t1)) cuda_bench_p50_ms="$p50" gpus="$gpus" || rc=$?
if [ "$rc" != 0 ] && [ "$gpu" = 1 ]; then
    echo "test-cuda.sh: a GPU ran the CUDA build's F32 GGUF; its answers differ from the CPU's (reported above)"
    rc=0
fi
exit "$rc"
