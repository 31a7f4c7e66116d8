#pragma once
// The CUDA backend's loop: a grid-stride kernel over [0, n) calling a device lambda.

#include <cuda_runtime.h>

#include <algorithm>
#include <cstdint>
#include <memory>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/cuda_run.hpp"
#include "kernels/pk_hd.hpp"
#include "pilekit/device.hpp"

namespace pilekit {
namespace cuda {

template <typename F>
__global__ void grid_stride_kernel(std::int64_t n, F f) {
  for (std::int64_t i = blockIdx.x * static_cast<std::int64_t>(blockDim.x) + threadIdx.x; i < n;
       i += static_cast<std::int64_t>(blockDim.x) * gridDim.x)
    f(i);
}

/// Runs f(i) for i in [0, n) on the current device and stream 0; launch errors are thrown.
template <typename F>
void parallel_for(std::int64_t n, F f, cudaStream_t stream = 0) {
  if (n <= 0) return;
  constexpr int kThreads = 256;
  const std::int64_t blocks = std::min<std::int64_t>((n + kThreads - 1) / kThreads, 65535 * 8);
  grid_stride_kernel<<<static_cast<unsigned>(blocks), kThreads, 0, stream>>>(n, f);
  PK_CUDA_CHECK(cudaGetLastError());
}

/// Runs f(i) for i in [0, n): as a kernel, or (emulated) on the host in ascending or descending
/// order.
template <typename F>
void run_phases(const CudaRun& r, std::int64_t n, const F& f) {
  if (!r.emulate) return parallel_for(n, f);
  for (std::int64_t i = 0; i < n; ++i) f(r.reverse ? n - 1 - i : i);
}

/// Where a call's buffers live: device `d`, or host memory when emulated.
inline Device buffer_device(const CudaRun& r, Device d) { return r.emulate ? Device::cpu() : d; }

/// atomicMax in a kernel; a plain maximum when emulated (one element at a time).
PK_HD void atomic_max_u32(unsigned int* p, unsigned int v) {
#ifdef __CUDA_ARCH__
  atomicMax(p, v);
#else
  if (v > *p) *p = v;
#endif
}

/// Waits for the device's work (nothing to wait for when emulated).
inline void sync_phases(const CudaRun& r) {
  if (!r.emulate) sync_library_stream();
}

/// `device` current for the scope of a call (nothing when emulated).
struct PhaseDevice {
  std::unique_ptr<DeviceGuard> guard;
  PhaseDevice(const CudaRun& r, int device) {
    if (!r.emulate) guard = std::make_unique<DeviceGuard>(device);
  }
};

}  // namespace cuda
}  // namespace pilekit
