#pragma once
// Per-element math of the differentiable occupancy voxelization and the MoreFusion collision
// loss (KERNEL_SPEC.md section 3). Shared by the CPU and CUDA backends; no loops over the
// problem, no allocation.
//
// Index space: a point p in a grid (origin o, pitch s) has continuous index
// l = (p - o)/s - 0.5, so voxel k's centre o + (k + 0.5) s sits at the integer l = k (section 0).
// MoreFusion's l = (p - o')/s with o' = o + 0.5 s is the same number.

#include <cmath>
#include <cstdint>
#include <cstring>

#include "kernels/lanes.hpp"
#include "kernels/pk_hd.hpp"

namespace pilekit {
namespace kernels {

/// A cubic voxel grid: origin (corner of voxel 0), pitch, n voxels per side; linear index
/// (ix * n + iy) * n + iz (z fastest, like pilekit::grid_view).
struct VoxGrid {
  float ox = 0, oy = 0, oz = 0, pitch = 1;
  int n = 32;
};

/// Truncation distance in voxels (delta_t, section 3).
constexpr float kTruncationVoxels = 2.0f;
/// Its inverse. A power of two, so x * kInvTruncationVoxels equals x / kTruncationVoxels bit for
/// bit (the lane functions multiply instead of dividing).
constexpr float kInvTruncationVoxels = 1.0f / kTruncationVoxels;
static_assert(kTruncationVoxels == 2.0f,
              "a truncation that is not a power of two needs divisions in collision_lanes.inc");

/// Windowed (default): 3x3x3 window around round(l), grid = 1 - d/2 for d < 2.
/// Dense: every voxel against every point, grid = min(relu(2 - d), 1). Points farther than 2
/// voxels contribute nothing, so the dense variant equals a 5x5x5 window (half width 2) exactly.
struct VoxelizeMode {
  int dense = 0;
  PK_HD int half_window() const { return dense ? 2 : 1; }
};

/// Sentinel "no point" in arg-min arrays.
constexpr std::int32_t kNoPoint = -1;

#include "kernels/collision_lanes.inc"

template <typename T>
PK_HD T occupancy_from_distance(T d, VoxelizeMode mode) {
  const T trunc = T(kTruncationVoxels);
  return mode.dense ? occ_dense(d, T(0), T(1), trunc)
                    : occ_windowed(d, T(0), T(1), trunc, T(kInvTruncationVoxels));
}

/// d occupancy / d distance (distance in voxels); 0 on the flat parts.
template <typename T>
PK_HD T occupancy_slope(T d, VoxelizeMode mode) {
  const T trunc = T(kTruncationVoxels);
  return mode.dense ? occ_slope_dense(d, T(0), T(1), T(-1), trunc)
                    : occ_slope_windowed(d, T(0), T(-1), trunc, T(kInvTruncationVoxels));
}

/// Rounds half up: floor(x + 0.5). Ties are a measure-zero set; this fixes one choice.
template <typename T>
PK_HD int round_index(T x) {
  return static_cast<int>(std::floor(x + T(0.5)));
}

/// Continuous index of a world point in grid g.
template <typename T>
PK_HD void continuous_index(const VoxGrid& g, T px, T py, T pz, T l[3]) {
  const T inv = T(1) / T(g.pitch);
  l[0] = (px - T(g.ox)) * inv - T(0.5);
  l[1] = (py - T(g.oy)) * inv - T(0.5);
  l[2] = (pz - T(g.oz)) * inv - T(0.5);
}

/// Rotation matrix (row-major) of the normalised quaternion q/|q|, q = (x, y, z, w).
template <typename T>
PK_HD void rotation_from_quaternion(const T q[4], T R[9]) {
  const T n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
  const T s = T(2) / n2;
  const T x = q[0], y = q[1], z = q[2], w = q[3];
  R[0] = T(1) - s * (y * y + z * z);
  R[1] = s * (x * y - z * w);
  R[2] = s * (x * z + y * w);
  R[3] = s * (x * y + z * w);
  R[4] = T(1) - s * (x * x + z * z);
  R[5] = s * (y * z - x * w);
  R[6] = s * (x * z - y * w);
  R[7] = s * (y * z + x * w);
  R[8] = T(1) - s * (x * x + y * y);
}

/// Chain rule through rotation_from_quaternion: given dL/dR (row-major), adds dL/dq to gq
/// (q unnormalised; the result is orthogonal to q because R depends on q/|q| only).
template <typename T>
PK_HD void quaternion_gradient(const T q[4], const T gR[9], T gq[4]) {
  const T x = q[0], y = q[1], z = q[2], w = q[3];
  const T n2 = x * x + y * y + z * z + w * w;
  const T s = T(2) / n2;
  // A = R - I expressed as s * P(q) with P quadratic; dR/dq = s dP/dq + P ds/dq, ds/dq = -s q*2/n2.
  const T P[9] = {-(y * y + z * z), x * y - z * w,    x * z + y * w,  //
                  x * y + z * w,    -(x * x + z * z), y * z - x * w,  //
                  x * z - y * w,    y * z + x * w,    -(x * x + y * y)};
  T gP = 0;  // sum gR .* P
  for (int i = 0; i < 9; ++i) gP += gR[i] * P[i];
  // dP/dx, dP/dy, dP/dz, dP/dw contracted with gR.
  const T gx = gR[1] * y + gR[2] * z + gR[3] * y + gR[6] * z - T(2) * x * (gR[4] + gR[8]) +
               gR[7] * w - gR[5] * w;
  const T gy = gR[1] * x + gR[2] * w + gR[3] * x + gR[5] * z - gR[6] * w + gR[7] * z -
               T(2) * y * (gR[0] + gR[8]);
  const T gz = -gR[1] * w + gR[2] * x + gR[3] * w + gR[5] * y + gR[6] * x + gR[7] * y -
               T(2) * z * (gR[0] + gR[4]);
  const T gw = -gR[1] * z + gR[2] * y + gR[3] * z - gR[5] * x - gR[6] * y + gR[7] * x;
  const T ds = -T(2) * s / n2;  // d s / d q_i = ds * q_i
  gq[0] += s * gx + gP * ds * x;
  gq[1] += s * gy + gP * ds * y;
  gq[2] += s * gz + gP * ds * z;
  gq[3] += s * gw + gP * ds * w;
}

/// Per-point weights from the signed distance (positive inside) and the largest clamped value
/// max_q max(sdf_q + offset, 0) (`max_in`): inside weight and surface weight (constants).
/// (collision_lanes.inc's sdf_inside_weight and sdf_surface_weight, which the CPU's vector
/// packing runs too.)
template <typename T>
PK_HD void sdf_weights(T sdf, T offset, T max_in, T* w_in, T* w_surf) {
  const T v = sdf + offset;
  const T win = sdf_inside_weight(v, max_in, T(0));
  *w_in = win;
  *w_surf = sdf_surface_weight(v, win, T(0), T(1));
}

/// False when the point's window cannot reach the grid, and for non-finite indices (checked on
/// the float before any conversion to int).
template <typename T>
PK_HD bool window_reaches_grid(const VoxGrid& g, VoxelizeMode mode, const T l[3]) {
  const T lo = T(-mode.half_window() - 1), hi = T(g.n + mode.half_window());
  return l[0] > lo && l[0] < hi && l[1] > lo && l[1] < hi && l[2] > lo && l[2] < hi;
}

/// Conservative cull of a whole object against a grid: false when no point within `r` of `c`
/// (world frame, e.g. a bounding sphere) can have a window voxel in grid g, true otherwise. Both
/// backends skip an object's points for a grid on false; true decides nothing.
PK_HD bool sphere_reaches_grid(const VoxGrid& g, const double c[3], double r, int half_window) {
  const double margin = (half_window + 1.0) * g.pitch + r;
  const double lo[3] = {g.ox, g.oy, g.oz};
  for (int a = 0; a < 3; ++a) {
    const double hi = lo[a] + double(g.n) * g.pitch;
    if (c[a] < lo[a] - margin || c[a] > hi + margin) return false;
  }
  return true;
}

/// One point's squared distances to its window's voxels, visited in a fixed order:
/// f(linear_voxel_index, d2). Voxels outside the grid are skipped.
template <typename T, typename F>
PK_HD void for_each_window_voxel(const VoxGrid& g, VoxelizeMode mode, const T l[3], F&& f) {
  const int h = mode.half_window();
  if (!window_reaches_grid(g, mode, l)) return;
  const int c0 = round_index(l[0]), c1 = round_index(l[1]), c2 = round_index(l[2]);
  if (c0 < -h || c1 < -h || c2 < -h || c0 >= g.n + h || c1 >= g.n + h || c2 >= g.n + h) return;
  for (int a = c0 - h; a <= c0 + h; ++a) {
    if (a < 0 || a >= g.n) continue;
    const T dx = l[0] - T(a);
    for (int b = c1 - h; b <= c1 + h; ++b) {
      if (b < 0 || b >= g.n) continue;
      const T dy = l[1] - T(b);
      const T dxy = dx * dx + dy * dy;
      for (int c = c2 - h; c <= c2 + h; ++c) {
        if (c < 0 || c >= g.n) continue;
        const T dz = l[2] - T(c);
        f((a * g.n + b) * g.n + c, dxy + dz * dz);
      }
    }
  }
}

/// Sequential arg-min update (CPU): strict < keeps the smallest point id among equal squared
/// distances when ids are visited in increasing order. Points at d >= 2 are ignored.
template <typename T>
PK_HD void argmin_update(T* d2min, std::int32_t* arg, int k, T d2, std::int32_t id) {
  if (d2 < T(kTruncationVoxels * kTruncationVoxels) && d2 < d2min[k]) {
    d2min[k] = d2;
    arg[k] = id;
  }
}

/// Packed (squared distance bits, point id) key for a lock-free atomic min (CUDA): the bits of a
/// non-negative float order like the float, so the smallest key is the smallest distance and,
/// among equal distances, the smallest id: the same tie-break as argmin_update.
PK_HD std::uint64_t pack_argmin_key(float d2, std::int32_t id) {
  std::uint32_t bits;
  memcpy(&bits, &d2, sizeof(bits));
  return (static_cast<std::uint64_t>(bits) << 32) | static_cast<std::uint32_t>(id);
}
constexpr std::uint64_t kEmptyArgminKey = ~std::uint64_t{0};

/// d occupancy(voxel k) / d p for the point at continuous index l (world metres), times
/// `upstream`, added to g[3]. Zero at d = 0 (the distance is not differentiable there).
template <typename T>
PK_HD void occupancy_point_gradient(const VoxGrid& g, VoxelizeMode mode, const T l[3], int k,
                                    T upstream, T out[3]) {
  const int n = g.n;
  const int a = k / (n * n), b = (k / n) % n, c = k % n;
  const T dx = l[0] - T(a), dy = l[1] - T(b), dz = l[2] - T(c);
  const T d = occ_window_distance(dx, dy, dz);
  if (!(d > T(0))) return;
  const T slope = occupancy_slope(d, mode);
  if (slope == T(0)) return;
  const T f = occ_gradient_factor(upstream, slope, d, T(g.pitch));
  out[0] += f * dx;
  out[1] += f * dy;
  out[2] += f * dz;
}

/// Voxel k's occupancy from its arg-min squared distance (0 when no point reached it).
template <typename T>
PK_HD T occupancy_from_argmin(T d2, std::int32_t arg, VoxelizeMode mode) {
  return arg == kNoPoint ? T(0) : occupancy_from_distance(std::sqrt(d2), mode);
}

/// A model point (x, y, z) of an object at pose (R row-major, t) into grid g's continuous index
/// space: world = ((R0 x + R1 y) + R2 z) + t per row, then continuous_index (the same float
/// operations, in the same order, as the CPU backend's transform).
template <typename T>
PK_HD void model_to_index(const VoxGrid& g, const T R[9], const T t[3], T x, T y, T z, T l[3]) {
  const T w0 = R[0] * x + R[1] * y + R[2] * z + t[0];
  const T w1 = R[3] * x + R[4] * y + R[5] * z + t[1];
  const T w2 = R[6] * x + R[7] * y + R[8] * z + t[2];
  continuous_index(g, w0, w1, w2, l);
}

/// What the loss needs of one voxel of target grid m that object m's own points reach:
/// occupancy of the own arg-min point, its weights, the other objects' occupancy there, the
/// fused grids, and noentry = max(nontarget, impenetrable).
struct VoxelTerms {
  float occ, win, wsurf, nt, impen, selfv, noentry;
};

/// The terms of one voxel: own arg-min squared distance and point weights, the other objects'
/// arg-min squared distance (`has_other` false: none reached), impenetrable and self values.
PK_HD VoxelTerms voxel_terms(float d2_self, float w_in, float w_surf, bool has_other,
                             float d2_other, float impen, float selfv, VoxelizeMode mode) {
  VoxelTerms v;
  v.occ = occupancy_from_distance(std::sqrt(d2_self), mode);
  v.win = w_in;
  v.wsurf = w_surf;
  v.nt = has_other ? occupancy_from_distance(std::sqrt(d2_other), mode) : 0.0f;
  v.impen = impen;
  v.selfv = selfv;
  v.noentry = occ_noentry(v.nt, impen);
  return v;
}

/// dL / d occupancy of the voxel's own arg-min point, for coefficients a = dL/dnum+,
/// b = dL/dden+, c = dL/dnum- (as float): inside = occ win enters num+ (times noentry) and den+,
/// surface = occ wsurf enters num- (times self).
PK_HD float own_upstream(const VoxelTerms& v, float a, float b, float c) {
  return occ_own_upstream(v.win, v.noentry, v.wsurf, v.selfv, a, b, c);
}

/// dL / d nontarget at the voxel when the noentry value came from another object's point (its
/// occupancy beats impenetrable strictly), else 0.
PK_HD float other_upstream(const VoxelTerms& v, float a) {
  return v.nt > v.impen ? occ_other_upstream(v.occ, v.win, a) : 0.0f;
}

/// Upstream coefficients of one object's loss terms: dL/dnum+ (a), dL/dden+ (b), dL/dnum- (c).
struct LossCoefficients {
  double a = 0, b = 0, c = 0;
};

/// Per-object sums of the loss: num+ = sum inside*noentry, den+ = sum inside,
/// num- = sum surface*self, den- = sum self.
struct LossSums {
  double pos_num = 0, pos_den = 0, neg_num = 0, neg_den = 0;
};

}  // namespace kernels
}  // namespace pilekit
