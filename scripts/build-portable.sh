#!/usr/bin/env bash
# A release binary for shipping to other x86-64 machines. The default build
# (.cargo/config.toml) targets this machine's CPU (target-cpu=native: AVX-512, AMX where
# present), which may not run elsewhere. This one overrides it: Rust code at the x86-64
# baseline, llama.cpp with GGML_NATIVE=OFF (llama-cpp-sys-2's default: AVX2 + FMA + F16C, no
# AVX-512, weight repacking on), so it needs an AVX2 CPU (Haswell / Zen 1 or newer).
# Output: target/portable/release/litevla (or $CARGO_TARGET_DIR/portable/...).
# For the Jetson Orin (aarch64) see docs/runtime.md.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
export RUSTFLAGS="${PORTABLE_RUSTFLAGS:-}"   # set (even empty) wins over .cargo/config.toml
target="${CARGO_TARGET_DIR:-target}/portable"
cargo build --release --target-dir "$target" "$@"
"$target/release/litevla" --version >/dev/null   # it runs on this CPU too
echo "portable binary: $target/release/litevla"
