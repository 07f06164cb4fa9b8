#!/usr/bin/env bash
# Cross build for the Jetson Orin's CPU (aarch64, Cortex-A78AE: Armv8.2-A with dot product and
# FP16), from an x86-64 Debian/Ubuntu machine. Installs what it needs (root: apt; else it says
# what is missing): the GNU cross toolchain and sysroot, and rustup's aarch64 std.
#
#   scripts/build-aarch64.sh            release binary: $target/aarch64-unknown-linux-gnu/release/litevla
#   scripts/build-aarch64.sh --tests    also builds the library's unit-test binary (what qemu runs)
#
# The vendored llama.cpp is built by llama-cpp-sys-2 through CMake with GGML_NATIVE=OFF and
# GGML_CPU_ARM_ARCH (default armv8.2-a+dotprod+fp16, the Orin; override for other boards), so
# its NEON, dot-product and FP16 kernels are compiled in. bindgen parses llama.cpp's headers
# against the cross sysroot. Run the result on an x86 machine with qemu-aarch64
# (scripts/test-aarch64.sh) or copy it to the board.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/aarch64-env.sh
tests=0
for a in "$@"; do
    case "$a" in
        --tests) tests=1 ;;
        *) echo "build-aarch64.sh: unknown argument $a (use --tests)" >&2; exit 2 ;;
    esac
done

need_apt=()
command -v aarch64-linux-gnu-gcc >/dev/null || need_apt+=(gcc-aarch64-linux-gnu)
command -v aarch64-linux-gnu-g++ >/dev/null || need_apt+=(g++-aarch64-linux-gnu)
[ -d "$sysroot/include" ] || need_apt+=(libc6-dev-arm64-cross)
command -v qemu-aarch64 >/dev/null || need_apt+=(qemu-user)
command -v cmake >/dev/null || need_apt+=(cmake)
command -v clang >/dev/null || [ -n "$(ls /usr/lib/llvm-*/lib/libclang.so* 2>/dev/null)" ] || need_apt+=(libclang-dev)
if [ ${#need_apt[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ]; then
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}"
    else
        echo "build-aarch64.sh: missing ${need_apt[*]}; install them (apt-get install ${need_apt[*]})" >&2
        exit 1
    fi
fi
rustup target list --installed | grep -qx "$triple" || rustup target add "$triple"

target="${CARGO_TARGET_DIR:-target}"
start=$(date +%s)
cargo build --release --target "$triple" --target-dir "$target"
if [ "$tests" = 1 ]; then
    cargo test --release --lib --target "$triple" --target-dir "$target" --no-run
fi
bin="$target/$triple/release/litevla"
case "$(file -b "$bin")" in
    *"ARM aarch64"*) ;;
    *) echo "build-aarch64.sh: $bin is not an aarch64 binary" >&2; exit 1 ;;
esac
echo "aarch64 binary: $bin ($(( $(date +%s) - start )) s)"
