#pragma once
// Per-voxel math of the occupancy map (KERNEL_SPEC sections 0 and 1), shared by the CPU backend,
// the CUDA backend and the scalar reference: voxel keys, the log-odds update, the 3-D DDA of a
// ray segment (Amanatides & Woo, with OctoMap's choice of axis on ties and its stopping rule) and
// the projective per-voxel test. All float32, each operation rounded (no FMA contraction).

#include <cmath>
#include <cstdint>

#include "kernels/lanes.hpp"
#include "kernels/pk_hd.hpp"

namespace pilekit {
namespace kernels {

constexpr int kOccBlockShift = 3;                   // blocks of 8 x 8 x 8 voxels
constexpr int kOccBlockEdge = 1 << kOccBlockShift;  // 8
constexpr int kOccBlockVoxels = kOccBlockEdge * kOccBlockEdge * kOccBlockEdge;  // 512
constexpr int kOccMaxKey = 1 << 20;  // |voxel key| limit: voxel and block keys pack in 21 bits
constexpr float kOccBig = 3.0e38f;

/// Log-odds sensor model: additive hit/miss terms and the clamping range.
struct OccModel {
  float hit, miss, lmin, lmax;
};

/// Adds `delta` to the stored log-odds `l` (NaN = never observed, read as 0) and clamps.
PK_HD float occ_update(float l, float delta, float lmin, float lmax) {
  const float base = (l != l) ? 0.0f : l;
  float r = base + delta;
  r = r < lmin ? lmin : r;
  r = r > lmax ? lmax : r;
  return r;
}

PK_HD int occ_floor(float x) {
  const int i = static_cast<int>(x);
  return (x < static_cast<float>(i)) ? i - 1 : i;
}

/// Voxel-unit coordinate q = (p - o) * inv_s (float, per axis).
PK_HD float occ_to_grid(float p, float o, float inv_s) { return (p - o) * inv_s; }

/// True when the grid coordinate is finite and its voxel floor(q) within the key range
/// |i| < kOccMaxKey (q in [-kOccMaxKey + 1, kOccMaxKey): -kOccMaxKey + 0.5 once floored to the
/// key -kOccMaxKey, which the maps' lookups refuse).
PK_HD bool occ_in_key_range(float q) {
  return q >= -static_cast<float>(kOccMaxKey - 1) && q < static_cast<float>(kOccMaxKey);
}

/// Grid coordinates q of the world point p in a map with origin o and inverse voxel size inv_s;
/// false when a coordinate is non-finite or outside the key range (q is then partly written).
PK_HD bool occ_grid_point(const float p[3], const float o[3], float inv_s, float q[3]) {
  for (int a = 0; a < 3; ++a) {
    q[a] = occ_to_grid(p[a], o[a], inv_s);
    if (!occ_in_key_range(q[a])) return false;  // also false for NaN
  }
  return true;
}

/// Packs block coordinates (21 bits each, two's complement) into one 64-bit key.
PK_HD std::uint64_t occ_pack_block(int bx, int by, int bz) {
  const std::uint64_t m = (std::uint64_t{1} << 21) - 1;
  return ((static_cast<std::uint64_t>(static_cast<std::uint32_t>(bx)) & m) << 42) |
         ((static_cast<std::uint64_t>(static_cast<std::uint32_t>(by)) & m) << 21) |
         (static_cast<std::uint64_t>(static_cast<std::uint32_t>(bz)) & m);
}

/// Linear voxel index inside its block (z fastest).
PK_HD int occ_voxel_offset(int x, int y, int z) {
  const int m = kOccBlockEdge - 1;
  return ((x & m) << (2 * kOccBlockShift)) | ((y & m) << kOccBlockShift) | (z & m);
}

/// The voxel key (x, y, z) of offset `off` (occ_voxel_offset) in block (bx, by, bz).
PK_HD void occ_voxel_key(int bx, int by, int bz, int off, int key[3]) {
  const int m = kOccBlockEdge - 1;
  key[0] = bx * kOccBlockEdge + (off >> (2 * kOccBlockShift));
  key[1] = by * kOccBlockEdge + ((off >> kOccBlockShift) & m);
  key[2] = bz * kOccBlockEdge + (off & m);
}

/// World coordinate of the centre of voxel `key` (origin o, voxel size s): o + (key + 0.5) s.
PK_HD void occ_voxel_centre(const float origin[3], float voxel, const int key[3], float c[3]) {
  for (int a = 0; a < 3; ++a) c[a] = origin[a] + (static_cast<float>(key[a]) + 0.5f) * voxel;
}

#include "kernels/occ_dda_lanes.inc"

/// Traversal of the voxels a segment q0 -> q1 (voxel units) passes, OctoMap's computeRayKeys
/// semantics: the start voxel is emitted unless it is the end voxel; the end voxel is never
/// emitted; traversal stops on reaching the end voxel or when the next boundary lies beyond the
/// segment's end (t > 1). Usage: init(), then `while (next(k)) visit(k)`.
struct OccDda {
  int kx, ky, kz;    // current voxel
  int ex, ey, ez;    // end voxel
  int sx, sy, sz;    // steps (-1, 0, 1)
  float tx, ty, tz;  // ray parameter of the next boundary per axis
  float dx, dy, dz;  // parameter step per voxel per axis
  int budget;        // steps left (guards against float drift)
  bool pending;      // the start voxel is still to be emitted

  PK_HD static void axis(float a, float b, int k, int& s, float& t, float& d) {
    const float len = b - a;
    if (len > 0.0f) {
      s = 1;
      t = (static_cast<float>(k + 1) - a) / len;
      d = 1.0f / len;
    } else if (len < 0.0f) {
      s = -1;
      t = (static_cast<float>(k) - a) / len;
      d = -1.0f / len;
    } else {
      s = 0;
      t = kOccBig;
      d = kOccBig;
    }
  }

  PK_HD void init(const float q0[3], const float q1[3]) {
    kx = occ_floor(q0[0]);
    ky = occ_floor(q0[1]);
    kz = occ_floor(q0[2]);
    ex = occ_floor(q1[0]);
    ey = occ_floor(q1[1]);
    ez = occ_floor(q1[2]);
    axis(q0[0], q1[0], kx, sx, tx, dx);
    axis(q0[1], q1[1], ky, sy, ty, dy);
    axis(q0[2], q1[2], kz, sz, tz, dz);
    const bool same = kx == ex && ky == ey && kz == ez;
    const int ax = ex - kx, ay = ey - ky, az = ez - kz;
    pending = !same;
    budget = same ? 0 : (ax < 0 ? -ax : ax) + (ay < 0 ? -ay : ay) + (az < 0 ? -az : az) + 3;
  }

  /// Writes the next passed voxel to k and returns true, or returns false when done.
  PK_HD bool next(int k[3]) {
    if (pending) {
      pending = false;
      k[0] = kx;
      k[1] = ky;
      k[2] = kz;
      return true;
    }
    if (budget <= 0) return false;
    --budget;
    // OctoMap's axis choice: x when tx < ty and tx < tz, else z unless ty < tz
    // (kernels/occ_dda_lanes.inc, shared with the CPU's lane walks).
    if (occ_dda_steps_x(tx, ty, tz)) {
      kx += sx;
      tx += dx;
    } else if (occ_dda_steps_y(tx, ty, tz)) {
      ky += sy;
      ty += dy;
    } else {
      kz += sz;
      tz += dz;
    }
    if (kx == ex && ky == ey && kz == ez) {
      budget = 0;
      return false;
    }
    if (occ_dda_past_end(tx, ty, tz, 1.0f)) {
      budget = 0;
      return false;
    }
    k[0] = kx;
    k[1] = ky;
    k[2] = kz;
    return true;
  }
};

/// A ray's end point and whether it is a hit, after the max-range rule: beyond max_range
/// (> 0) the segment is shortened to max_range along the ray and carries no hit.
/// Inputs and outputs in voxel units except `max_range_vox` (max range / voxel size).
PK_HD bool occ_ray_end(const float q0[3], const float qp[3], float max_range_vox, float q1[3]) {
  const float dx = qp[0] - q0[0], dy = qp[1] - q0[1], dz = qp[2] - q0[2];
  const float len2 = dx * dx + dy * dy + dz * dz;
  if (max_range_vox > 0.0f && len2 > max_range_vox * max_range_vox) {
    const float f = max_range_vox / sqrtf(len2);
    q1[0] = q0[0] + dx * f;
    q1[1] = q0[1] + dy * f;
    q1[2] = q0[2] + dz * f;
    return false;
  }
  q1[0] = qp[0];
  q1[1] = qp[1];
  q1[2] = qp[2];
  return true;
}

/// World point of pixel (u, v) at depth z (metres): p = R ((u-cx)/fx, (v-cy)/fy, 1) z + t.
/// R row-major in r[9], t in t[3].
PK_HD void occ_backproject(float u, float v, float z, float fx, float fy, float cx, float cy,
                           const float r[9], const float t[3], float p[3]) {
  const float x = (u - cx) / fx, y = (v - cy) / fy;
  for (int a = 0; a < 3; ++a) p[a] = (r[3 * a] * x + (r[3 * a + 1] * y + r[3 * a + 2])) * z + t[a];
}

/// Result of the projective test of one voxel against one depth image.
enum OccProjective : int { kOccNone = 0, kOccHit = 1, kOccMiss = 2 };

/// Projective test of a voxel centre c (world, metres): transformed into the camera by the
/// row-major rotation rcw[9] and translation tcw[3] (T_C_W), projected to the nearest pixel, and
/// compared along the camera z axis with that pixel's depth d: z < d - band is a miss,
/// |z - d| <= band a hit, farther is untouched. With max_range > 0, where the measured point
/// lies beyond max_range along the voxel's ray, voxels nearer than max_range along it are
/// misses and there is no hit. depth_at(row, col) returns the depth in metres or a
/// value <= 0 for invalid pixels.
template <typename DepthAt>
PK_HD int occ_projective(const float c[3], const float rcw[9], const float tcw[3], float fx,
                         float fy, float cx, float cy, int rows, int cols, float band,
                         float max_range, const DepthAt& depth_at) {
  float pc[3];
  for (int a = 0; a < 3; ++a)
    pc[a] = (rcw[3 * a] * c[0] + (rcw[3 * a + 1] * c[1] + rcw[3 * a + 2] * c[2])) + tcw[a];
  if (!(pc[2] > 0.0f)) return kOccNone;
  const float u = fx * pc[0] / pc[2] + cx, v = fy * pc[1] / pc[2] + cy;
  if (!(u > -0.5f && u < static_cast<float>(cols) - 0.5f && v > -0.5f &&
        v < static_cast<float>(rows) - 0.5f))
    return kOccNone;
  const int col = occ_floor(u + 0.5f), row = occ_floor(v + 0.5f);
  if (col < 0 || col >= cols || row < 0 || row >= rows) return kOccNone;
  const float d = depth_at(row, col);
  if (!(d > 0.0f)) return kOccNone;
  if (max_range > 0.0f) {
    // max_range is a ray length, as in ray carving: the measured point lies d |c| / c_z along
    // this voxel's ray (a surface at z = 0.95 m seen 30 degrees off axis is 1.1 m away)
    const float dist = sqrtf(pc[0] * pc[0] + pc[1] * pc[1] + pc[2] * pc[2]);
    if (d * (dist / pc[2]) > max_range) return dist < max_range ? kOccMiss : kOccNone;
  }
  if (pc[2] < d - band) return kOccMiss;
  if (pc[2] <= d + band) return kOccHit;
  return kOccNone;
}

namespace detail {
PK_HD double occ_absd(double x) { return x < 0.0 ? -x : x; }
PK_HD double occ_mind(double a, double b) { return b < a ? b : a; }
PK_HD double occ_maxd(double a, double b) { return b > a ? b : a; }
}  // namespace detail

/// True when no voxel centre of the block bc (keys 8 bc .. 8 bc + 7 along each axis, in a map of
/// this origin and voxel size) can be a hit or a miss of occ_projective with these arguments;
/// far_depth is the largest depth of the image's valid pixels (all of them, also those beyond
/// max_range; 0 when there is none). Ours: the same voxels change, and most of a dense box lies
/// outside the view. The centres lie in the box of the block's corner centres, whose camera-frame
/// image is the convex hull of the corners' (an affine map; the projection keeps convexity in
/// front of the camera). Skipped when the block lies behind the camera, or its projection outside
/// the image, or nearer than nothing: its nearest z beyond far_depth + band (then there is no
/// hit, and no miss: with max_range, a miss needs its voxel nearer than the measured point). The
/// margins cover the float rounding of the per-voxel test, which grows with the magnitudes R
/// entering it (|c| + |t|): 1 mm + 1e-6 R along z, 2 pixels + 1e-6 R (f + image size) / z in the
/// image (a review: fixed margins fell short tens of metres from the origin). Double precision,
/// once per block.
PK_HD bool occ_projective_skip_block(const int bc[3], const float origin[3], float voxel,
                                     const float rcw[9], const float tcw[3], float fx, float fy,
                                     float cx, float cy, int rows, int cols, float band,
                                     float far_depth) {
  using detail::occ_absd;
  using detail::occ_maxd;
  using detail::occ_mind;
  const double t_mag = occ_absd(tcw[0]) + occ_absd(tcw[1]) + occ_absd(tcw[2]);
  const double px_scale = occ_maxd(fx, fy) + (rows > cols ? rows : cols);
  double zmin = 1e300, zmax = -1e300, umin = 1e300, umax = -1e300, vmin = 1e300, vmax = -1e300;
  double R = t_mag;
  bool in_front = true;
  for (int corner = 0; corner < 8; ++corner) {
    double c[3], pc[3];
    for (int a = 0; a < 3; ++a) {
      const int key = bc[a] * kOccBlockEdge + ((corner >> a) & 1 ? kOccBlockEdge - 1 : 0);
      c[a] = double(origin[a]) + (key + 0.5) * double(voxel);
    }
    R = occ_maxd(R, t_mag + occ_absd(c[0]) + occ_absd(c[1]) + occ_absd(c[2]));
    for (int a = 0; a < 3; ++a)
      pc[a] = rcw[3 * a] * c[0] + rcw[3 * a + 1] * c[1] + rcw[3 * a + 2] * c[2] + tcw[a];
    zmin = occ_mind(zmin, pc[2]);
    zmax = occ_maxd(zmax, pc[2]);
    if (pc[2] > 1e-3) {
      const double u = fx * pc[0] / pc[2] + cx, v = fy * pc[1] / pc[2] + cy;
      umin = occ_mind(umin, u), umax = occ_maxd(umax, u);
      vmin = occ_mind(vmin, v), vmax = occ_maxd(vmax, v);
    } else {
      in_front = false;
    }
  }
  const double mz = 1e-3 + 1e-6 * R;
  if (zmax < -mz) return true;                                    // behind the camera
  if (zmin > double(far_depth) + double(band) + mz) return true;  // beyond every depth
  if (!in_front) return false;  // straddles the camera plane: the image bound does not hold
  const double m = 2.0 + 1e-6 * R * px_scale / zmin;
  return umax < -0.5 - m || vmax < -0.5 - m || umin > cols - 0.5 + m || vmin > rows - 0.5 + m;
}

}  // namespace kernels
}  // namespace pilekit
