#include "reference/heightmap_reference.hpp"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <numeric>

namespace pilekit {
namespace reference {

namespace {

struct Sample {
  std::int64_t cell;
  float value;
  std::uint8_t mask;
};

float depth_metres(const DepthImage& d, std::int64_t v, std::int64_t u) {
  if (!d.u16.empty()) {
    const std::uint16_t raw = d.u16.data[v * d.u16.strides[0] + u * d.u16.strides[1]];
    if (raw == 0 || raw == 65535) return -1.0f;
    return static_cast<float>(raw) * static_cast<float>(d.depth_scale);
  }
  const float z = d.f32.data[v * d.f32.strides[0] + u * d.f32.strides[1]];
  return (std::isfinite(z) && z > 0.0f) ? z : -1.0f;
}

// The cell and value of a world point, or false.
bool locate(const HeightmapSpec& s, float x, float y, float z, std::int64_t* cell, float* value) {
  const float x_min = static_cast<float>(s.center_x - 0.5 * s.cols * s.cell_size);
  const float y_min = static_cast<float>(s.center_y - 0.5 * s.rows * s.cell_size);
  const float inv = static_cast<float>(1.0 / s.cell_size);
  const float zlo = static_cast<float>(s.z_min), zhi = static_cast<float>(s.z_max);
  if (!(z >= zlo && z < zhi)) return false;
  const float fc = std::floor((x - x_min) * inv), fr = std::floor((y - y_min) * inv);
  if (!(fc >= 0 && fc < s.cols && fr >= 0 && fr < s.rows)) return false;
  *cell = static_cast<std::int64_t>(fr) * s.cols + static_cast<std::int64_t>(fc);
  *value = s.value_mode == ValueMode::kRelativeToZMin ? z - zlo : z;
  return true;
}

Heightmap scatter(std::vector<Sample>& samples, const HeightmapSpec& spec) {
  // Ascending by value, masked after unmasked on ties, so the last write per cell is the maximum.
  std::stable_sort(samples.begin(), samples.end(), [](const Sample& a, const Sample& b) {
    return a.value < b.value || (a.value == b.value && a.mask < b.mask);
  });
  Heightmap h;
  h.spec = spec;
  const std::size_t n = static_cast<std::size_t>(spec.rows) * spec.cols;
  h.height.assign(n, 0.0f);
  h.mask.assign(n, 0);
  h.observed.assign(n, 0);
  for (const Sample& s : samples) {
    h.height[s.cell] = s.value == 0.0f ? 0.0f : s.value;  // (-0 stored as +0, as the library)
    h.mask[s.cell] = s.mask;
    h.observed[s.cell] = 1;
  }
  return h;
}

}  // namespace

std::vector<float> backproject(const DepthFrame& f) {
  std::vector<float> out;
  const float fx = static_cast<float>(f.intrinsics.fx), fy = static_cast<float>(f.intrinsics.fy);
  const float cx = static_cast<float>(f.intrinsics.cx), cy = static_cast<float>(f.intrinsics.cy);
  const Eigen::Matrix4d& M = f.T_W_C.matrix();
  float R[3][3], t[3];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) R[i][j] = static_cast<float>(M(i, j));
    t[i] = static_cast<float>(M(i, 3));
  }
  for (std::int64_t v = 0; v < f.depth.rows(); ++v) {
    for (std::int64_t u = 0; u < f.depth.cols(); ++u) {
      const float z = depth_metres(f.depth, v, u);
      if (z <= 0) continue;
      const float rx = (static_cast<float>(u) - cx) / fx, ry = (static_cast<float>(v) - cy) / fy;
      for (int i = 0; i < 3; ++i) {
        const float dir = rx * R[i][0] + (ry * R[i][1] + R[i][2]);  // documented evaluation order
        out.push_back(dir * z + t[i]);
      }
    }
  }
  return out;
}

Heightmap heightmap_sort_scatter(const std::vector<DepthFrame>& frames, const HeightmapSpec& spec) {
  std::vector<Sample> samples;
  for (const DepthFrame& f : frames) {
    const std::vector<float> pts = backproject(f);
    std::size_t k = 0;
    for (std::int64_t v = 0; v < f.depth.rows(); ++v) {
      for (std::int64_t u = 0; u < f.depth.cols(); ++u) {
        if (depth_metres(f.depth, v, u) <= 0) continue;
        const float* p = &pts[3 * k++];
        Sample s;
        if (!locate(spec, p[0], p[1], p[2], &s.cell, &s.value)) continue;
        s.mask =
            (!f.mask.empty() && f.mask.data[v * f.mask.strides[0] + u * f.mask.strides[1]]) ? 1 : 0;
        samples.push_back(s);
      }
    }
  }
  return scatter(samples, spec);
}

Heightmap heightmap_points_sort_scatter(const std::vector<float>& xyz,
                                        const std::vector<std::uint8_t>& mask,
                                        const HeightmapSpec& spec) {
  std::vector<Sample> samples;
  for (std::size_t i = 0; i * 3 < xyz.size(); ++i) {
    Sample s;
    if (!locate(spec, xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2], &s.cell, &s.value)) continue;
    s.mask = (!mask.empty() && mask[i]) ? 1 : 0;
    samples.push_back(s);
  }
  return scatter(samples, spec);
}

void fill_holes_gauss_seidel(std::vector<float>& height, const std::vector<std::uint8_t>& observed,
                             int rows, int cols, double tol) {
  // Enclosed = empty and not 4-connected to an empty border cell.
  std::vector<int> outside(static_cast<std::size_t>(rows) * cols, 0);
  bool changed = true;
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c)
      if (!observed[r * cols + c] && (r == 0 || c == 0 || r == rows - 1 || c == cols - 1))
        outside[r * cols + c] = 1;
  while (changed) {  // simple fixed-point flood (small grids only)
    changed = false;
    for (int r = 1; r < rows - 1; ++r)
      for (int c = 1; c < cols - 1; ++c) {
        const int i = r * cols + c;
        if (observed[i] || outside[i]) continue;
        if (outside[i - 1] || outside[i + 1] || outside[i - cols] || outside[i + cols])
          outside[i] = 1, changed = true;
      }
  }
  std::vector<double> h(height.begin(), height.end());
  for (int it = 0; it < 200000; ++it) {
    double delta = 0;
    for (int r = 1; r < rows - 1; ++r)
      for (int c = 1; c < cols - 1; ++c) {
        const int i = r * cols + c;
        if (observed[i] || outside[i]) continue;
        const double nv = 0.25 * (h[i - 1] + h[i + 1] + h[i - cols] + h[i + cols]);
        delta = std::max(delta, std::fabs(nv - h[i]));
        h[i] = nv;
      }
    if (delta < tol) break;
  }
  for (std::size_t i = 0; i < h.size(); ++i)
    if (!observed[i] && !outside[i]) height[i] = static_cast<float>(h[i]);
}

HeightmapDifference difference(const std::vector<float>& before, const std::vector<float>& after,
                               const std::vector<std::uint8_t>& exclude, double cell,
                               double threshold) {
  HeightmapDifference d;
  double vol = 0;
  for (std::size_t i = 0; i < before.size(); ++i) {
    if (!exclude.empty() && exclude[i]) continue;
    ++d.compared_cells;
    const double dh = std::fabs(static_cast<double>(after[i]) - before[i]);
    if (dh > threshold) {
      ++d.changed_cells;
      vol += dh;
    }
  }
  d.volume_litres = vol * cell * cell * 1000.0;
  d.changed_fraction_percent = d.compared_cells ? 100.0 * d.changed_cells / d.compared_cells : 0;
  return d;
}

}  // namespace reference
}  // namespace pilekit
