#pragma once
/// @file view.hpp
/// Non-owning views of arrays in host or device memory: data pointer, shape, strides (in
/// elements, not bytes) and the device the memory lives on. A view never allocates or frees.

#include <array>
#include <cstddef>
#include <cstdint>
#include <type_traits>

#include "pilekit/device.hpp"

namespace pilekit {

namespace detail {
/// a * b, or INT64_MAX when the product overflows (the view checks then refuse the size as
/// kResourceLimit instead of seeing a wrapped value; found by a review).
inline std::int64_t saturating_mul(std::int64_t a, std::int64_t b) {
  std::int64_t r;
  return __builtin_mul_overflow(a, b, &r) ? INT64_MAX : r;
}
}  // namespace detail

/// N-dimensional strided view. `strides[k]` is the distance, in elements of T, between
/// neighbours along dimension k. Index order is row-major by convention (last index fastest).
template <typename T, int N>
struct TensorView {
  static_assert(N >= 1 && N <= 4, "TensorView supports 1 to 4 dimensions");
  using value_type = T;
  static constexpr int kRank = N;

  T* data = nullptr;
  std::array<std::int64_t, N> shape{};
  std::array<std::int64_t, N> strides{};
  Device device = Device::cpu();

  TensorView() = default;
  TensorView(T* d, std::array<std::int64_t, N> sh, std::array<std::int64_t, N> st,
             Device dev = Device::cpu())
      : data(d), shape(sh), strides(st), device(dev) {}

  /// A const view of the same memory.
  template <typename U = T,
            typename = std::enable_if_t<!std::is_const<U>::value && std::is_same<U, T>::value>>
  operator TensorView<const U, N>() const {
    return TensorView<const U, N>(data, shape, strides, device);
  }

  /// Number of elements (product of the shape).
  std::int64_t size() const {
    std::int64_t n = 1;
    for (int k = 0; k < N; ++k) n = detail::saturating_mul(n, shape[k]);
    return n;
  }
  /// True when the view holds no data pointer (an optional argument left out).
  bool empty() const { return data == nullptr; }
  /// True when the last index is contiguous and each row follows the previous without gaps.
  bool is_contiguous() const {
    std::int64_t expect = 1;
    for (int k = N - 1; k >= 0; --k) {
      if (shape[k] != 1 && strides[k] != expect) return false;
      expect *= shape[k];
    }
    return true;
  }
};

/// Dense row-major strides for a shape.
template <int N>
std::array<std::int64_t, N> contiguous_strides(const std::array<std::int64_t, N>& shape) {
  std::array<std::int64_t, N> st{};
  std::int64_t s = 1;
  for (int k = N - 1; k >= 0; --k) {
    st[k] = s;
    s = detail::saturating_mul(s, shape[k]);
  }
  return st;
}

/// 1-D array view.
template <typename T>
using ArrayView = TensorView<T, 1>;

/// Image view, shape (rows, cols) = (height, width); element (v, u) at data[v*strides[0] +
/// u*strides[1]].
template <typename T>
using ImageView = TensorView<T, 2>;

/// Point array view, shape (n, 3): point i is (data[i*strides[0]], data[i*strides[0] +
/// strides[1]], data[i*strides[0] + 2*strides[1]]). Use strides[0] = 4 for xyz padded to 4.
template <typename T>
using PointsView = TensorView<T, 2>;

/// Voxel grid view, shape (nx, ny, nz).
template <typename T>
using GridView = TensorView<T, 3>;

/// A contiguous 1-D view.
template <typename T>
ArrayView<T> array_view(T* data, std::int64_t n, Device device = Device::cpu()) {
  return ArrayView<T>(data, {n}, {1}, device);
}

/// A contiguous image view of `rows` x `cols` (row_stride -1, the default), or with a row stride
/// of `row_stride` elements (any other value, checked like every stride: a negative one was
/// silently made dense before; found by a review).
template <typename T>
ImageView<T> image_view(T* data, std::int64_t rows, std::int64_t cols,
                        Device device = Device::cpu(), std::int64_t row_stride = -1) {
  return ImageView<T>(data, {rows, cols}, {row_stride == -1 ? cols : row_stride, 1}, device);
}

/// A view of `n` points stored as consecutive xyz triples (point_stride = 3) or padded rows.
template <typename T>
PointsView<T> points_view(T* data, std::int64_t n, std::int64_t point_stride = 3,
                          Device device = Device::cpu()) {
  return PointsView<T>(data, {n, 3}, {point_stride, 1}, device);
}

/// A contiguous grid view of nx x ny x nz (z fastest).
template <typename T>
GridView<T> grid_view(T* data, std::int64_t nx, std::int64_t ny, std::int64_t nz,
                      Device device = Device::cpu()) {
  return GridView<T>(data, {nx, ny, nz}, {detail::saturating_mul(ny, nz), nz, 1}, device);
}

}  // namespace pilekit
