# Sourced by scripts/build-aarch64.sh and scripts/test-aarch64.sh: the cross toolchain's
# settings for cargo, cc, CMake (through llama-cpp-sys-2) and bindgen.
triple=aarch64-unknown-linux-gnu
sysroot=/usr/aarch64-linux-gnu
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
export CXX_aarch64_unknown_linux_gnu=aarch64-linux-gnu-g++
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export BINDGEN_EXTRA_CLANG_ARGS_aarch64_unknown_linux_gnu="--sysroot=$sysroot -I$sysroot/include"
# The Orin's Cortex-A78AE; another board: set GGML_CPU_ARM_ARCH (gcc's -march value).
export GGML_CPU_ARM_ARCH="${GGML_CPU_ARM_ARCH:-armv8.2-a+dotprod+fp16}"
# .cargo/config.toml's target-cpu=native is for the x86 host only; nothing native here.
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUSTFLAGS="${AARCH64_RUSTFLAGS:-}"
# `cargo test --target aarch64...` and the scripts run aarch64 binaries through qemu.
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L $sysroot"
export QEMU_LD_PREFIX=$sysroot
