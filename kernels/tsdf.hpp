#pragma once
// Per-voxel and per-pixel math of the TSDF volume (KERNEL_SPEC section 2), shared by the CPU
// backend, the CUDA backend and the test reference. Storage is a set of 8^3 voxel blocks: a dense
// volume is a block-major array of all its blocks, a sparse volume a hash of allocated blocks;
// the functions here see one block (or one voxel) at a time and never know which.
#include <cmath>
#include <cstdint>

#include "kernels/lanes.hpp"
#include "kernels/pk_hd.hpp"

namespace pilekit {
namespace kernels {

constexpr int kTsdfBlockSide = 8;
constexpr int kTsdfBlockVoxels = 512;
/// Block coordinates must lie in [-kTsdfBlockLimit, kTsdfBlockLimit) so that a key packs 21 bits
/// per axis.
constexpr int kTsdfBlockLimit = 1 << 20;
/// Camera points at z <= this [m] are behind the camera; band samples start no nearer.
constexpr float kTsdfMinCameraZ = 1e-4f;
/// Float depth samples at or above this are not depths (infinity; NaN fails every test).
constexpr float kTsdfFloatDepthMax = 3.0e38f;

struct TsdfVoxel {
  float tsdf;    ///< truncated signed distance / truncation, in [-1, 1]; positive in front
  float weight;  ///< number of observations (capped)
};
struct TsdfColor {
  float r, g, b;  ///< running average, 0..255
};
struct TsdfLabel {
  std::uint16_t label;       ///< instance label (0 = none)
  std::uint16_t confidence;  ///< votes for `label` minus votes against, >= 0
};

/// Everything integrate needs about one frame, in float32.
struct TsdfFrameParams {
  float fx, fy, cx, cy;
  float depth_scale;  ///< metres per uint16 unit
  float r_cw[9];      ///< world -> camera rotation (row-major)
  float t_cw[3];      ///< world -> camera translation
  float r_wc[9];      ///< camera -> world rotation (row-major)
  float t_wc[3];      ///< camera -> world translation
  int rows, cols;
  float origin[3];   ///< grid origin o [m]
  float voxel_size;  ///< s [m]
  float inv_voxel;   ///< 1 / s
  float inv_block;   ///< 1 / (8 s)
  float truncation;  ///< [m]
  float inv_truncation;
  float max_weight;
  float min_depth, max_depth;  ///< measured depths outside [min, max] are ignored [m]
  int along_ray;               ///< 1: sdf along the viewing ray, 0: along the camera z axis
  int block_stride;  ///< block finding reads the pixels (u, v) with u and v multiples of it
};

PK_HD std::uint64_t tsdf_block_key(int bx, int by, int bz) {
  const std::uint64_t m = (std::uint64_t{1} << 21) - 1;
  return ((static_cast<std::uint64_t>(bx + kTsdfBlockLimit) & m) << 42) |
         ((static_cast<std::uint64_t>(by + kTsdfBlockLimit) & m) << 21) |
         (static_cast<std::uint64_t>(bz + kTsdfBlockLimit) & m);
}
PK_HD void tsdf_key_to_block(std::uint64_t key, int* b) {
  const std::uint64_t m = (std::uint64_t{1} << 21) - 1;
  b[0] = static_cast<int>((key >> 42) & m) - kTsdfBlockLimit;
  b[1] = static_cast<int>((key >> 21) & m) - kTsdfBlockLimit;
  b[2] = static_cast<int>(key & m) - kTsdfBlockLimit;
}

#include "kernels/tsdf_lanes.inc"

PK_HD bool tsdf_block_in_range(float bx, float by, float bz) {
  const float lim = static_cast<float>(kTsdfBlockLimit - 1);
  return tsdf_block_axis_in_range(bx, -lim, lim) && tsdf_block_axis_in_range(by, -lim, lim) &&
         tsdf_block_axis_in_range(bz, -lim, lim);
}

/// Metres of a raw uint16 depth value, 0 when invalid (0 and 65535).
/// An inclusive box of voxel indices [lo, hi] per axis (clear_box: the host turns the metric box
/// into these ranges).
struct TsdfIndexBox {
  int lo[3], hi[3];
};
PK_HD bool tsdf_voxel_in_box(int ix, int iy, int iz, const TsdfIndexBox& b) {
  return ix >= b.lo[0] && iy >= b.lo[1] && iz >= b.lo[2] && ix <= b.hi[0] && iy <= b.hi[1] &&
         iz <= b.hi[2];
}

PK_HD float tsdf_depth_value(std::uint16_t raw, float scale) {
  return tsdf_u16_depth_metres(static_cast<float>(raw), 0.0f, 65535.0f, scale);
}
/// Metres of a float32 depth value, 0 when invalid (<= 0, NaN, infinite).
PK_HD float tsdf_depth_value(float raw, float) {
  return tsdf_float_depth_metres(raw, 0.0f, kTsdfFloatDepthMax);
}

/// Largest truncation, in voxel sizes, a volume accepts (a band sample every 4 voxels: at most
/// 513 samples per pixel).
constexpr int kTsdfMaxTruncationVoxels = 1024;

/// Spacing of the band samples in depth: half a block. A block holds a sample wherever the band
/// runs through it for at least one step along the ray (0.5-0.65 block); a corner the band clips
/// for less can be left out (kernels define the block set as the samples' blocks).
PK_HD float tsdf_band_step(float voxel_size) { return 0.5f * voxel_size * kTsdfBlockSide; }

/// Calls emit(bx, by, bz) for every block the truncation band of pixel (u, v) with measured depth
/// d passes through: the ray is sampled every half block between depths d - trunc and d + trunc.
/// Emitted blocks may repeat.
template <typename Emit>
PK_HD void tsdf_pixel_blocks(const TsdfFrameParams& p, int u, int v, float d, Emit&& emit) {
  const float rx = tsdf_ray_coord(static_cast<float>(u), p.cx, p.fx);
  const float ry = tsdf_ray_coord(static_cast<float>(v), p.cy, p.fy);
  const float z0 = tsdf_band_near(d, p.truncation, kTsdfMinCameraZ);
  const float z1 = tsdf_band_far(d, p.truncation);
  const float step = tsdf_band_step(p.voxel_size);
  const int n = static_cast<int>(tsdf_band_samples(z0, z1, step, 1.0f));
  const float* R = p.r_wc;
  float dir[3], org[3];
  for (int a = 0; a < 3; ++a) {
    dir[a] = tsdf_ray_dir_blocks(tsdf_ray_dir(R[3 * a], R[3 * a + 1], R[3 * a + 2], rx, ry),
                                 p.inv_block);
    org[a] = tsdf_ray_origin_blocks(p.t_wc[a], p.origin[a], p.inv_block);
  }
  for (int k = 0; k < n; ++k) {
    const float z = k == n - 1 ? z1 : tsdf_band_depth(z0, step, static_cast<float>(k));
    const float bx = tsdf_sample_block(dir[0], z, org[0]);
    const float by = tsdf_sample_block(dir[1], z, org[1]);
    const float bz = tsdf_sample_block(dir[2], z, org[2]);
    if (!tsdf_block_in_range(bx, by, bz)) continue;
    emit(static_cast<int>(bx), static_cast<int>(by), static_cast<int>(bz));
  }
}

/// The sdf observation of the voxel with global index (ix, iy, iz): returns false when the voxel
/// is not observed (behind the camera, outside the image, invalid depth, or more than one
/// truncation behind the surface); else the normalised tsdf in [-1, 1] and the pixel it projects
/// to (nearest pixel centre).
template <typename DepthT>
PK_HD bool tsdf_observe(const TsdfFrameParams& p, const DepthT* depth, std::int64_t depth_stride,
                        int ix, int iy, int iz, float* tsdf, int* pu, int* pv) {
  const float xw = tsdf_voxel_centre(static_cast<float>(ix), p.origin[0], p.voxel_size, 0.5f);
  const float yw = tsdf_voxel_centre(static_cast<float>(iy), p.origin[1], p.voxel_size, 0.5f);
  const float zw = tsdf_voxel_centre(static_cast<float>(iz), p.origin[2], p.voxel_size, 0.5f);
  const float* R = p.r_cw;
  const float xc = tsdf_transform_row(R[0], R[1], R[2], p.t_cw[0], xw, yw, zw);
  const float yc = tsdf_transform_row(R[3], R[4], R[5], p.t_cw[1], xw, yw, zw);
  const float zc = tsdf_transform_row(R[6], R[7], R[8], p.t_cw[2], xw, yw, zw);
  if (!tsdf_in_front(zc, kTsdfMinCameraZ)) return false;
  const float inv_z = 1.0f / zc;  // one division per voxel instead of three
  const float uf = lane_floor(tsdf_pixel_coord(p.fx, xc, inv_z, p.cx, 0.5f));
  const float vf = lane_floor(tsdf_pixel_coord(p.fy, yc, inv_z, p.cy, 0.5f));
  if (!tsdf_in_image(uf, vf, 0.0f, static_cast<float>(p.cols), static_cast<float>(p.rows)))
    return false;
  const int u = static_cast<int>(uf), v = static_cast<int>(vf);
  const float d =
      tsdf_depth_value(depth[static_cast<std::int64_t>(v) * depth_stride + u], p.depth_scale);
  if (!tsdf_depth_usable(d, p.min_depth, p.max_depth, 0.0f)) return false;
  float sdf = tsdf_sdf_along_z(d, zc);
  if (p.along_ray) sdf = tsdf_sdf_along_ray(sdf, xc, yc, zc, inv_z);
  if (tsdf_behind_band(sdf, -p.truncation)) return false;
  *tsdf = tsdf_normalised(sdf, p.inv_truncation, 1.0f, -1.0f);
  *pu = u;
  *pv = v;
  return true;
}

/// Running weighted average with one unit of weight per observation, capped at max_weight.
PK_HD void tsdf_fuse(TsdfVoxel& v, float tsdf, float max_weight) {
  const float w = v.weight;
  v.tsdf = tsdf_average_in(v.tsdf, w, tsdf, 1.0f);
  v.weight = tsdf_weight_in(w, 1.0f, max_weight);
}
/// Inverse of tsdf_fuse while the cap was not hit: removes one unit of weight; a voxel whose
/// weight reaches 0 returns to exactly (0, 0).
PK_HD bool tsdf_unfuse(TsdfVoxel& v, float tsdf) {
  const float w = v.weight;
  if (!(w > 1.0f)) {
    v.tsdf = 0.0f;
    v.weight = 0.0f;
    return false;
  }
  v.tsdf = tsdf_average_out(v.tsdf, w, tsdf, 1.0f, -1.0f, 1.0f);
  v.weight = w - 1.0f;
  return true;
}
PK_HD void tsdf_fuse_color(TsdfColor& c, float w_before, float r, float g, float b) {
  c.r = tsdf_average_in(c.r, w_before, r, 1.0f);
  c.g = tsdf_average_in(c.g, w_before, g, 1.0f);
  c.b = tsdf_average_in(c.b, w_before, b, 1.0f);
}
PK_HD void tsdf_unfuse_color(TsdfColor& c, float w_before, float r, float g, float b) {
  if (!(w_before > 1.0f)) {
    c.r = c.g = c.b = 0.0f;
    return;
  }
  c.r = tsdf_average_out(c.r, w_before, r, 1.0f, 0.0f, 255.0f);
  c.g = tsdf_average_out(c.g, w_before, g, 1.0f, 0.0f, 255.0f);
  c.b = tsdf_average_out(c.b, w_before, b, 1.0f, 0.0f, 255.0f);
}
/// Label vote: the same label gains confidence (up to cap), another label takes one away and
/// replaces the stored label when the confidence would drop to 0.
PK_HD void tsdf_fuse_label(TsdfLabel& l, std::uint16_t label, std::uint16_t cap) {
  if (l.confidence == 0 || l.label == label) {
    if (l.confidence == 0) l.label = label;
    if (l.confidence < cap) ++l.confidence;
  } else if (l.confidence > 1) {
    --l.confidence;
  } else {
    l.label = label;
    l.confidence = 1;
  }
}
/// Removes a vote: the inverse of tsdf_fuse_label except after a label replacement.
PK_HD void tsdf_unfuse_label(TsdfLabel& l, std::uint16_t label, std::uint16_t cap) {
  if (l.confidence == 0) return;
  if (l.label == label) {
    if (--l.confidence == 0) l.label = 0;
  } else if (l.confidence < cap) {
    ++l.confidence;
  }
}

/// Inputs of one integration pass besides the parameters. Colour is rows x cols x 3 uint8
/// (strides in elements), labels rows x cols uint16; null pointers when absent.
template <typename DepthT>
struct TsdfFrameData {
  const DepthT* depth;
  std::int64_t depth_stride;
  const std::uint8_t* color;
  std::int64_t color_stride_row, color_stride_col, color_stride_ch;
  const std::uint16_t* labels;
  std::int64_t labels_stride;
};

/// A frame's TsdfFrameData from its depth image and the optional colour (rows x cols x 3) and
/// label (rows x cols) views (anything with empty(), data and strides[]; empty: not fused).
template <typename DepthT, typename DepthView, typename ColorView, typename LabelView>
TsdfFrameData<DepthT> tsdf_frame_data(const DepthView& depth, const ColorView& color,
                                      const LabelView& labels) {
  TsdfFrameData<DepthT> d{};
  d.depth = depth.data;
  d.depth_stride = depth.strides[0];
  if (!color.empty()) {
    d.color = color.data;
    d.color_stride_row = color.strides[0];
    d.color_stride_col = color.strides[1];
    d.color_stride_ch = color.strides[2];
  }
  if (!labels.empty()) {
    d.labels = labels.data;
    d.labels_stride = labels.strides[0];
  }
  return d;
}

/// One block's voxels (any pointer but `tsdf` may be null) and its block coordinates.
struct TsdfBlockRef {
  TsdfVoxel* tsdf;
  TsdfColor* color;
  TsdfLabel* label;
  int b[3];
};

/// The colour and label part of integrating (sign > 0) or de-integrating (sign < 0) voxel
/// `local` of block `blk`, observed at pixel (u, v), whose weight was `w_before` before its tsdf
/// was fused (tsdf_update_voxel; the CPU's vector integration calls it per observed voxel).
template <typename DepthT>
PK_HD void tsdf_fuse_extras(const TsdfFrameParams& p, const TsdfFrameData<DepthT>& f,
                            const TsdfBlockRef& blk, int local, int sign, float w_before, int u,
                            int v) {
  if (sign < 0 && !(blk.tsdf[local].weight > 0.0f)) {
    // unobserved again: no colour and no label, also when this frame carries neither (after a
    // replacement vote the un-votes left a label; found by a review)
    if (blk.color != nullptr) blk.color[local] = TsdfColor{0.0f, 0.0f, 0.0f};
    if (blk.label != nullptr) blk.label[local] = TsdfLabel{0, 0};
    return;
  }
  if (blk.color != nullptr && f.color != nullptr) {
    const std::uint8_t* c = f.color + v * f.color_stride_row + u * f.color_stride_col;
    const float r = c[0], g = c[f.color_stride_ch], b = c[2 * f.color_stride_ch];
    if (sign > 0)
      tsdf_fuse_color(blk.color[local], w_before, r, g, b);
    else
      tsdf_unfuse_color(blk.color[local], w_before, r, g, b);
  }
  if (blk.label != nullptr && f.labels != nullptr) {
    const std::uint16_t l = f.labels[static_cast<std::int64_t>(v) * f.labels_stride + u];
    const std::uint16_t cap = static_cast<std::uint16_t>(fminf(p.max_weight, 65535.0f));
    if (sign > 0)
      tsdf_fuse_label(blk.label[local], l, cap);
    else
      tsdf_unfuse_label(blk.label[local], l, cap);
  }
}

/// Integrates (sign > 0) or de-integrates (sign < 0) voxel `local` (0..511, x slowest, z fastest)
/// of block `blk`.
template <typename DepthT>
PK_HD void tsdf_update_voxel(const TsdfFrameParams& p, const TsdfFrameData<DepthT>& f,
                             const TsdfBlockRef& blk, int local, int sign) {
  const int lx = local >> 6, ly = (local >> 3) & 7, lz = local & 7;
  const int ix = blk.b[0] * kTsdfBlockSide + lx, iy = blk.b[1] * kTsdfBlockSide + ly,
            iz = blk.b[2] * kTsdfBlockSide + lz;
  float t;
  int u, v;
  if (!tsdf_observe(p, f.depth, f.depth_stride, ix, iy, iz, &t, &u, &v)) return;
  TsdfVoxel& vox = blk.tsdf[local];
  const float w_before = vox.weight;
  if (sign > 0) {
    tsdf_fuse(vox, t, p.max_weight);
  } else {
    if (!(w_before > 0.0f)) return;
    tsdf_unfuse(vox, t);
  }
  tsdf_fuse_extras(p, f, blk, local, sign, w_before, u, v);
}

// ---- reading the volume: trilinear samples, ray casting ------------------------------------

/// Grid geometry for reading.
struct TsdfGridParams {
  float origin[3];
  float voxel_size, inv_voxel, truncation;
};

/// Trilinear tsdf at world point (x, y, z) from the 8 voxel centres around it; false when any of
/// them is missing or has weight 0. Acc::voxel(ix, iy, iz) returns a const TsdfVoxel* or null.
template <typename Acc>
PK_HD bool tsdf_trilinear(const TsdfGridParams& g, const Acc& acc, float x, float y, float z,
                          float* out, int* nearest = nullptr) {
  const float gx = (x - g.origin[0]) * g.inv_voxel - 0.5f;
  const float gy = (y - g.origin[1]) * g.inv_voxel - 0.5f;
  const float gz = (z - g.origin[2]) * g.inv_voxel - 0.5f;
  const float fx0 = floorf(gx), fy0 = floorf(gy), fz0 = floorf(gz);
  if (!tsdf_block_in_range(fx0 * 0.125f, fy0 * 0.125f, fz0 * 0.125f)) return false;
  const int x0 = static_cast<int>(fx0), y0 = static_cast<int>(fy0), z0 = static_cast<int>(fz0);
  const float ax = gx - fx0, ay = gy - fy0, az = gz - fz0;
  float s = 0.0f;
  for (int k = 0; k < 8; ++k) {
    const int dx = k >> 2, dy = (k >> 1) & 1, dz = k & 1;
    const TsdfVoxel* v = acc.voxel(x0 + dx, y0 + dy, z0 + dz);
    if (v == nullptr || !(v->weight > 0.0f)) return false;
    const float w = (dx ? ax : 1.0f - ax) * (dy ? ay : 1.0f - ay) * (dz ? az : 1.0f - az);
    s += w * v->tsdf;
  }
  *out = s;
  if (nearest != nullptr) {
    nearest[0] = x0 + (ax >= 0.5f);
    nearest[1] = y0 + (ay >= 0.5f);
    nearest[2] = z0 + (az >= 0.5f);
  }
  return true;
}

/// Result of casting one ray.
struct TsdfHit {
  float t;        ///< distance along the unit ray [m]
  float x, y, z;  ///< world point
  float n[3];     ///< unit normal (gradient of the tsdf), world frame
  int voxel[3];   ///< nearest voxel to the hit
};

/// World box [lo, hi] of the blocks [bmin, bmax) (block coordinates, upper bound exclusive).
PK_HD void tsdf_block_box(const TsdfGridParams& g, const int* bmin, const int* bmax, float* lo,
                          float* hi) {
  const float block_m = g.voxel_size * kTsdfBlockSide;
  for (int a = 0; a < 3; ++a) {
    lo[a] = g.origin[a] + static_cast<float>(bmin[a]) * block_m;
    hi[a] = g.origin[a] + static_cast<float>(bmax[a]) * block_m;
  }
}

/// Clips the ray o + t d to the box [lo, hi] (world metres): narrows [*t0, *t1] to the part
/// inside and returns false when nothing is left. The casters clip to the box of the allocated
/// blocks, outside which every step is an empty one.
PK_HD bool tsdf_clip_ray(const float* o, const float* d, const float* lo, const float* hi,
                         float* t0, float* t1) {
  float a0 = *t0, a1 = *t1;
  for (int a = 0; a < 3; ++a) {
    if (d[a] == 0.0f) {
      if (!(o[a] >= lo[a] && o[a] <= hi[a])) return false;
      continue;
    }
    const float inv = 1.0f / d[a];
    float ta = (lo[a] - o[a]) * inv, tb = (hi[a] - o[a]) * inv;
    if (ta > tb) {
      const float x = ta;
      ta = tb;
      tb = x;
    }
    a0 = fmaxf(a0, ta);
    a1 = fminf(a1, tb);
  }
  if (!(a0 <= a1)) return false;
  *t0 = a0;
  *t1 = a1;
  return true;
}

/// Marches the unit ray o + t d for t in [t_min, t_max] and returns the first + to - zero
/// crossing of the trilinear tsdf, refined by two false-position steps. Step: max(voxel, 0.5 tsdf
/// * truncation) where the tsdf is
/// known, one voxel where it is not; inside an unallocated block, to where the ray leaves it.
template <typename Acc>
PK_HD bool tsdf_cast_ray(const TsdfGridParams& g, const Acc& acc, const float* o, const float* d,
                         float t_min, float t_max, TsdfHit* hit) {
  float t = t_min, prev_t = 0.0f, prev_f = 0.0f;
  bool have_prev = false;
  const float min_step = g.voxel_size;
  while (t <= t_max) {
    const float x = o[0] + d[0] * t, y = o[1] + d[1] * t, z = o[2] + d[2] * t;
    float f;
    if (!tsdf_trilinear(g, acc, x, y, z, &f)) {
      have_prev = false;
      // inside an unallocated block: nothing to find there, leave it at once
      const float ix = floorf((x - g.origin[0]) * g.inv_voxel);
      const float iy = floorf((y - g.origin[1]) * g.inv_voxel);
      const float iz = floorf((z - g.origin[2]) * g.inv_voxel);
      const bool empty =
          !tsdf_block_in_range(ix * 0.125f, iy * 0.125f, iz * 0.125f) ||
          acc.voxel(static_cast<int>(ix), static_cast<int>(iy), static_cast<int>(iz)) == nullptr;
      float next = t + min_step;
      if (empty) {
        // to where the ray leaves this block, plus a hundredth of a voxel (a fixed half-block
        // jump could land up to 4 voxels into the next allocated block, behind a surface near
        // its face: with a truncation under about 4 voxels a sparse cast missed surfaces; found
        // by a review)
        const float bs = kTsdfBlockSide * g.voxel_size;
        const float p[3] = {x, y, z},
                    bi[3] = {floorf(ix * 0.125f), floorf(iy * 0.125f), floorf(iz * 0.125f)};
        float te = 3.0e38f;
        for (int a = 0; a < 3; ++a) {
          if (d[a] == 0.0f) continue;
          const float lo = g.origin[a] + bi[a] * bs;
          te = fminf(te, t + ((d[a] > 0.0f ? lo + bs : lo) - p[a]) / d[a]);
        }
        // (from a face, where rounding leaves the exit at or behind t, one voxel: no deeper
        // than marching, and never a crawl of hundredths far from the origin)
        next = te - t > 0.01f * min_step ? te + 0.01f * min_step : t + min_step;
      }
      if (!(next > t)) return false;  // far out, a step no longer moves t: give up
      t = next;
      continue;
    }
    if (have_prev && prev_f > 0.0f && f <= 0.0f) {
      // bracket [prev_t, t]: two false-position refinements, then interpolate
      float t0 = prev_t, f0 = prev_f, t1 = t, f1 = f;
      for (int it = 0; it < 2; ++it) {
        const float tm = t0 + (t1 - t0) * (f0 / (f0 - f1));
        float fm;
        if (!tsdf_trilinear(g, acc, o[0] + d[0] * tm, o[1] + d[1] * tm, o[2] + d[2] * tm, &fm))
          break;
        if (fm > 0.0f) {
          t0 = tm;
          f0 = fm;
        } else {
          t1 = tm;
          f1 = fm;
        }
      }
      const float ts = f0 - f1 != 0.0f ? t0 + (t1 - t0) * (f0 / (f0 - f1)) : t0;
      hit->t = ts;
      hit->x = o[0] + d[0] * ts;
      hit->y = o[1] + d[1] * ts;
      hit->z = o[2] + d[2] * ts;
      float c = 0.0f;
      int nv[3] = {0, 0, 0};
      if (!tsdf_trilinear(g, acc, hit->x, hit->y, hit->z, &c, nv)) {
        // the interpolated point sits across a missing neighbour: report the last inside sample
        hit->x = x;
        hit->y = y;
        hit->z = z;
        tsdf_trilinear(g, acc, x, y, z, &c, nv);
      }
      hit->voxel[0] = nv[0];
      hit->voxel[1] = nv[1];
      hit->voxel[2] = nv[2];
      const float h = g.voxel_size;
      const float p[3] = {hit->x, hit->y, hit->z};
      float len2 = 0.0f;
      for (int a = 0; a < 3; ++a) {
        float q1[3] = {p[0], p[1], p[2]}, q0[3] = {p[0], p[1], p[2]};
        q1[a] += h;
        q0[a] -= h;
        float f1 = 0.0f, f0 = 0.0f;
        const bool ok1 = tsdf_trilinear(g, acc, q1[0], q1[1], q1[2], &f1);
        const bool ok0 = tsdf_trilinear(g, acc, q0[0], q0[1], q0[2], &f0);
        hit->n[a] = ok1 && ok0 ? f1 - f0 : ok1 ? f1 - c : ok0 ? c - f0 : 0.0f;
        len2 += hit->n[a] * hit->n[a];
      }
      const float inv = len2 > 0.0f ? 1.0f / sqrtf(len2) : 0.0f;
      for (int a = 0; a < 3; ++a) hit->n[a] *= inv;
      return true;
    }
    have_prev = true;
    prev_t = t;
    prev_f = f;
    const float next = t + fmaxf(min_step, 0.5f * f * g.truncation);
    if (!(next > t)) return false;
    t = next;
  }
  return false;
}

/// Reads a dense block-major volume: blocks (bx, by, bz) in [0, nb) at index (bx nb_y + by) nb_z
/// + bz relative to block `b0`; voxels within a block z fastest.
struct TsdfDenseAccessor {
  const TsdfVoxel* voxels;
  int b0[3];
  int nb[3];
  PK_HD std::int64_t index(int ix, int iy, int iz) const {
    const int bx = (ix >> 3) - b0[0], by = (iy >> 3) - b0[1], bz = (iz >> 3) - b0[2];
    if (bx < 0 || by < 0 || bz < 0 || bx >= nb[0] || by >= nb[1] || bz >= nb[2]) return -1;
    const std::int64_t blk = (static_cast<std::int64_t>(bx) * nb[1] + by) * nb[2] + bz;
    return blk * kTsdfBlockVoxels + ((ix & 7) << 6) + ((iy & 7) << 3) + (iz & 7);
  }
  PK_HD const TsdfVoxel* voxel(int ix, int iy, int iz) const {
    const std::int64_t i = index(ix, iy, iz);
    return i < 0 ? nullptr : voxels + i;
  }
};

}  // namespace kernels
}  // namespace pilekit
