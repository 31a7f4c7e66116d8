#pragma once
// Plain C++ interface of the CUDA backend's runtime services (compiled in backends/cuda/*.cu).
// Included by api/src only when PILEKIT_HAS_CUDA is defined; no CUDA header leaks from here.

#include <cstddef>

namespace pilekit {
namespace cuda {

/// Devices usable now; any runtime error (no driver, driver too old) counts as 0.
int device_count() noexcept;
/// The oldest compute capability (major * 10 + minor) this build has kernels for: the lowest of
/// CMake's CUDA architectures (CMakeLists.txt). The default list (80 90) embeds SASS and PTX,
/// which newer devices JIT; a list of "-real" architectures only (no PTX) leaves devices newer
/// than its highest entry without kernels, which this gate does not see.
#ifdef PILEKIT_CUDA_MIN_CC
constexpr int kMinComputeCapability = PILEKIT_CUDA_MIN_CC;
#else
constexpr int kMinComputeCapability = 0;
#endif
/// Device `device`'s compute capability (major * 10 + minor), 0 when the runtime cannot say.
int compute_capability(int device) noexcept;
/// Where the memory at `p` is, for the views' device check: the device index of device memory,
/// kAnyDevice for managed memory and mapped (pinned) host memory, kHostMemory for ordinary host
/// memory (and whatever the runtime cannot classify).
constexpr int kAnyDevice = -2, kHostMemory = -1;
int pointer_device(const void* p) noexcept;
void* malloc_device(std::size_t bytes, int device);  // throws Error
void free_device(void* ptr, int device) noexcept;
void copy_host_to_device(void* dst, const void* src, std::size_t bytes, int device);
void copy_device_to_host(void* dst, const void* src, std::size_t bytes, int device);
void memset_device(void* ptr, int value, std::size_t bytes, int device);
void synchronize(int device);
/// Pitched 2-D copies (rows of width_bytes; pitches in bytes).
void copy_2d_device_to_host(void* dst, std::size_t dst_pitch, const void* src,
                            std::size_t src_pitch, std::size_t width_bytes, std::size_t rows,
                            int device);
void copy_2d_host_to_device(void* dst, std::size_t dst_pitch, const void* src,
                            std::size_t src_pitch, std::size_t width_bytes, std::size_t rows,
                            int device);

}  // namespace cuda
}  // namespace pilekit
