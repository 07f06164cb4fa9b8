// Force-included into llama.cpp's CUDA sources by scripts/build-cuda.sh when nvcc is older than
// 12.0 (Debian 12's toolkit is 11.8). llama.cpp turns on programmatic dependent launch from
// CUDA 11.8 on and calls its device-side functions on Hopper (sm_90), but CUDA 11.8's headers
// do not declare them. They are the PTX instructions PTX ISA 7.8 (CUDA 11.8) has for sm_90.
#pragma once
#include <cuda_runtime.h>
#if CUDART_VERSION < 12000 && defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
static __device__ __forceinline__ void cudaGridDependencySynchronize() {
    asm volatile("griddepcontrol.wait;" ::: "memory");
}
static __device__ __forceinline__ void cudaTriggerProgrammaticLaunchCompletion() {
    asm volatile("griddepcontrol.launch_dependents;" :::);
}
#endif
