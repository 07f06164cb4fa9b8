#!/usr/bin/env bash
# The candle-cuda build (scripts/build-cuda.sh --candle-only: candle on the GPU, llama.cpp on the
# CPU) checked on a machine without a GPU, where `--device auto` must say so once and train on
# the CPU: the quick demo's data and recipe fine-tuned by the CPU build and by the candle-cuda
# build, then the quick demo's policy validated by both (candle is validate's FP32 reference).
# Without a GPU, both runs execute the same CPU code: the adapters must be byte-identical, the
# losses and held-out figures equal, and the validate reports equal field by field. An explicit
# `--device cuda` must be refused (exit 2) with CUDA's own reason. On a machine with a GPU the
# comparison is reported, not required equal (GPU kernels round differently).
#
#   scripts/test-candle-cuda.sh [--frames N] [--work DIR] [--steps N] [--profile P]
# --steps: fine-tune steps of each run (default 30); --profile: cargo profile of both builds
# (default release; dev is the tests' opt-level 3, and reuses their target folder's build).
# Writes WORK/candle-cuda.json; exit 1 when, without a GPU, anything differs or the warning or
# the refusal is missing. The candle-cuda binary links the NVIDIA driver's libcuda.so.1: it must
# be installed (Debian: libcuda1, which nvidia-cuda-toolkit brings) even where no GPU is.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/validate-builds.sh
read_check_args "$@"
steps=30 profile=release
# This check's own options, in pairs, from what read_check_args left.
for ((i = 0; i < ${#rest[@]}; i += 2)); do
    case "${rest[i]}=${rest[i + 1]:-}" in
        --steps=?*) steps="${rest[i + 1]}" ;;
        --profile=?*) profile="${rest[i + 1]}" ;;
        *) echo "test-candle-cuda.sh: unknown argument or missing value: ${rest[i]}" >&2; exit 2 ;;
    esac
done
target="${CARGO_TARGET_DIR:-$HOME/.cache/litevla-cuda-target}"
out_dir=$([ "$profile" = dev ] && echo debug || echo "$profile")
# Both builds from one target folder, each brought up to date (they share every dependency,
# llama.cpp's build included, but candle); they link to the same path, so the CPU one is
# copied aside first.
t_build=$(date +%s)
cargo build --profile "$profile" --target-dir "$target"
cpu="$work/litevla-cpu"
cp "$target/$out_dir/litevla" "$cpu"
CARGO_TARGET_DIR="$target" scripts/build-cuda.sh --candle-only --profile "$profile"
cuda="$work/litevla-candle-cuda"
cp "$target/$out_dir/litevla" "$cuda"
build_s=$(( $(date +%s) - t_build ))
gpu=0
command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1 && gpu=1
ldd "$cuda" | grep -q 'libcuda\.so' ||
    { echo "test-candle-cuda.sh: $cuda does not link libcuda: not a candle-cuda build" >&2; exit 1; }

echo "== the quick demo's data, recipe and policy, CPU build"
"$cpu" demo --quick --out "$work/demo"   # skips stages already done in WORK
d="$work/demo"
python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["recipe"])' "$d/demo.json" \
    > "$work/recipe.toml"
t0=$(date +%s)
for b in cpu cuda; do
    echo "== fine-tune, $b build ($steps steps)"
    rm -rf "$work/ft-$b"
    "${!b}" fine-tune --recipe "$work/recipe.toml" --set "output=$work/ft-$b" \
        --set "train.max_steps=$steps" --set "train.eval_every=$steps" \
        --set "train.checkpoint_every=$steps" 2> >(tee "$work/ft-$b.stderr" >&2) |
        tee "$work/ft-$b.stdout"
done
t1=$(date +%s)
for q in f32 q4_k_m; do
    for b in cpu cuda; do
        echo "== validate $q: $b build"
        validate_with "${!b}" "$b" "$q"
    done
done
t2=$(date +%s)
echo "== --device cuda, candle-cuda build"
refusal_rc=0
# Any frame will do (a `| head -1` here would end the script: SIGPIPE under pipefail).
frame=$(find "$d/data/demo/images" -name '*.png' -print -quit)
"$cuda" infer --model "$d/checkpoints/demo-merged" --image "$frame" \
    --instruction "drive to the red cube" --device cuda > "$work/refusal.stdout" \
    2> "$work/refusal.stderr" || refusal_rc=$?

rc=0
python3 - "$work" "$gpu" "$refusal_rc" "$steps" "$build_s" "$((t1 - t0))" "$((t2 - t1))" <<'EOF' || rc=$?
import hashlib, json, subprocess, sys

work, gpu, refusal_rc, steps, build_s, fine_tune_s, validate_s = sys.argv[1:]
gpu, refusal_rc = int(gpu), int(refusal_rc)
problems = []


def sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def losses(b):
    rows = [json.loads(l) for l in open(f"{work}/ft-{b}/metrics.jsonl")]
    return [(r["step"], r["loss"]) for r in rows], rows[-1].get("eval")


out = {"gpu_present": gpu, "steps": int(steps), "build_s": int(build_s),
       "fine_tune_s": int(fine_tune_s), "validate_s": int(validate_s)}
adapters = {b: sha(f"{work}/ft-{b}/adapter/adapter_model.safetensors") for b in ("cpu", "cuda")}
(l_cpu, e_cpu), (l_cuda, e_cuda) = losses("cpu"), losses("cuda")
out["adapter_sha256"] = adapters
out["final_loss"] = {"cpu": l_cpu[-1][1], "cuda": l_cuda[-1][1]}
out["eval"] = {"cpu": e_cpu, "cuda": e_cuda}
warned = open(f"{work}/ft-cuda.stderr").read()
out["fine_tune_warning"] = [l for l in warned.splitlines() if "--device auto" in l]
out["device_line"] = open(f"{work}/ft-cuda.stdout").read().strip().splitlines()[0]
out["refusal"] = {"exit": refusal_rc, "stderr": open(f"{work}/refusal.stderr").read().strip()}
if not gpu:
    if adapters["cpu"] != adapters["cuda"]:
        problems.append("the adapters differ")
    if l_cpu != l_cuda or e_cpu != e_cuda:
        problems.append("the losses or the held-out figures differ")
    if len(out["fine_tune_warning"]) != 1 or "on the CPU" not in out["fine_tune_warning"][0]:
        problems.append("the candle-cuda fine-tune did not warn once that candle runs on the CPU")
    if not out["device_line"].endswith("on cpu"):
        problems.append(f"the fine-tune's summary does not say cpu: {out['device_line']}")
    if refusal_rc != 2 or "--device cuda:0 CUDA device 0 is not usable" not in out["refusal"]["stderr"]:
        problems.append(f"--device cuda was not refused with exit 2 and CUDA's reason: {out['refusal']}")
subprocess.run([sys.executable, "scripts/compare_validates.py", work, "cpu", "cuda",
                f"{work}/validates.json"])
out["validate"] = json.load(open(f"{work}/validates.json"))
for q in ("f32", "q4_k_m"):
    # Both builds run llama.cpp's CPU code: the candidate's answers too must be equal.
    differ = out["validate"][q]["differing_fields"]
    if differ and not gpu:
        problems.append(f"the {q} validate reports differ in {differ}")
out["problems"] = problems
json.dump(out, open(f"{work}/candle-cuda.json", "w"), indent=2)
print(json.dumps(out, indent=2))
for p in problems:
    print(f"test-candle-cuda.sh: {p}", file=sys.stderr)
sys.exit(1 if problems else 0)
EOF
exit "$rc"
