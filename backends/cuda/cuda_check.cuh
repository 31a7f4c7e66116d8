#pragma once
// Every CUDA runtime call in the library goes through PK_CUDA_CHECK: a failure becomes a
// pilekit::Error (kBackendError) naming the call; nothing exits or aborts.

#include <cuda_runtime.h>

#include <cstddef>
#include <string>

#include "pilekit/error.hpp"

#define PK_CUDA_CHECK(expr) ::pilekit::cuda::check_status((expr), #expr)

namespace pilekit {
namespace cuda {
/// Throws for a failed CUDA call: kOutOfMemory for allocation failures, kBackendError otherwise.
/// The runtime's last-error state is cleared first, so a failure never resurfaces in a later,
/// unrelated call's launch check.
inline void check_status(cudaError_t status, const char* what) {
  if (status == cudaSuccess) return;
  (void)cudaGetLastError();
  throw ::pilekit::Error(status == cudaErrorMemoryAllocation ? ::pilekit::ErrorCode::kOutOfMemory
                                                             : ::pilekit::ErrorCode::kBackendError,
                         std::string(what) + " failed: " + cudaGetErrorString(status));
}
}  // namespace cuda
}  // namespace pilekit

namespace pilekit {
namespace cuda {

/// For calls whose failure cannot be reported (destructors, clean-up before a rethrow): the
/// status is dropped and the thread's last-error slot cleared, so that a later launch check does
/// not report it as its own (found by a review).
inline void release_status(cudaError_t status) noexcept {
  if (status != cudaSuccess) (void)cudaGetLastError();
}

/// Waits for the library's own work on the current device: every kernel, copy and cuBLAS call of
/// the library goes to stream 0 (parallel_for's default), so waiting for that stream is enough.
/// Stream 0 is the legacy default stream in these translation units (nothing compiles them with
/// --default-stream per-thread; were it set, 0 would name the per-thread stream for both). Unlike
/// cudaDeviceSynchronize it does not wait for the caller's work on non-blocking streams; the
/// legacy stream is shared by every host thread, so other threads' library calls on the device
/// are still waited for. The public pilekit::synchronize(Device) waits for the whole device.
inline void sync_library_stream() {
  check_status(cudaStreamSynchronize(0), "cudaStreamSynchronize");
}

/// Makes `device` current for the scope and restores the previous device after.
class DeviceGuard {
 public:
  explicit DeviceGuard(int device) {
    PK_CUDA_CHECK(cudaGetDevice(&previous_));
    if (previous_ != device) PK_CUDA_CHECK(cudaSetDevice(device));
  }
  ~DeviceGuard() { release_status(cudaSetDevice(previous_)); }
  DeviceGuard(const DeviceGuard&) = delete;
  DeviceGuard& operator=(const DeviceGuard&) = delete;

 private:
  int previous_ = 0;
};

/// A device array of n floats (plus 4 bytes of slack), freed at scope exit.
struct DeviceFloats {
  float* ptr = nullptr;
  explicit DeviceFloats(std::size_t n) { PK_CUDA_CHECK(cudaMalloc(&ptr, n * sizeof(float) + 4)); }
  ~DeviceFloats() { release_status(cudaFree(ptr)); }
  DeviceFloats(const DeviceFloats&) = delete;
  DeviceFloats& operator=(const DeviceFloats&) = delete;
  void upload(const float* src, std::size_t n) {
    PK_CUDA_CHECK(cudaMemcpy(ptr, src, n * sizeof(float), cudaMemcpyHostToDevice));
  }
};

}  // namespace cuda
}  // namespace pilekit
