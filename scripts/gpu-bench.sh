#!/usr/bin/env bash
# The GPU's figures in one JSON:
# - frame -> action: the 256M Q4_K_M with every layer and the mmproj on the GPU
#   (`--n-gpu-layers -1`), against stock llama-mtmd-cli built with CUDA from the same vendored
#   llama.cpp, in one `litevla bench --peers` run;
# - the 256M fine-tune step and the vision forward in candle on the GPU (`bench-train --device
#   cuda`) beside PyTorch + PEFT on the same GPU ($LITEVLA_PYTHON, else ~/.cache/litevla-py:
#   python/requirements.txt's torch, a CUDA wheel), in one run.
# The JSON is the bench report (every run's time, stages, both builds with their GPUs, the peer)
# plus `gpu_bench` (model, build times, the bench-train report, the issue's goals: p50 < 30 ms,
# p99/p50 < 1.05, step <= 0.9x PyTorch's with the same first loss within 1e-4 relative). Exit 1
# when a goal is missed.
#
#   scripts/gpu-bench.sh [--out gpu-bench.json] [--work DIR] [--runs 300]
#                        [--litevla BIN] [--mtmd-cli BIN]
#
# Without --litevla / --mtmd-cli it builds both (scripts/build-cuda.sh --candle; CMake for the CLI) for
# the GPU that nvidia-smi reports; cached under ~/.cache, a second run builds nothing. The model
# is the real-text 256M (SmolLM2-135M-Instruct under a scaffolded vision tower; the GGUF from
# scripts/fetch-smollm2.sh in $LITEVLA_WEIGHTS) when that file is there, else the random-init
# 256M of the same shapes, which times the same (the JSON says which). It carries a bins
# contract from a one-step LoRA (the contract is what `bench` parses; one step leaves the weights
# within one optimizer step of the base; it trains on the GPU, `--device auto`). Not yet run on
# a GPU machine (none lent to the sessions that wrote it).
set -euo pipefail
cd "$(dirname "$0")/.."
out=gpu-bench.json
work="${TMPDIR:-/tmp}/litevla-gpu-bench"
runs=300
bin=""
mtmd=""
while [ $# -gt 0 ]; do
    case "$1" in
        --out) out="$2"; shift 2 ;;
        --work) work="$2"; shift 2 ;;
        --runs) runs="$2"; shift 2 ;;
        --litevla) bin="$2"; shift 2 ;;
        --mtmd-cli) mtmd="$2"; shift 2 ;;
        *) echo "gpu-bench.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done

if ! command -v nvidia-smi >/dev/null || ! nvidia-smi -L >/dev/null 2>&1; then
    echo "gpu-bench.sh: no GPU here (nvidia-smi finds none); run it on a machine with an NVIDIA GPU" >&2
    exit 1
fi
gpu=$(nvidia-smi --query-gpu=name,compute_cap,driver_version --format=csv,noheader | head -1)
cap=$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader | head -1 | tr -d ' .')
export CUDA_ARCHS="${CUDA_ARCHS:-$cap-real}"
echo "gpu-bench: $gpu; CUDA archs $CUDA_ARCHS"
mkdir -p "$work"
t0=$(date +%s)

if [ -z "$bin" ]; then
    CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/litevla-cuda-target}" scripts/build-cuda.sh --candle
    bin="${CARGO_TARGET_DIR:-$HOME/.cache/litevla-cuda-target}/release/litevla"
fi
t_ours=$(date +%s)

if [ -z "$mtmd" ]; then
    # The same llama.cpp the crate vendors, with only mtmd's tools configured (docs/runtime.md).
    src=$(ls -d "$HOME"/.cargo/registry/src/*/llama-cpp-sys-2-0.1.161/llama.cpp | head -1)
    tree="$HOME/.cache/llama-mtmd-cli-cuda-$CUDA_ARCHS"
    mtmd="$tree/build/bin/llama-mtmd-cli"
    if [ ! -x "$mtmd" ]; then
        rm -rf "$tree" && mkdir -p "$tree" && cp -a "$src" "$tree/src"
        printf 'add_subdirectory(mtmd)\n' > "$tree/src/tools/CMakeLists.txt"
        cmake -S "$tree/src" -B "$tree/build" -DCMAKE_BUILD_TYPE=Release -DGGML_NATIVE=ON \
            -DGGML_CUDA=ON -DGGML_CUDA_NO_VMM=ON -DCMAKE_CUDA_ARCHITECTURES="$CUDA_ARCHS" \
            -DLLAMA_CURL=OFF -DLLAMA_OPENSSL=OFF -DBUILD_SHARED_LIBS=OFF -DLLAMA_BUILD_TESTS=OFF \
            -DLLAMA_BUILD_EXAMPLES=OFF -DLLAMA_BUILD_SERVER=OFF -DLLAMA_BUILD_APP=OFF >/dev/null
        cmake --build "$tree/build" --target llama-mtmd-cli -j "$(nproc)"
    fi
fi
t_stock=$(date +%s)

weights="${LITEVLA_WEIGHTS:-$HOME/.cache/litevla-weights}/SmolLM2-135M-Instruct.Q4_1.gguf"
if [ -f "$weights" ]; then
    model="real-text 256M (SmolLM2-135M-Instruct text, scaffolded vision tower, seed 0)"
    text_from=(--text-from "$weights")
    m="$work/real-text"
else
    model="random-init 256M (scaffold --preset smolvlm-256m --seed 0; $weights not found)"
    text_from=()
    m="$work/random"
fi
# Each step is skipped when its output is complete, so a rerun redoes only what is missing.
name=gpu256
mkdir -p "$m"
[ -f "$m/base/config.json" ] ||
    "$bin" scaffold --preset smolvlm-256m --seed 0 --out "$m/base" --force "${text_from[@]}"
# Two episodes: fine-tune wants a validation split; the frames only carry the contract.
[ -d "$m/data" ] ||
    "$bin" data synth --out "$m/data" --episodes 2 --size 512 --world recipes/demo-world.toml \
        --val-fraction 0.5 --seed 7
[ -f "$m/lora/adapter/adapter_config.json" ] || {
    rm -rf "$m/lora"
    "$bin" fine-tune --recipe recipes/smolvlm-256m-real-text.toml --set base_model="$m/base" \
        --set dataset="$m/data" --set output="$m/lora" --set train.max_steps=1 \
        --set train.batch_size=1 --set train.eval_every=0 --set train.checkpoint_every=0 \
        --set schedule.warmup_steps=0
}
[ -f "$m/$name/config.json" ] ||
    "$bin" merge --base "$m/base" --adapter "$m/lora/adapter" --out "$m/$name" --force
[ -f "$m/export/mmproj-$name-f16.gguf" ] ||
    "$bin" export --model "$m/$name" --quant q4_k_m --mmproj-quant f16 --out "$m/export" \
        --threads "$(nproc)"
t_model=$(date +%s)

# The step on the paper's recipe (recipes/smolvlm-256m-lora.toml, bench-train's default).
python="${LITEVLA_PYTHON:-$HOME/.cache/litevla-py/bin/python}"
peer=()
[ -x "$python" ] && peer=(--python "$python")
"$bin" bench-train --model "$m/base" --device cuda --steps 20 --warmup 3 --vision-runs 10 \
    "${peer[@]}" --json "$work/bench-train.json"
t_train=$(date +%s)

report="$work/bench.json"
"$bin" bench --model "$m/export/$name-q4_k_m.gguf" --mmproj "$m/export/mmproj-$name-f16.gguf" \
    --runs "$runs" --warmup 10 --n-gpu-layers -1 --peers --peer-runs 10 --llama-mtmd-cli "$mtmd" \
    --json "$report"
t_bench=$(date +%s)

python3 - "$report" "$out" "$gpu" "$model" "$CUDA_ARCHS" "$work/bench-train.json" \
    $((t_ours - t0)) $((t_stock - t_ours)) $((t_model - t_stock)) $((t_train - t_model)) \
    $((t_bench - t_train)) <<'EOF'
import json, sys
src, out, gpu, model, archs, train_src = sys.argv[1:7]
ours_s, stock_s, model_s, train_s, bench_s = map(int, sys.argv[7:12])
r = json.load(open(src))
s = r["end_to_end"]
p50, p99 = s["p50_ms"], s["p99_ms"]
goals = {
    "p50_below_30_ms": {"value": p50, "met": p50 < 30.0},
    "p99_over_p50_below_1.05": {"value": p99 / p50, "met": p99 / p50 < 1.05},
}
t = json.load(open(train_src))
if t.get("torch"):
    ours, theirs = t["litevla"], t["torch"]
    ratio = ours["median_s"] / theirs["median_s"]
    rel = abs(ours["first_loss"] - theirs["first_loss"]) / abs(theirs["first_loss"])
    goals["step_at_most_0.9x_pytorch"] = {"value": ratio, "met": ratio <= 0.9}
    goals["first_loss_within_1e-4_relative"] = {"value": rel, "met": rel <= 1e-4}
else:
    print("gpu-bench: no PyTorch peer (no torch venv): the step goals are not measured")
    goals["step_at_most_0.9x_pytorch"] = {"value": float("nan"), "met": False}
r["gpu_bench"] = {
    "gpu": gpu, "model": model, "cuda_archs": archs, "goals": goals, "bench_train": t,
    "seconds": {"build_litevla": ours_s, "build_stock": stock_s, "model": model_s,
                "bench_train": train_s, "bench": bench_s},
}
tmp = out + ".tmp"
json.dump(r, open(tmp, "w"), indent=2)
import os
os.replace(tmp, out)
for k, g in goals.items():
    print(f"gpu-bench: {k}: {g['value']:.3f} {'met' if g['met'] else 'NOT met'}")
print(f"gpu-bench: wrote {out}")
sys.exit(0 if all(g["met"] for g in goals.values()) else 1)
EOF
