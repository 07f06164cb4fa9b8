#!/usr/bin/env bash
# Builds every cargo-fuzz target in fuzz/ and runs each for SECONDS (default 60) from its
# committed seeds (fuzz/seeds/<target>/) plus the local corpus (fuzz/corpus/<target>/, not
# committed). Exits non-zero on the first crash; the input lands in fuzz/artifacts/<target>/.
# Prints each target's libFuzzer totals. See docs/fuzzing.md.
#
#   scripts/fuzz-smoke.sh [SECONDS]
#
# Needs `cargo install cargo-fuzz`. The stable toolchain builds it with RUSTC_BOOTSTRAP=1
# (cargo-fuzz passes nightly -Z flags). LITEVLA_FUZZ_TARGET_DIR sets the target dir
# (default fuzz/target); LITEVLA_FUZZ_TARGETS limits the run to some targets.
set -euo pipefail
secs=${1:-60}
root=$(cd "$(dirname "$0")/.." && pwd)
cd "$root"
command -v cargo-fuzz >/dev/null || {
    echo "fuzz-smoke: cargo-fuzz is not installed (cargo install cargo-fuzz)" >&2
    exit 2
}
export RUSTC_BOOTSTRAP=1
target_dir=${LITEVLA_FUZZ_TARGET_DIR:-$root/fuzz/target}
# The same dependency versions as the main build (fuzz/Cargo.lock is not committed).
[ -f fuzz/Cargo.lock ] || cp Cargo.lock fuzz/Cargo.lock
# Without a sanitizer: the code under test is safe Rust, and ASan would halve the rate on a
# 2-core machine; debug assertions (overflow checks included) stay on.
opts=(--sanitizer none --debug-assertions --target-dir "$target_dir")
targets=${LITEVLA_FUZZ_TARGETS:-$(cargo fuzz list)}
cargo fuzz build "${opts[@]}"
for t in $targets; do
    mkdir -p "fuzz/corpus/$t"
    log=$(mktemp)
    echo "fuzz-smoke: $t for ${secs}s"
    if ! cargo fuzz run "${opts[@]}" "$t" "fuzz/corpus/$t" "fuzz/seeds/$t" -- \
        -max_total_time="$secs" -print_final_stats=1 >"$log" 2>&1; then
        tail -n 40 "$log" >&2
        echo "fuzz-smoke: $t FAILED (input in fuzz/artifacts/$t/)" >&2
        exit 1
    fi
    execs=$(sed -n 's/^stat::number_of_executed_units: *//p' "$log")
    rate=$(sed -n 's/^stat::average_exec_per_sec: *//p' "$log")
    echo "fuzz-smoke: $t ok: $execs inputs, $rate inputs/s"
    rm -f "$log"
done
