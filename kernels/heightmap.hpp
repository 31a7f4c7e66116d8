#pragma once
// Per-element heightmap math (KERNEL_SPEC section 4), shared by the CPU backend (with V = float
// and V = a Highway vector of floats), the CUDA backend (V = float) and nothing else.
// The arithmetic templates use only +, -, *, / so that one definition serves every lane type;
// each operation is rounded separately (the build turns FMA contraction off) so all backends
// give bit-identical results.

#include <cstdint>
#include <cstring>

#include "kernels/pk_hd.hpp"

namespace pilekit {
namespace kernels {

/// Camera and grid constants for one view, in float32 (converted once from the double API).
struct HeightmapParams {
  // Camera.
  float fx, fy, cx, cy;
  float depth_scale;  // metres per uint16 unit
  // T_W_C row-major: r[3*i + j] = R(i, j); t = translation.
  float r[9];
  float t[3];
  // Grid.
  float x_min, y_min, inv_cell, z_min, z_max;
  float value_offset;  // subtracted from z: z_min (relative mode) or 0 (absolute mode)
  std::int32_t rows, cols;
};

/// Normalised image-plane coordinate of pixel column u (or row v with cy, fy).
PK_HD float ray_coord(float pixel, float c, float f) { return (pixel - c) / f; }

#include "kernels/heightmap_lanes.inc"

/// uint16 depth -> metres, or a value <= 0 for invalid (0 and 65535).
PK_HD float depth_u16_to_m(std::uint16_t d, float scale) {
  return (d == 0 || d == 0xFFFFu) ? 0.0f : static_cast<float>(d) * scale;
}
/// True for a usable float depth: finite and > 0.
PK_HD bool depth_valid(float z) { return z > 0.0f && z < 3.402823466e+38f; }

/// Order-preserving map of float bits to uint32 (a < b <=> key(a) < key(b) for non-NaN floats).
/// -0 is mapped as +0 (in any rounding mode: v + 0 stays -0 when rounding down), so equal
/// heights compare equal and a masked point at -0 still wins over an unmasked one at +0 (found by
/// a review).
PK_HD std::uint32_t ordered_bits(float v) {
  v = v == 0.0f ? 0.0f : v;
  std::uint32_t b;
  std::memcpy(&b, &v, sizeof b);
  return (b & 0x80000000u) ? ~b : (b | 0x80000000u);
}
PK_HD float from_ordered_bits(std::uint32_t o) {
  std::uint32_t b = (o & 0x80000000u) ? (o & 0x7FFFFFFFu) : ~o;
  float v;
  std::memcpy(&v, &b, sizeof v);
  return v;
}

/// A cell accumulates two maxima of ordered heights (0 = nothing yet, below every real height):
/// over all its points, and over its masked points. The cell's mask bit is set when the highest
/// point is masked, i.e. when the two maxima are equal: the lexicographic max of (height, mask)
/// that the original "sort by height, scatter" gives, with masked points winning ties.
PK_HD std::uint32_t fold_max(std::uint32_t acc, std::uint32_t ordered_height) {
  return acc > ordered_height ? acc : ordered_height;
}

/// Cell index of world point (x, y, z), or -1 when outside the grid or the z range; on success
/// *value gets the cell value (z - value_offset).
PK_HD std::int32_t cell_of_point(const HeightmapParams& p, float x, float y, float z,
                                 float* value) {
  if (!(z >= p.z_min && z < p.z_max)) return -1;
  const float gc = grid_coord(x, p.x_min, p.inv_cell);
  const float gr = grid_coord(y, p.y_min, p.inv_cell);
  // Range test on the continuous coordinate: floor(g) in [0, n) <=> 0 <= g < n (NaN fails).
  if (!(gc >= 0.0f && gc < static_cast<float>(p.cols))) return -1;
  if (!(gr >= 0.0f && gr < static_cast<float>(p.rows))) return -1;
  *value = z - p.value_offset;
  return static_cast<std::int32_t>(gr) * p.cols + static_cast<std::int32_t>(gc);
}

/// Back-projects pixel (u, v) with depth z [m] into the world and returns its cell (see
/// cell_of_point). This is the whole per-pixel kernel of heightmap_from_depth.
PK_HD std::int32_t cell_of_pixel(const HeightmapParams& p, int u, int v, float z, float* value) {
  const float rx = ray_coord(static_cast<float>(u), p.cx, p.fx);
  const float ry = ray_coord(static_cast<float>(v), p.cy, p.fy);
  const float x = world_coord(world_ray(rx, p.r[0], ray_row_term(ry, p.r[1], p.r[2])), z, p.t[0]);
  const float y = world_coord(world_ray(rx, p.r[3], ray_row_term(ry, p.r[4], p.r[5])), z, p.t[1]);
  const float zw = world_coord(world_ray(rx, p.r[6], ray_row_term(ry, p.r[7], p.r[8])), z, p.t[2]);
  return cell_of_point(p, x, y, zw, value);
}

/// Final value of one cell from its two accumulators.
PK_HD void finalize_cell(std::uint32_t height_max, std::uint32_t masked_max, float* height,
                         std::uint8_t* mask, std::uint8_t* observed) {
  const bool seen =
      height_max != 0;  // written without branches: empty and observed cells interleave
  *height = seen ? from_ordered_bits(height_max) : 0.0f;
  *mask = seen && masked_max == height_max;
  *observed = seen;
}

/// Safety-metric contribution of one cell: returns |dh| when the cell changed (|dh| > threshold
/// and not excluded), 0 otherwise; *state = 0 excluded, 1 compared unchanged, 2 changed. A NaN
/// height (no height) leaves the cell out like an excluded one (it once counted as compared and
/// unchanged, which lowered the changed fraction).
PK_HD float difference_cell(float before, float after, bool excluded, float threshold, int* state) {
  if (excluded || before != before || after != after) {
    *state = 0;
    return 0.0f;
  }
  const float dh = after - before;
  const float adh = dh < 0.0f ? -dh : dh;
  if (adh > threshold) {
    *state = 2;
    return adh;
  }
  *state = 1;
  return 0.0f;
}

/// Running sums of the safety metric, added cell by cell in row-major order.
struct DifferenceSums {
  double sum_abs_dh = 0;  // metres, over changed cells
  std::int64_t compared = 0, changed = 0;
  PK_HD void add(int state, float adh) {
    sum_abs_dh += adh;
    compared += state > 0;
    changed += state == 2;
  }
};

}  // namespace kernels
}  // namespace pilekit
