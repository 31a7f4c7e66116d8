#pragma once
// Every CUDA runtime call in the library goes through PK_CUDA_CHECK: a failure becomes a
// pilekit::Error (kBackendError) naming the call; nothing exits or aborts.

#include <cuda_runtime.h>

#include <string>

#include "pilekit/error.hpp"

#define PK_CUDA_CHECK(expr)                                                        \
  do {                                                                             \
    const cudaError_t pk_cuda_status_ = (expr);                                    \
    if (pk_cuda_status_ != cudaSuccess)                                            \
      throw ::pilekit::Error(                                                      \
          ::pilekit::ErrorCode::kBackendError,                                     \
          std::string(#expr) + " failed: " + cudaGetErrorString(pk_cuda_status_)); \
  } while (0)

namespace pilekit {
namespace cuda {

/// Makes `device` current for the scope and restores the previous device after.
class DeviceGuard {
 public:
  explicit DeviceGuard(int device) {
    PK_CUDA_CHECK(cudaGetDevice(&previous_));
    if (previous_ != device) PK_CUDA_CHECK(cudaSetDevice(device));
  }
  ~DeviceGuard() { cudaSetDevice(previous_); }
  DeviceGuard(const DeviceGuard&) = delete;
  DeviceGuard& operator=(const DeviceGuard&) = delete;

 private:
  int previous_ = 0;
};

}  // namespace cuda
}  // namespace pilekit
