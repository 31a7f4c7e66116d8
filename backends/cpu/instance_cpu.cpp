#include "backends/cpu/instance_cpu.hpp"

#include <algorithm>
#include <cmath>

#include "backends/cpu/parallel_for.hpp"

namespace pilekit {
namespace cpu {

namespace {

/// Box [lo, hi) of a store's allocated blocks, in block coordinates (store with blocks).
void block_box(const OccupancyStore& s, int lo[3], int hi[3]) {
  for (int a = 0; a < 3; ++a) lo[a] = 1 << 30, hi[a] = -(1 << 30);
  for (std::int64_t b = 0; b < s.block_count(); ++b) {
    int bc[3];
    s.block_of(b, bc);
    for (int a = 0; a < 3; ++a) {
      lo[a] = std::min(lo[a], bc[a]);
      hi[a] = std::max(hi[a], bc[a] + 1);
    }
  }
}

}  // namespace

PixelBox render_instance_mask(const OccupancyStore& s, const float* depth_m,
                              const FrameCamera& cam, int stride, float depth_factor,
                              float invalid_range, std::uint8_t* out) {
  const std::int64_t nb = s.block_count();
  if (nb == 0) return {};
  // Box of the allocated blocks (voxel units), a conservative bound of the occupied voxels.
  int lo[3], hi[3];
  block_box(s, lo, hi);
  for (int k = 0; k < 3; ++k) {
    lo[k] *= kernels::kOccBlockEdge;
    hi[k] *= kernels::kOccBlockEdge;
  }
  const float flo[3] = {float(lo[0]), float(lo[1]), float(lo[2])};
  const float fhi[3] = {float(hi[0]), float(hi[1]), float(hi[2])};
  // Pixel box of the projected corners (the whole image when a corner is behind the camera).
  int u0 = 0, u1 = cam.cols - 1, v0 = 0, v1 = cam.rows - 1;
  {
    float umin = 1e30f, umax = -1e30f, vmin = 1e30f, vmax = -1e30f;
    bool behind = false;
    for (int c = 0; c < 8; ++c) {
      float p[3];
      for (int k = 0; k < 3; ++k)
        p[k] = s.origin[k] + float((c >> k) & 1 ? hi[k] : lo[k]) * s.voxel - cam.t_wc[k];
      float pc[3];
      for (int k = 0; k < 3; ++k)  // R^T (p - t)
        pc[k] = cam.r_wc[k] * p[0] + cam.r_wc[3 + k] * p[1] + cam.r_wc[6 + k] * p[2];
      if (!(pc[2] > 1e-4f)) {
        behind = true;
        break;
      }
      const float u = cam.fx * pc[0] / pc[2] + cam.cx, v = cam.fy * pc[1] / pc[2] + cam.cy;
      umin = std::min(umin, u);
      umax = std::max(umax, u);
      vmin = std::min(vmin, v);
      vmax = std::max(vmax, v);
    }
    if (!behind) {
      if (umax < -1.0f || vmax < -1.0f || umin > float(cam.cols) || vmin > float(cam.rows))
        return {};
      // Clamped to the image before the conversion to int (a corner just in front of the
      // camera plane projects far out); the same box, without overflow.
      u0 = std::max(0, int(std::floor(std::max(umin, -1.0f))) - 1);
      u1 = std::min(cam.cols - 1, int(std::ceil(std::min(umax, float(cam.cols)))) + 1);
      v0 = std::max(0, int(std::floor(std::max(vmin, -1.0f))) - 1);
      v1 = std::min(cam.rows - 1, int(std::ceil(std::min(vmax, float(cam.rows)))) + 1);
    }
  }
  v0 = (v0 + stride - 1) / stride * stride;
  u0 = (u0 + stride - 1) / stride * stride;
  if (v0 > v1 || u0 > u1) return {};
  MaskRender r;
  r.s = &s;
  r.depth_m = depth_m;
  r.cam = cam;
  r.depth_factor = depth_factor;
  r.invalid_range = invalid_range;
  for (int k = 0; k < 3; ++k) {
    r.q0[k] = kernels::occ_to_grid(cam.t_wc[k], s.origin[k], s.inv_voxel);
    r.lo[k] = flo[k];
    r.hi[k] = fhi[k];
  }
  r.stride = stride;
  r.u0 = u0;
  r.u1 = u1;
  r.v0 = v0;
  r.out = out;
  // The SIMD walk's block indices: a table over the box of the grid's blocks (every block lies in
  // it, so a block outside has none). Past 64 cells per block (and 2^18 cells), with storage
  // indices beyond 32 bits, or for a dense store (instance grids are block-sparse), the scalar
  // walk runs.
  BlockWindow win;
  std::vector<std::int32_t> table;
  bool simd = !s.dense && nb < (std::int64_t{1} << 22);
  if (simd) {
    std::int64_t cells = 1;
    for (int k = 0; k < 3; ++k) {
      win.lo[k] = lo[k] >> kernels::kOccBlockShift;
      win.n[k] = (hi[k] - lo[k]) >> kernels::kOccBlockShift;
      cells *= win.n[k];
    }
    simd = cells <= std::max<std::int64_t>(64 * nb, std::int64_t{1} << 18);
    if (simd) {
      table.assign(static_cast<std::size_t>(cells), -1);
      for (std::int64_t b = 0; b < nb; ++b) {
        int bc[3];
        s.block_of(b, bc);
        const int rx = bc[0] - win.lo[0], ry = bc[1] - win.lo[1], rz = bc[2] - win.lo[2];
        table[(static_cast<std::int64_t>(rx) * win.n[1] + ry) * win.n[2] + rz] =
            static_cast<std::int32_t>(b);
      }
      win.table = table.data();
    }
  }
  // Fixed row chunks (the mask does not depend on them), a few per thread for balance.
  const std::int64_t nrows = (v1 - v0) / stride + 1;
  const int chunks =
      static_cast<int>(std::min<std::int64_t>(nrows, 4 * std::max(1, thread_count())));
  parallel_chunks(nrows, chunks, [&](int, std::int64_t b, std::int64_t e) {
    if (simd)
      render_mask_rows(r, win, b, e);
    else
      render_mask_rows_scalar(r, b, e);
  });
  PixelBox box;
  box.u0 = u0, box.u1 = u1, box.v0 = v0, box.v1 = v1;
  return box;
}

void render_mask_rows_scalar(const MaskRender& r, std::int64_t row_begin, std::int64_t row_end) {
  const OccupancyStore& s = *r.s;
  const float occ = s.occupied_log_odds;
  for (std::int64_t ri = row_begin; ri < row_end; ++ri) {
    const int v = r.v0 + static_cast<int>(ri) * r.stride;
    for (int u = r.u0; u <= r.u1; u += r.stride) {
      float a[3], b[3];
      if (!mask_ray(r, u, v, a, b)) continue;
      kernels::OccDda dda;
      dda.init(a, b);
      int key[3];
      bool found = false;
      // the block of the previous step is remembered: a ray crosses a block in several steps,
      // so most steps need no block table lookup
      int last[3] = {0, 0, 0};
      std::int64_t block = -2;  // -2: none looked up yet
      while (!found && dda.next(key)) {
        const int bk[3] = {key[0] >> kernels::kOccBlockShift, key[1] >> kernels::kOccBlockShift,
                           key[2] >> kernels::kOccBlockShift};
        if (block == -2 || bk[0] != last[0] || bk[1] != last[1] || bk[2] != last[2]) {
          block = s.block_index(bk[0], bk[1], bk[2]);
          last[0] = bk[0];
          last[1] = bk[1];
          last[2] = bk[2];
        }
        found = block >= 0 &&
                s.log_odds[block * kernels::kOccBlockVoxels +
                           kernels::occ_voxel_offset(key[0], key[1], key[2])] >
                    occ;  // NaN compares false
      }
      if (!found) {
        const int e[3] = {kernels::occ_floor(b[0]), kernels::occ_floor(b[1]),
                          kernels::occ_floor(b[2])};
        const std::int64_t i = s.voxel_index(e);
        found = i >= 0 && s.log_odds[i] > occ;
      }
      if (found) r.out[static_cast<std::int64_t>(v) * r.cam.cols + u] = 1;
    }
  }
}

SurroundingSource surrounding_source(const OccupancyStore& s, int role) {
  SurroundingSource src{&s, role, {0, 0, 0}, {0, 0, 0}};
  block_box(s, src.lo, src.hi);
  return src;
}

bool source_overlaps_box(const SurroundingSource& src, const double lo[3], const double hi[3]) {
  const OccupancyStore& s = *src.store;
  if (s.block_count() == 0) return false;
  const double edge = static_cast<double>(kernels::kOccBlockEdge) * s.voxel;
  for (int k = 0; k < 3; ++k) {
    const double b0 = s.origin[k] + src.lo[k] * edge, b1 = s.origin[k] + src.hi[k] * edge;
    // padded by a voxel: the sampler rounds cell centres in float
    if (!(b0 <= hi[k] + s.voxel && b1 >= lo[k] - s.voxel)) return false;
  }
  return true;
}

void sample_surrounding(const std::vector<SurroundingSource>& sources, const double origin[3],
                        double pitch, int G, float other_log_odds, bool ground, double ground_z,
                        float* self, float* other, float* free_ch, float* unknown) {
  const std::int64_t rows = static_cast<std::int64_t>(G) * G;
  const std::size_t S = sources.size();
  // A cell centre's coordinate along an axis depends on that axis's cell index only, so per
  // source and axis the voxel key of every index is computed once (the same float operations as
  // a per-cell lookup). Indices whose key is out of the key range or outside the box of the
  // source's blocks (no block there) are marked: those cells skip the source.
  const std::size_t GA = static_cast<std::size_t>(G);
  std::vector<int> key(3 * S * GA, 0);
  std::vector<std::uint8_t> has(3 * S * GA, 0);
  for (std::size_t si = 0; si < S; ++si) {
    const OccupancyStore& s = *sources[si].store;
    if (s.block_count() == 0) continue;
    const int* lo = sources[si].lo;
    const int* hi = sources[si].hi;
    for (int a = 0; a < 3; ++a)
      for (int i = 0; i < G; ++i) {
        const double p = origin[a] + (i + 0.5) * pitch;
        const float q = kernels::occ_to_grid(static_cast<float>(p), s.origin[a], s.inv_voxel);
        if (!kernels::occ_in_key_range(q)) continue;
        const int k = kernels::occ_floor(q);
        const int bk = k >> kernels::kOccBlockShift;
        const std::size_t j = (si * 3 + a) * GA + i;
        key[j] = k;
        has[j] = bk >= lo[a] && bk < hi[a];
      }
  }
  // One task per few rows along z; per row, source by source, with the block of the previous
  // cell remembered (consecutive cells of a row mostly share a block) and the free channel's
  // logistic recomputed only when the background's log-odds changes (free space holds few
  // distinct values). Both are exact: the values are those of the per-voxel formulas.
  parallel_for(
      rows,
      [&](std::int64_t r) {
        const int ix = static_cast<int>(r / G), iy = static_cast<int>(r % G);
        // per-thread scratch (allocated once per thread, not per row)
        static thread_local std::vector<float> vs, vo, vf;
        static thread_local std::vector<std::uint8_t> seen;
        vs.assign(GA, 0.0f);
        vo.assign(GA, 0.0f);
        vf.assign(GA, 0.0f);
        seen.assign(GA, 0);
        float last_l = NAN, last_vf = 0.0f;
        for (std::size_t si = 0; si < S; ++si) {
          const std::size_t jx = (si * 3 + 0) * GA + ix, jy = (si * 3 + 1) * GA + iy;
          if (!has[jx] || !has[jy]) continue;
          const SurroundingSource& src = sources[si];
          const OccupancyStore& s = *src.store;
          const int kx = key[jx], ky = key[jy];
          const int* kz = &key[(si * 3 + 2) * GA];
          const std::uint8_t* hz = &has[(si * 3 + 2) * GA];
          int last_bz = 0;
          std::int64_t b = -2;  // -2: nothing looked up yet
          for (int iz = 0; iz < G; ++iz) {
            if (!hz[iz]) continue;
            const int bz = kz[iz] >> kernels::kOccBlockShift;
            if (b == -2 || bz != last_bz) {
              b = s.block_index(kx >> kernels::kOccBlockShift, ky >> kernels::kOccBlockShift, bz);
              last_bz = bz;
            }
            if (b < 0) continue;
            const int off = kernels::occ_voxel_offset(kx, ky, kz[iz]);
            const float l = s.log_odds[b * kernels::kOccBlockVoxels + off];
            if (std::isnan(l)) continue;
            seen[iz] = 1;
            if (src.role == 0) {
              if (l > s.occupied_log_odds) vs[iz] = 1.0f;
            } else if (src.role == 1) {
              if (l >= other_log_odds) vo[iz] = 1.0f;
            } else if (l >= other_log_odds) {
              vo[iz] = 1.0f;  // occupied background (table, walls, unsegmented objects)
            } else if (!(l > s.occupied_log_odds)) {
              if (!(l == last_l)) {
                last_l = l;
                last_vf = static_cast<float>(1.0 - 1.0 / (1.0 + std::exp(-static_cast<double>(l))));
              }
              vf[iz] = last_vf;  // free background: 1 - p
            }
          }
        }
        // One state per cell (thesis §3.3.2): ground (no entry) before self, self before other,
        // other before free, unknown where no grid observed the cell.
        for (int iz = 0; iz < G; ++iz) {
          const std::int64_t c = r * G + iz;
          float sv = vs[iz], ov = vo[iz], f = vf[iz], u = seen[iz] ? 0.0f : 1.0f;
          if (ground && origin[2] + (iz + 0.5) * pitch < ground_z) {
            sv = ov = u = 0.0f;
            f = 1.0f;
          } else if (sv > 0.0f) {
            ov = f = 0.0f;
          } else if (ov > 0.0f) {
            f = 0.0f;
          }
          self[c] = sv;
          other[c] = ov;
          free_ch[c] = f;
          unknown[c] = u;
        }
      },
      4);
}

}  // namespace cpu
}  // namespace pilekit
