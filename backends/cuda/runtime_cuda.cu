// CUDA runtime services behind pilekit::RawBuffer and Device (see cuda_runtime_api.hpp).

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/cuda_runtime_api.hpp"

namespace pilekit {
namespace cuda {

int device_count() noexcept {
  int n = 0;
  if (cudaGetDeviceCount(&n) != cudaSuccess) {
    cudaGetLastError();  // clear the sticky error so later calls are not confused by it
    return 0;
  }
  return n;
}

int compute_capability(int device) noexcept {
  int major = 0, minor = 0;
  if (cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, device) != cudaSuccess ||
      cudaDeviceGetAttribute(&minor, cudaDevAttrComputeCapabilityMinor, device) != cudaSuccess) {
    (void)cudaGetLastError();
    return 0;
  }
  return 10 * major + minor;
}

int pointer_device(const void* p) noexcept {
  cudaPointerAttributes a{};
  if (cudaPointerGetAttributes(&a, p) != cudaSuccess) {
    (void)cudaGetLastError();
    return kHostMemory;
  }
  switch (a.type) {
    case cudaMemoryTypeDevice:
      return a.device;
    case cudaMemoryTypeManaged:
      return kAnyDevice;
    case cudaMemoryTypeHost:  // pinned: the device reads it where it is mapped at the same address
      return a.devicePointer == p ? kAnyDevice : kHostMemory;
    default:
      return kHostMemory;
  }
}

void* malloc_device(std::size_t bytes, int device) {
  DeviceGuard g(device);
  void* p = nullptr;
  const cudaError_t s = cudaMalloc(&p, bytes);
  if (s == cudaErrorMemoryAllocation) {
    cudaGetLastError();
    throw Error(ErrorCode::kOutOfMemory,
                "cudaMalloc of " + std::to_string(bytes) + " bytes failed: out of memory");
  }
  PK_CUDA_CHECK(s);
  return p;
}

void free_device(void* ptr, int device) noexcept {
  // noexcept (destructors call it): every status is checked and a failure is swallowed, and the
  // thread's last-error slot is reset after one, so that a later cudaGetLastError after an
  // unrelated kernel does not report it (a sticky error, a broken context, stays whatever is
  // done). The current device is put back only when it was switched (with unified addressing
  // cudaFree frees the allocation whichever device is current).
  int previous = 0;
  bool failed = cudaGetDevice(&previous) != cudaSuccess;
  bool switched = false;
  if (!failed && previous != device) {
    switched = cudaSetDevice(device) == cudaSuccess;
    failed = !switched;
  }
  failed = cudaFree(ptr) != cudaSuccess || failed;
  if (switched) failed = cudaSetDevice(previous) != cudaSuccess || failed;
  if (failed) (void)cudaGetLastError();
}

void copy_host_to_device(void* dst, const void* src, std::size_t bytes, int device) {
  DeviceGuard g(device);
  PK_CUDA_CHECK(cudaMemcpy(dst, src, bytes, cudaMemcpyHostToDevice));
}

void copy_device_to_host(void* dst, const void* src, std::size_t bytes, int device) {
  DeviceGuard g(device);
  PK_CUDA_CHECK(cudaMemcpy(dst, src, bytes, cudaMemcpyDeviceToHost));
}

void memset_device(void* ptr, int value, std::size_t bytes, int device) {
  DeviceGuard g(device);
  PK_CUDA_CHECK(cudaMemset(ptr, value, bytes));
}

void synchronize(int device) {
  DeviceGuard g(device);
  PK_CUDA_CHECK(cudaDeviceSynchronize());
}

namespace {
// cudaMemcpy2D refuses pitches beyond the device's memPitch (about 2^31 bytes); the views allow
// row strides up to 2^31 - 1 elements, so larger pitches go row by row (found by a review).
constexpr std::size_t kMaxCopyPitch = (std::size_t{1} << 31) - 1;

void copy_2d(void* dst, std::size_t dst_pitch, const void* src, std::size_t src_pitch,
             std::size_t width_bytes, std::size_t rows, cudaMemcpyKind kind) {
  if (dst_pitch <= kMaxCopyPitch && src_pitch <= kMaxCopyPitch) {
    PK_CUDA_CHECK(cudaMemcpy2D(dst, dst_pitch, src, src_pitch, width_bytes, rows, kind));
    return;
  }
  for (std::size_t r = 0; r < rows; ++r)
    PK_CUDA_CHECK(cudaMemcpy(static_cast<char*>(dst) + r * dst_pitch,
                             static_cast<const char*>(src) + r * src_pitch, width_bytes, kind));
}
}  // namespace

void copy_2d_device_to_host(void* dst, std::size_t dst_pitch, const void* src,
                            std::size_t src_pitch, std::size_t width_bytes, std::size_t rows,
                            int device) {
  DeviceGuard g(device);
  copy_2d(dst, dst_pitch, src, src_pitch, width_bytes, rows, cudaMemcpyDeviceToHost);
}

void copy_2d_host_to_device(void* dst, std::size_t dst_pitch, const void* src,
                            std::size_t src_pitch, std::size_t width_bytes, std::size_t rows,
                            int device) {
  DeviceGuard g(device);
  copy_2d(dst, dst_pitch, src, src_pitch, width_bytes, rows, cudaMemcpyHostToDevice);
}

}  // namespace cuda
}  // namespace pilekit
