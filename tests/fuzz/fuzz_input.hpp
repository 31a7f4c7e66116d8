#pragma once
// Shared by the argument fuzzers: reads typed values from the fuzz input (zeros once it runs
// out), mostly sane numbers with NaN / inf / huge ones mixed in, and sizes the buffers behind
// fuzzed views so that a view the library accepts is always backed by memory.

#include <Eigen/Geometry>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace fuzz {

struct Input {
  const std::uint8_t* d;
  std::size_t n, i = 0;
  template <typename T>
  T get() {
    T v{};
    if (i + sizeof(T) <= n) std::memcpy(&v, d + i, sizeof(T));
    i += sizeof(T);
    return v;
  }
  bool bit() { return get<std::uint8_t>() & 1; }
  /// lo .. hi inclusive (possibly 0 or negative) for shapes, strides and counts.
  int small(int lo, int hi) {
    const std::uint8_t k = get<std::uint8_t>();
    return hi < lo ? lo : lo + static_cast<int>(k % (hi - lo + 1));
  }
  /// Mostly (k - 100) * scale; sometimes 0, NaN, +-inf, huge or any double.
  double real(double scale = 0.01) {
    const std::uint8_t k = get<std::uint8_t>();
    if (k < 200) return (k - 100) * scale;
    switch (k) {
      case 200:
        return std::numeric_limits<double>::quiet_NaN();
      case 201:
        return std::numeric_limits<double>::infinity();
      case 202:
        return -std::numeric_limits<double>::infinity();
      case 203:
        return 1e300;
      case 204:
        return -1e300;
      case 205:
        return 1e-300;
      case 206:
        return 3.5e38;  // beyond float
      default:
        return get<double>();
    }
  }
  /// A pose: identity, or rotation about a fuzzed axis + translation, or raw matrix entries
  /// (not rigid, non-finite).
  Eigen::Isometry3d pose(double scale = 0.01) {
    Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
    const int k = small(0, 3);
    if (k == 0) return T;
    if (k <= 2) {
      Eigen::Vector3d a(real(), real(), real());
      if (a.norm() > 0 && std::isfinite(a.norm()))
        T.linear() = Eigen::AngleAxisd(real(0.05), a.normalized()).toRotationMatrix();
      T.translation() = Eigen::Vector3d(real(scale), real(scale), real(scale));
      return T;
    }
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 4; ++c) T.matrix()(r, c) = real();
    return T;
  }
};

/// Elements needed behind a 2-D view of rows x cols with strides (s0, s1); 1 when the view is
/// empty or has a negative stride (which the library must refuse).
inline std::size_t extent(std::int64_t rows, std::int64_t cols, std::int64_t s0, std::int64_t s1) {
  if (rows <= 0 || cols <= 0 || s0 < 0 || s1 < 0) return 1;
  return static_cast<std::size_t>(1 + (rows - 1) * s0 + (cols - 1) * s1);
}

inline std::size_t extent3(std::int64_t a, std::int64_t b, std::int64_t c, std::int64_t s0,
                           std::int64_t s1, std::int64_t s2) {
  if (a <= 0 || b <= 0 || c <= 0 || s0 < 0 || s1 < 0 || s2 < 0) return 1;
  return static_cast<std::size_t>(1 + (a - 1) * s0 + (b - 1) * s1 + (c - 1) * s2);
}

/// Strides for a rows x cols view: usually contiguous, sometimes padded, 0, -1 or transposed.
inline void strides(Input& in, std::int64_t rows, std::int64_t cols, std::int64_t& s0,
                    std::int64_t& s1) {
  switch (in.small(0, 5)) {
    case 0:
    case 1:
    case 2:
      s0 = cols, s1 = 1;
      break;  // contiguous
    case 3:
      s0 = cols + in.small(0, 3), s1 = 1;
      break;  // padded rows
    case 4:
      s0 = 1, s1 = rows;
      break;  // column-major
    default:
      s0 = in.small(-1, 3), s1 = in.small(-1, 3);  // 0 / -1 / overlapping
  }
}

}  // namespace fuzz
