#include "pilekit/buffer.hpp"

#include <cstdlib>
#include <cstring>
#include <new>

#include "api/src/validate.hpp"
#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/cuda_runtime_api.hpp"
#endif

namespace pilekit {

namespace {
constexpr std::size_t kMaxBufferBytes = std::size_t{1}
                                        << 40;  // 1 TiB: refuse absurd sizes up front

void check_range(std::size_t offset, std::size_t bytes, std::size_t size, const char* what) {
  if (offset > size || bytes > size - offset)
    detail::fail(ErrorCode::kInvalidArgument,
                 std::string(what) + ": " + detail::str(bytes) + " bytes at offset " +
                     detail::str(offset) + " exceed the buffer's " + detail::str(size) + " bytes");
}
}  // namespace

RawBuffer::RawBuffer(std::size_t bytes, Device device) : device_(device) {
  if (!device.is_available())
    detail::fail(ErrorCode::kDeviceUnavailable,
                 "RawBuffer: device " + device.str() + " is not available");
  if (bytes > kMaxBufferBytes)
    detail::fail(ErrorCode::kResourceLimit,
                 "RawBuffer: bytes = " + detail::str(bytes) + " exceeds the 1 TiB limit");
  if (bytes == 0) return;
  if (device.is_cpu()) {
    ptr_ = std::malloc(bytes);
    if (!ptr_)
      detail::fail(ErrorCode::kOutOfMemory,
                   "RawBuffer: cannot allocate " + detail::str(bytes) + " host bytes");
  } else {
#ifdef PILEKIT_HAS_CUDA
    ptr_ = cuda::malloc_device(bytes, device.index());
#endif
  }
  bytes_ = bytes;
}

RawBuffer::~RawBuffer() { release(); }

void RawBuffer::release() noexcept {
  if (!ptr_) return;
  if (device_.is_cpu()) {
    std::free(ptr_);
  } else {
#ifdef PILEKIT_HAS_CUDA
    cuda::free_device(ptr_, device_.index());
#endif
  }
  ptr_ = nullptr;
  bytes_ = 0;
}

RawBuffer::RawBuffer(RawBuffer&& o) noexcept : ptr_(o.ptr_), bytes_(o.bytes_), device_(o.device_) {
  o.ptr_ = nullptr;
  o.bytes_ = 0;
}

RawBuffer& RawBuffer::operator=(RawBuffer&& o) noexcept {
  if (this != &o) {
    release();
    ptr_ = o.ptr_;
    bytes_ = o.bytes_;
    device_ = o.device_;
    o.ptr_ = nullptr;
    o.bytes_ = 0;
  }
  return *this;
}

void RawBuffer::copy_from_host(const void* src, std::size_t bytes, std::size_t offset) {
  check_range(offset, bytes, bytes_, "RawBuffer::copy_from_host");
  if (bytes == 0) return;
  if (!src) detail::fail(ErrorCode::kNullPointer, "RawBuffer::copy_from_host: src is null");
  char* dst = static_cast<char*>(ptr_) + offset;
  if (device_.is_cpu()) {
    std::memcpy(dst, src, bytes);
  } else {
#ifdef PILEKIT_HAS_CUDA
    cuda::copy_host_to_device(dst, src, bytes, device_.index());
#endif
  }
}

void RawBuffer::copy_to_host(void* dst, std::size_t bytes, std::size_t offset) const {
  check_range(offset, bytes, bytes_, "RawBuffer::copy_to_host");
  if (bytes == 0) return;
  if (!dst) detail::fail(ErrorCode::kNullPointer, "RawBuffer::copy_to_host: dst is null");
  const char* src = static_cast<const char*>(ptr_) + offset;
  if (device_.is_cpu()) {
    std::memcpy(dst, src, bytes);
  } else {
#ifdef PILEKIT_HAS_CUDA
    cuda::copy_device_to_host(dst, src, bytes, device_.index());
#endif
  }
}

void RawBuffer::zero() {
  if (bytes_ == 0) return;
  if (device_.is_cpu()) {
    std::memset(ptr_, 0, bytes_);
  } else {
#ifdef PILEKIT_HAS_CUDA
    cuda::memset_device(ptr_, 0, bytes_, device_.index());
#endif
  }
}

void synchronize(Device device) {
  if (device.is_cpu()) return;
  if (!device.is_available())
    detail::fail(ErrorCode::kDeviceUnavailable,
                 "synchronize: device " + device.str() + " is not available");
#ifdef PILEKIT_HAS_CUDA
  cuda::synchronize(device.index());
#endif
}

}  // namespace pilekit
