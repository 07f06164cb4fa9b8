#!/usr/bin/env bash
# The aarch64 build (scripts/build-aarch64.sh) run on this x86 machine under qemu-aarch64:
#  1. the library's unit tests (none needs Python), `cargo test --lib` with qemu as the runner;
#  2. end to end: the quick demo's policy, trained and exported on x86 (`litevla demo --quick`),
#     validated on both machines' binaries with the same frames: its F32 GGUF (and the FP32
#     candle reference beside it) must give the same answers on aarch64 as on x86 (agreement,
#     errors, quality against the demonstrations and the worst frames, compared field by
#     field), and its Q4_K_M GGUF's figures are reported; then `litevla bench` of the Q4_K_M
#     pair under qemu (emulated: its times say nothing about an Orin).
#
#   scripts/test-aarch64.sh [--skip-unit] [--frames N] [--work DIR]
# Writes WORK/aarch64.json (the comparison); exit 1 when the F32 answers differ.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/aarch64-env.sh
source scripts/validate-builds.sh
read_check_args "$@"
skip_unit=0
for a in "${rest[@]}"; do
    case "$a" in
        --skip-unit) skip_unit=1 ;;
        *) echo "test-aarch64.sh: unknown argument $a" >&2; exit 2 ;;
    esac
done
target="${CARGO_TARGET_DIR:-target}"
a64="$target/$triple/release/litevla"
x86="${LITEVLA_X86_BIN:-$target/release/litevla}"
# Both builds are brought up to date (a no-op when nothing changed), so a cached binary from
# older sources is never the one tested; LITEVLA_X86_BIN names an x86 build the caller keeps.
scripts/build-aarch64.sh
[ -n "${LITEVLA_X86_BIN:-}" ] || cargo build --release --target-dir "$target"
[ -x "$x86" ] || { echo "test-aarch64.sh: no x86 binary at $x86" >&2; exit 1; }
t0=$(date +%s)

if [ "$skip_unit" = 0 ]; then
    echo "== unit tests under qemu-aarch64"
    cargo test --release --lib --target "$triple" --target-dir "$target"
fi
t1=$(date +%s)

echo "== the quick demo's policy, on x86"
"$x86" demo --quick --out "$work/demo"   # skips stages already done in WORK
d="$work/demo"
# No binfmt handler is assumed: aarch64 binaries run through qemu explicitly.
on_aarch64() { qemu-aarch64 "$a64" "$@"; }
for q in f32 q4_k_m; do
    echo "== validate $q: x86"
    validate_with "$x86" x86 "$q"
    echo "== validate $q: aarch64 (qemu)"
    validate_with on_aarch64 aarch64 "$q"
done
t2=$(date +%s)
echo "== bench q4_k_m: aarch64 (qemu)"
on_aarch64 bench --model "$d/export/demo-q4_k_m.gguf" --frames "$d/data/demo/images/000000" --runs 5 --warmup 1 \
    --threads 2 --json "$work/aarch64-bench.json"
t3=$(date +%s)

p50=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["end_to_end"]["p50_ms"])' \
    "$work/aarch64-bench.json")
python3 scripts/compare_validates.py "$work" x86 aarch64 "$work/aarch64.json" \
    unit_tests_s=$((t1 - t0)) validate_s=$((t2 - t1)) bench_s=$((t3 - t2)) \
    aarch64_bench_p50_ms_emulated="$p50"
