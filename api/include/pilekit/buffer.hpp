#pragma once
/// @file buffer.hpp
/// Owning memory on one device, with host <-> device copies.

#include <cstddef>
#include <cstdint>
#include <limits>
#include <new>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "pilekit/device.hpp"
#include "pilekit/error.hpp"
#include "pilekit/view.hpp"

namespace pilekit {

/// Untyped owning allocation on one device (host memory for Device::cpu(), cudaMalloc'ed memory
/// for a CUDA device). Move-only.
class RawBuffer {
 public:
  RawBuffer() = default;
  /// Allocates `bytes` on `device`. Throws kDeviceUnavailable, kOutOfMemory or kResourceLimit,
  /// or kBackendError for another CUDA failure (selecting the device, cudaMalloc).
  RawBuffer(std::size_t bytes, Device device);
  ~RawBuffer();
  RawBuffer(RawBuffer&& other) noexcept;
  RawBuffer& operator=(RawBuffer&& other) noexcept;
  RawBuffer(const RawBuffer&) = delete;
  RawBuffer& operator=(const RawBuffer&) = delete;

  void* data() noexcept { return ptr_; }
  const void* data() const noexcept { return ptr_; }
  std::size_t bytes() const noexcept { return bytes_; }
  Device device() const noexcept { return device_; }

  /// Copies `bytes` from host memory `src` into this buffer at byte offset `offset`.
  void copy_from_host(const void* src, std::size_t bytes, std::size_t offset = 0);
  /// Copies `bytes` from this buffer (byte offset `offset`) into host memory `dst`.
  void copy_to_host(void* dst, std::size_t bytes, std::size_t offset = 0) const;
  /// Sets every byte to zero.
  void zero();

 private:
  void release() noexcept;
  void* ptr_ = nullptr;
  std::size_t bytes_ = 0;
  Device device_ = Device::cpu();
};

/// Typed owning array of `size()` elements of trivially copyable T on one device.
template <typename T>
class DeviceBuffer {
  static_assert(std::is_trivially_copyable<T>::value,
                "DeviceBuffer holds trivially copyable elements (it copies bytes)");

 public:
  DeviceBuffer() = default;
  /// n elements on `device`. Throws kResourceLimit when n * sizeof(T) overflows.
  DeviceBuffer(std::size_t n, Device device) : raw_(checked_bytes(n), device), n_(n) {}
  DeviceBuffer(DeviceBuffer&& o) noexcept : raw_(std::move(o.raw_)), n_(o.n_) { o.n_ = 0; }
  DeviceBuffer& operator=(DeviceBuffer&& o) noexcept {
    if (this != &o) {
      raw_ = std::move(o.raw_);
      n_ = o.n_;
      o.n_ = 0;
    }
    return *this;
  }

  /// A buffer on `device` holding a copy of `host`.
  static DeviceBuffer from_host(const std::vector<T>& host, Device device) {
    DeviceBuffer b(host.size(), device);
    b.copy_from_host(host.data(), host.size());
    return b;
  }

  T* data() noexcept { return static_cast<T*>(raw_.data()); }
  const T* data() const noexcept { return static_cast<const T*>(raw_.data()); }
  std::size_t size() const noexcept { return n_; }
  Device device() const noexcept { return raw_.device(); }

  /// Copies the first n elements (n <= size(), else kInvalidArgument).
  void copy_from_host(const T* src, std::size_t n) {
    check_count(n, "copy_from_host");
    raw_.copy_from_host(src, n * sizeof(T));
  }
  void copy_to_host(T* dst, std::size_t n) const {
    check_count(n, "copy_to_host");
    raw_.copy_to_host(dst, n * sizeof(T));
  }
  /// A host copy (kOutOfMemory when the host has no room for it).
  std::vector<T> to_host() const {
    std::vector<T> out;
    try {
      out.resize(n_);
    } catch (const std::bad_alloc&) {
      throw Error(ErrorCode::kOutOfMemory, "DeviceBuffer::to_host: no host memory for " +
                                               std::to_string(n_) + " elements");
    }
    copy_to_host(out.data(), n_);
    return out;
  }
  void zero() { raw_.zero(); }

  /// Views of the buffer's first elements: all of them (view), rows x cols (image) or n points
  /// `point_stride` elements apart (points). A negative size or a shape that needs more elements
  /// than size() is kShapeMismatch, a point stride below 3 kBadStride.
  ArrayView<T> view() { return array_view(data(), static_cast<std::int64_t>(n_), device()); }
  ImageView<T> image(std::int64_t rows, std::int64_t cols) {
    if (rows < 0 || cols < 0 ||
        (rows > 0 && cols > 0 &&
         static_cast<std::uint64_t>(rows) > n_ / static_cast<std::uint64_t>(cols)))
      throw Error(ErrorCode::kShapeMismatch, "DeviceBuffer::image: rows x cols = " +
                                                 std::to_string(rows) + " x " +
                                                 std::to_string(cols) + " does not fit " +
                                                 std::to_string(n_) + " elements");
    return image_view(data(), rows, cols, device());
  }
  PointsView<T> points(std::int64_t n, std::int64_t point_stride = 3) {
    if (point_stride < 3)
      throw Error(ErrorCode::kBadStride, "DeviceBuffer::points: point_stride = " +
                                             std::to_string(point_stride) + " (must be >= 3)");
    // the last point's 3 values end at (n - 1) * point_stride + 3
    if (n < 0 || (n > 0 && (n_ < 3 || static_cast<std::uint64_t>(n - 1) >
                                          (n_ - 3) / static_cast<std::uint64_t>(point_stride))))
      throw Error(ErrorCode::kShapeMismatch,
                  "DeviceBuffer::points: n = " + std::to_string(n) +
                      " points, point_stride = " + std::to_string(point_stride) + " do not fit " +
                      std::to_string(n_) + " elements");
    return points_view(data(), n, point_stride, device());
  }

 private:
  static std::size_t checked_bytes(std::size_t n) {
    if (n > std::numeric_limits<std::size_t>::max() / sizeof(T))
      throw Error(ErrorCode::kResourceLimit, "DeviceBuffer: " + std::to_string(n) +
                                                 " elements of " + std::to_string(sizeof(T)) +
                                                 " bytes overflow size_t");
    return n * sizeof(T);
  }
  void check_count(std::size_t n, const char* who) const {
    if (n > n_)
      throw Error(ErrorCode::kInvalidArgument, std::string("DeviceBuffer::") + who + ": n = " +
                                                   std::to_string(n) + " exceeds size() = " +
                                                   std::to_string(n_));
  }
  RawBuffer raw_;
  std::size_t n_ = 0;
};

/// Blocks until all work queued on `device` has finished (no-op on the CPU).
void synchronize(Device device);

}  // namespace pilekit
