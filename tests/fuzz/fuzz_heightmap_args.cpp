// Fuzz target: argument validation and kernels of heightmap_from_points / heightmap_from_depth
// with fuzzed shapes, strides, specs, intrinsics and poses. Buffers are sized for whatever view
// the bytes describe, so a view that passes validation is always backed by memory; anything
// other than success or a pilekit::Error is a finding.

#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "pilekit/pilekit.hpp"

namespace {

struct Reader {
  const std::uint8_t* d;
  std::size_t n, i = 0;
  template <typename T>
  T get() {
    T v{};
    if (i + sizeof(T) <= n) std::memcpy(&v, d + i, sizeof(T));
    i += sizeof(T);
    return v;
  }
  // Small integers (possibly 0 or negative) for shapes and strides.
  std::int64_t small(int lo, int hi) {
    return lo + static_cast<std::int64_t>(get<std::uint8_t>() % (hi - lo + 1));
  }
  double real() {
    const std::uint8_t k = get<std::uint8_t>();
    if (k < 200) return (k - 100) * 0.01;  // mostly sane values
    return get<double>();                  // sometimes anything, NaN and inf included
  }
};

std::int64_t extent(std::int64_t rows, std::int64_t cols, std::int64_t s0, std::int64_t s1) {
  if (rows <= 0 || cols <= 0 || s0 < 0 || s1 < 0) return 1;
  return 1 + (rows - 1) * s0 + (cols - 1) * s1;
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  Reader r{data, size};
  pilekit::HeightmapSpec spec;
  spec.rows = static_cast<int>(r.small(-1, 40));
  spec.cols = static_cast<int>(r.small(-1, 40));
  spec.cell_size = r.real() * 0.1;
  spec.center_x = r.real();
  spec.center_y = r.real();
  spec.z_min = r.real();
  spec.z_max = r.real();
  spec.value_mode = (r.get<std::uint8_t>() & 1) ? pilekit::ValueMode::kAbsoluteZ
                                                : pilekit::ValueMode::kRelativeToZMin;
  spec.fill_holes = r.get<std::uint8_t>() & 1;
  const std::int64_t hs0 = r.small(-1, 50), hs1 = r.small(-1, 3);
  std::vector<float> height(static_cast<std::size_t>(extent(spec.rows, spec.cols, hs0, hs1)),
                            -7.0f);
  pilekit::HeightmapOutput out{
      pilekit::ImageView<float>(height.data(), {spec.rows, spec.cols}, {hs0, hs1}), {}, {}};
  try {
    if (r.get<std::uint8_t>() & 1) {
      const std::int64_t n = r.small(-1, 60), ps = r.small(-1, 6), cs = r.small(-1, 2);
      std::vector<float> pts(static_cast<std::size_t>(extent(n, 3, ps, cs)));
      for (float& v : pts) v = static_cast<float>(r.real());
      pilekit::heightmap_from_points(pilekit::PointsView<const float>(pts.data(), {n, 3}, {ps, cs}),
                                     {}, spec, out);
    } else {
      const std::int64_t rows = r.small(-1, 24), cols = r.small(-1, 24), s0 = r.small(-1, 30),
                         s1 = r.small(-1, 2);
      std::vector<std::uint16_t> depth(static_cast<std::size_t>(extent(rows, cols, s0, s1)));
      for (auto& v : depth) v = r.get<std::uint16_t>();
      pilekit::DepthFrame f{pilekit::DepthImage(pilekit::ImageView<const std::uint16_t>(
                                depth.data(), {rows, cols}, {s0, s1})),
                            {},
                            {r.real() * 500, r.real() * 500, r.real() * 100, r.real() * 100},
                            pilekit::Transform::Identity()};
      Eigen::Matrix4d M = Eigen::Matrix4d::Identity();
      for (int k = 0; k < 12; ++k)
        if (r.get<std::uint8_t>() < 40) M(k / 4, k % 4) = r.real();
      f.T_W_C = pilekit::transform_from_matrix(M);
      pilekit::heightmap_from_depth({f}, spec, out);
    }
  } catch (const pilekit::Error&) {
  }
  return 0;
}
