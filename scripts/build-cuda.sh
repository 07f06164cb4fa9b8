#!/usr/bin/env bash
# GPU build of litevla: the vendored llama.cpp with GGML_CUDA (the engine of `bench`, `validate`,
# `sim` and the ROS node), optionally candle's CUDA kernels too. Installs the CUDA toolkit when
# it is missing and the script runs as root on Debian 12 (non-free `nvidia-cuda-toolkit`, CUDA
# 11.8, with gcc-11 as nvcc's host compiler); elsewhere it says what to install. On a Jetson,
# JetPack's toolkit in /usr/local/cuda is used as it is.
#
#   scripts/build-cuda.sh                 --features cuda: $target/release/litevla
#   scripts/build-cuda.sh --candle        --features cuda,candle-cuda: candle on the GPU too
#                                         (`--device`: fine-tune, pretrain, infer, bench-train,
#                                         the FP32 reference); after the plain build it compiles
#                                         candle's kernels only, not llama.cpp again
#   scripts/build-cuda.sh --candle-only   --features candle-cuda: a training binary, llama.cpp
#                                         on the CPU (no llama.cpp CUDA sources to compile)
#   scripts/build-cuda.sh --profile dev   another cargo profile (dev is the tests' opt-level 3)
#   CUDA_ARCHS="90-real" scripts/build-cuda.sh    other GPUs (default on x86-64: 87-real;90-real,
#                                                 the Orin's and H100-class; on aarch64, i.e. on
#                                                 the Orin itself: 87-real; nvcc 11.8 knows <= 90)
#
# `cuda` builds llama.cpp without CUDA's VMM pool (GGML_CUDA_NO_VMM), so the binary does not
# link libcuda: where no driver or GPU is found it warns and runs on the CPU. `candle-cuda`
# links libcuda (candle's cudarc links the driver API), so that binary needs the NVIDIA driver's
# library to start. CUDA's runtime and cuBLAS are linked statically (llama-cpp-sys-2 on Linux).
set -euo pipefail
cd "$(dirname "$0")/.."
features=cuda
profile=release
while [ $# -gt 0 ]; do
    case "$1" in
        --candle) features=cuda,candle-cuda ;;
        --candle-only) features=candle-cuda ;;
        --profile) profile="${2:?--profile needs a cargo profile}"; shift ;;
        *) echo "build-cuda.sh: unknown argument $1 (use --candle, --candle-only, --profile P)" >&2
           exit 2 ;;
    esac
    shift
done
# cargo's folder for the profile (dev builds into debug/).
out_dir=$([ "$profile" = dev ] && echo debug || echo "$profile")

[ -x /usr/local/cuda/bin/nvcc ] && export PATH="/usr/local/cuda/bin:$PATH"
if ! command -v nvcc >/dev/null; then
    if [ "$(id -u)" = 0 ] && grep -q '^VERSION_CODENAME=bookworm' /etc/os-release 2>/dev/null; then
        # Debian ships the toolkit in non-free; enable that component for the bookworm suites.
        cat > /etc/apt/sources.list.d/litevla-cuda.sources <<'EOF'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm bookworm-updates
Components: contrib non-free
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            nvidia-cuda-toolkit nvidia-cuda-dev
    else
        echo "build-cuda.sh: nvcc not found. Install the CUDA toolkit (Debian 12: nvidia-cuda-toolkit" \
            "from non-free; Ubuntu: nvidia-cuda-toolkit; NVIDIA's repo: cuda-toolkit-12-x; Jetson:" \
            "JetPack) and put nvcc on PATH" >&2
        exit 1
    fi
fi
command -v cmake >/dev/null || { echo "build-cuda.sh: cmake not found (apt-get install cmake)" >&2; exit 1; }
nvcc_version=$(nvcc --version | sed -n 's/.*release \([0-9.]*\).*/\1/p')

# llama-cpp-sys-2 hands CMAKE_* variables from the environment to CMake. Without an explicit
# list, a native CPU build asks CMake for the GPUs present (none on a build machine).
if [ "$(uname -m)" = aarch64 ]; then
    # On the Orin itself (JetPack 6: CUDA 12.6): its GPU only, and the CPU kernels the
    # cross build uses (scripts/aarch64-env.sh); a native aarch64 build has no target-cpu.
    archs="${CUDA_ARCHS:-87-real}"
    export GGML_CPU_ARM_ARCH="${GGML_CPU_ARM_ARCH:-armv8.2-a+dotprod+fp16}"
else
    archs="${CUDA_ARCHS:-87-real;90-real}"
fi
export CMAKE_CUDA_ARCHITECTURES="$archs"
# candle's kernels are PTX for one compute capability (JIT-compiled for newer GPUs): the lowest.
lowest=$(tr ';' '\n' <<<"$archs" | sed 's/-.*//' | sort -n | head -1)
export CUDA_COMPUTE_CAP="$lowest"

target="${CARGO_TARGET_DIR:-target}"
mkdir -p "$target"
target_abs="$(cd "$target" && pwd)"
major=${nvcc_version%%.*}
shim=""
if [ "$major" -lt 12 ]; then
    # Included from the target folder, so that the flags (and the stamp below) do not depend on
    # where the clone is; the stamp carries the shim's hash instead.
    mkdir -p "$target_abs/cuda-build"
    # Copied only when it differs: a newer mtime would make CMake recompile every CUDA source.
    cmp -s scripts/cuda/cuda11-pdl.cuh "$target_abs/cuda-build/cuda11-pdl.cuh" ||
        cp scripts/cuda/cuda11-pdl.cuh "$target_abs/cuda-build/cuda11-pdl.cuh"
    export CMAKE_CUDA_FLAGS="${CMAKE_CUDA_FLAGS:-} -include $target_abs/cuda-build/cuda11-pdl.cuh"
    shim=$(sha256sum scripts/cuda/cuda11-pdl.cuh | cut -c1-16)
fi
# llama-cpp-sys-2 configures CMake only once per build folder, so a change of archs or flags
# would not reach it: CUDA configures made with other settings are removed first.
stamp="$archs|${CMAKE_CUDA_FLAGS:-}|$shim"
if [ "$(cat "$target/.litevla-cuda-stamp" 2>/dev/null)" != "$stamp" ]; then
    for cache in "$target/$out_dir"/build/llama-cpp-sys-2-*/out/build/CMakeCache.txt; do
        if [ -f "$cache" ] && grep -q '^GGML_CUDA:BOOL=ON' "$cache"; then rm -rf "$(dirname "$cache")"; fi
    done
    echo "$stamp" > "$target/.litevla-cuda-stamp"
fi
# Debian's toolkit keeps its libraries in the multiarch folder, but llama-cpp-sys-2's link
# search (find_cuda_helper) looks only under BASE/lib64 for each BASE in CUDA_LIBRARY_PATH:
# give it one holding the static libraries it links. CUDA_PATH is what makes the crate's build
# script run again when this changes.
multiarch="/usr/lib/$(uname -m)-linux-gnu"
if [ ! -f /usr/local/cuda/lib64/libcudart_static.a ] && [ -f "$multiarch/libcudart_static.a" ]; then
    farm="$target_abs/cuda-libs"
    mkdir -p "$farm/lib64"
    for lib in cudart_static cublas_static cublasLt_static culibos; do
        ln -sf "$multiarch/lib$lib.a" "$farm/lib64/lib$lib.a"
    done
    export CUDA_LIBRARY_PATH="$farm" CUDA_PATH=/usr
fi
start=$(date +%s)
cargo build --profile "$profile" --features "$features" --target-dir "$target"
secs=$(( $(date +%s) - start ))
bin="$target/$out_dir/litevla"
if [ "$features" = cuda ] && ldd "$bin" | grep -q 'libcuda\.so'; then
    echo "build-cuda.sh: $bin links libcuda; the cuda feature must not (GGML_CUDA_NO_VMM)" >&2
    exit 1
fi
echo "CUDA binary: $bin ($features, nvcc $nvcc_version, CUDA archs $archs, $(du -m "$bin" | cut -f1) MiB, ${secs} s)"
