#pragma once
// CPU backend of instance fusion: ray-cast mask rendering of an instance grid, and the
// surrounding-grid sampler. Arguments are validated by api/src before these run.

#include <algorithm>
#include <cstdint>
#include <utility>
#include <vector>

#include "backends/cpu/occupancy_cpu.hpp"

namespace pilekit {
namespace cpu {

/// Camera of one frame in float: T_W_C as row-major r_wc, t_wc, and pinhole intrinsics.
struct FrameCamera {
  float r_wc[9], t_wc[3];
  float fx, fy, cx, cy;
  int rows, cols;
};

/// One render_instance_mask call in voxel units: what the walk of each pixel's ray needs.
struct MaskRender {
  const OccupancyStore* s = nullptr;
  const float* depth_m = nullptr;  // rows x cols, metres (<= 0 invalid)
  FrameCamera cam{};
  float depth_factor = 1.0f, invalid_range = 0.0f;
  float q0[3] = {0, 0, 0};                     // camera centre
  float lo[3] = {0, 0, 0}, hi[3] = {0, 0, 0};  // box of the grid's blocks
  int stride = 1, u0 = 0, u1 = -1, v0 = 0;     // pixels: columns u0, u0 + stride .. <= u1; row
                                               // i of a range is v0 + i * stride
  std::uint8_t* out = nullptr;
};

/// Clips the segment a -> b (voxel units) to the box [lo, hi]; false when it misses the box.
inline bool clip_segment(const float a[3], const float b[3], const float lo[3], const float hi[3],
                         float ca[3], float cb[3]) {
  float t0 = 0.0f, t1 = 1.0f;
  for (int k = 0; k < 3; ++k) {
    const float d = b[k] - a[k];
    if (d == 0.0f) {
      if (a[k] < lo[k] || a[k] > hi[k]) return false;
      continue;
    }
    float ta = (lo[k] - a[k]) / d, tb = (hi[k] - a[k]) / d;
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
    if (t0 > t1) return false;
  }
  for (int k = 0; k < 3; ++k) {
    ca[k] = a[k] + (b[k] - a[k]) * t0;
    cb[k] = a[k] + (b[k] - a[k]) * t1;
  }
  return true;
}

/// Pixel (u, v)'s ray (camera centre to depth_factor x depth, or invalid_range along z for an
/// invalid pixel) clipped to the grid's box, in voxel units; false when it misses the box.
inline bool mask_ray(const MaskRender& r, int u, int v, float a[3], float b[3]) {
  const FrameCamera& cam = r.cam;
  const float d = r.depth_m[static_cast<std::int64_t>(v) * cam.cols + u];
  const float z = d > 0.0f ? d * r.depth_factor : r.invalid_range;
  float p[3];
  kernels::occ_backproject(float(u), float(v), z, cam.fx, cam.fy, cam.cx, cam.cy, cam.r_wc,
                           cam.t_wc, p);
  float q1[3];
  for (int k = 0; k < 3; ++k) q1[k] = kernels::occ_to_grid(p[k], r.s->origin[k], r.s->inv_voxel);
  return clip_segment(r.q0, q1, r.lo, r.hi, a, b);
}

/// The scalar ray walk of rows [row_begin, row_end) (kernels::OccDda per pixel): the reference,
/// and the HWY_SCALAR target's path.
void render_mask_rows_scalar(const MaskRender& r, std::int64_t row_begin, std::int64_t row_end);

/// The same walk with SIMD lanes = pixels (Highway, runtime dispatch); the same mask bit for bit.
/// `win` holds the block index of every block of the grid (a table over the box of its blocks:
/// a block outside it has none); needs block indices below 2^22 (32-bit storage indices).
void render_mask_rows(const MaskRender& r, const BlockWindow& win, std::int64_t row_begin,
                      std::int64_t row_end);

/// Renders the mask of one instance grid (1 where the pixel's ray meets an occupied voxel before
/// depth_factor x its depth, or before invalid_range along z for invalid pixels) on every
/// stride-th row and column; out is rows x cols (other pixels are left 0).
/// Pixel box [u0, u1] x [v0, v1] (inclusive) outside which a rendered mask is 0; empty when
/// u0 > u1 or v0 > v1.
struct PixelBox {
  int u0 = 0, u1 = -1, v0 = 0, v1 = -1;
  bool empty() const { return u0 > u1 || v0 > v1; }
};

PixelBox render_instance_mask(const OccupancyStore& s, const float* depth_m, const FrameCamera& cam,
                          int stride, float depth_factor, float invalid_range, std::uint8_t* out);

/// One grid's lookup for the surrounding sampler.
struct SurroundingSource {
  const OccupancyStore* store;
  int role;          // 0 = self, 1 = other, 2 = background
  int lo[3], hi[3];  // box [lo, hi) of the store's blocks (block coordinates; empty: lo > hi)
};

/// A source with its block box (one walk over the store's blocks).
SurroundingSource surrounding_source(const OccupancyStore& s, int role);

/// True when the source's block box overlaps the world box [lo, hi] (m) padded by a voxel. (A
/// source whose box overlaps but none of whose blocks does adds nothing to any cell.)
bool source_overlaps_box(const SurroundingSource& src, const double lo[3], const double hi[3]);

/// Fills G^3 cells of the four channels (see pilekit::SurroundingGrids).
void sample_surrounding(const std::vector<SurroundingSource>& sources, const double origin[3],
                        double pitch, int G, float other_log_odds, bool ground, double ground_z,
                        float* self, float* other, float* free_ch, float* unknown);

}  // namespace cpu
}  // namespace pilekit
