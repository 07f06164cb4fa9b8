#!/usr/bin/env bash
# Installs what `cargo build` needs on a fresh Debian/Ubuntu machine: cmake (llama-cpp-sys-2
# builds the vendored llama.cpp) and libclang (its bindgen step). Without libclang the build
# dies in a bindgen panic deep in the log; this script says so plainly instead.
# Usage: scripts/setup.sh [--check]   (--check: report only, install nothing)
#        scripts/setup.sh --find-libclang   (print the libclang bindgen would load, or exit 1)
# SETUP_ROOT (tests only) prefixes every searched system folder, so a fake tree can stand in.
set -euo pipefail

# The search clang-sys (bindgen's loader) makes: LIBCLANG_PATH (a folder, or the file itself),
# then llvm-config's libdir, then the system folders; names libclang.so, libclang-N.so,
# libclang.so.N, libclang-N.so.N, but never libclang-cpp (a different library, which Debian's
# LLVM runtime packages ship without libclang itself).
is_libclang() {
  local name
  name=$(basename "$1")
  [ -f "$1" ] || return 1
  case "$name" in
    *-cpp.* | *-cpp) return 1 ;;
    libclang.so | libclang-*.so | libclang.so.* | libclang-*.so.*) return 0 ;;
  esac
  return 1
}
find_libclang() {
  local root="${SETUP_ROOT:-}" dirs=() d f
  if [ -n "${LIBCLANG_PATH:-}" ]; then
    # A file LIBCLANG_PATH names is taken when it is a libclang; else the search goes on.
    if [ -f "$LIBCLANG_PATH" ]; then
      is_libclang "$LIBCLANG_PATH" && { echo "$LIBCLANG_PATH"; return 0; }
    else
      dirs+=("$LIBCLANG_PATH")
    fi
  fi
  if [ -z "$root" ]; then
    if command -v "${LLVM_CONFIG_PATH:-llvm-config}" >/dev/null 2>&1; then
      dirs+=("$("${LLVM_CONFIG_PATH:-llvm-config}" --libdir 2>/dev/null || true)")
    fi
    local IFS=:
    # shellcheck disable=SC2206 # split on ':' on purpose
    dirs+=(${LD_LIBRARY_PATH:-})
    unset IFS
  fi
  shopt -s nullglob
  for d in "$root"/usr/local/lib* "$root"/usr/local/llvm*/lib* "$root"/usr/lib* \
    "$root"/usr/lib*/* "$root"/usr/lib/llvm-*/lib "$root"/usr/lib*/*/*; do
    [ -d "$d" ] && dirs+=("$d")
  done
  for d in "${dirs[@]}"; do
    [ -n "$d" ] || continue
    for f in "$d"/libclang.so "$d"/libclang-*.so "$d"/libclang.so.* "$d"/libclang-*.so.*; do
      is_libclang "$f" && { echo "$f"; shopt -u nullglob; return 0; }
    done
  done
  shopt -u nullglob
  return 1
}

if [ "${1:-}" = "--find-libclang" ]; then
  find_libclang
  exit $?
fi

need=()
command -v cmake >/dev/null 2>&1 || need+=(cmake)
find_libclang >/dev/null || need+=(libclang-dev)
command -v c++ >/dev/null 2>&1 || need+=(g++)

if [ ${#need[@]} -eq 0 ]; then
  echo "setup: build dependencies present (cmake, libclang at $(find_libclang), a C++ compiler)"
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
find_libclang >/dev/null || {
  echo "setup: installed ${need[*]} but still no libclang that bindgen would load;" \
    "set LIBCLANG_PATH to the folder holding libclang.so" >&2
  exit 1
}
echo "setup: done"
