#!/usr/bin/env bash
# Installs what `cargo build` needs on a fresh Debian/Ubuntu machine: cmake (llama-cpp-sys-2
# builds the vendored llama.cpp) and libclang (its bindgen step). Without libclang the build
# dies in a bindgen panic deep in the log; this script says so plainly instead.
# Usage: scripts/setup.sh [--check]   (--check: report only, install nothing)
set -euo pipefail

need=()
command -v cmake >/dev/null 2>&1 || need+=(cmake)
have_clang() {
  [ -n "${LIBCLANG_PATH:-}" ] && ls "$LIBCLANG_PATH"/libclang*.so* >/dev/null 2>&1 && return 0
  compgen -G "/usr/lib/llvm-*/lib/libclang.so*" >/dev/null ||
    compgen -G "/usr/lib/*-linux-gnu/libclang-*.so*" >/dev/null
}
have_clang || need+=(libclang-dev)
command -v c++ >/dev/null 2>&1 || need+=(g++)

if [ ${#need[@]} -eq 0 ]; then
  echo "setup: build dependencies present (cmake, libclang, a C++ compiler)"
  exit 0
fi
if [ "${1:-}" = "--check" ]; then
  echo "setup: missing ${need[*]}: install with: sudo apt-get install -y ${need[*]}" >&2
  exit 1
fi
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
if ! command -v apt-get >/dev/null 2>&1; then
  echo "setup: missing ${need[*]} and no apt-get here: install cmake and libclang (LLVM) with" \
    "your package manager, or set LIBCLANG_PATH to the folder holding libclang.so" >&2
  exit 1
fi
echo "setup: installing ${need[*]}"
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${need[@]}" >/dev/null
echo "setup: done"
