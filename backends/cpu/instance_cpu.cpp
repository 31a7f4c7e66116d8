#include "backends/cpu/instance_cpu.hpp"

#include <algorithm>
#include <cmath>

#include "backends/cpu/parallel_for.hpp"

namespace pilekit {
namespace cpu {

PixelBox render_instance_mask(const OccupancyStore& s, const float* depth_m,
                              const FrameCamera& cam, int stride, float depth_factor,
                              float invalid_range, std::uint8_t* out) {
  const std::int64_t nb = s.block_count();
  if (nb == 0) return {};
  // Box of the allocated blocks (voxel units), a conservative bound of the occupied voxels.
  int lo[3] = {1 << 30, 1 << 30, 1 << 30}, hi[3] = {-(1 << 30), -(1 << 30), -(1 << 30)};
  for (std::int64_t b = 0; b < nb; ++b) {
    int bc[3];
    s.block_of(b, bc);
    for (int k = 0; k < 3; ++k) {
      lo[k] = std::min(lo[k], bc[k] * kernels::kOccBlockEdge);
      hi[k] = std::max(hi[k], (bc[k] + 1) * kernels::kOccBlockEdge);
    }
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
      u0 = std::max(0, int(std::floor(umin)) - 1);
      u1 = std::min(cam.cols - 1, int(std::ceil(umax)) + 1);
      v0 = std::max(0, int(std::floor(vmin)) - 1);
      v1 = std::min(cam.rows - 1, int(std::ceil(vmax)) + 1);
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

bool store_overlaps_box(const OccupancyStore& s, const double lo[3], const double hi[3]) {
  const double edge = static_cast<double>(kernels::kOccBlockEdge) * s.voxel;
  for (std::int64_t b = 0; b < s.block_count(); ++b) {
    int bc[3];
    s.block_of(b, bc);
    bool overlap = true;
    for (int k = 0; k < 3 && overlap; ++k) {
      const double b0 = s.origin[k] + bc[k] * edge;
      // padded by a voxel: the sampler rounds cell centres in float
      overlap = b0 <= hi[k] + s.voxel && b0 + edge >= lo[k] - s.voxel;
    }
    if (overlap) return true;
  }
  return false;
}

void sample_surrounding(const std::vector<SurroundingSource>& sources, const double origin[3],
                        double pitch, int G, float other_log_odds, bool ground, double ground_z,
                        float* self, float* other, float* free_ch, float* unknown) {
  const std::int64_t rows = static_cast<std::int64_t>(G) * G;
  const std::size_t S = sources.size();
  // Per source and axis, the cells whose centres may fall in one of its blocks: outside the box
  // of its blocks (padded by a voxel and a cell for the float rounding of the centres) every
  // lookup finds no block, so those cells skip the source (the same values, fewer lookups).
  std::vector<int> cell_lo(3 * S, 0), cell_hi(3 * S, -1);
  for (std::size_t si = 0; si < S; ++si) {
    const OccupancyStore& s = *sources[si].store;
    const std::int64_t nb = s.block_count();
    if (nb == 0) continue;
    int lo[3] = {1 << 30, 1 << 30, 1 << 30}, hi[3] = {-(1 << 30), -(1 << 30), -(1 << 30)};
    for (std::int64_t b = 0; b < nb; ++b) {
      int bc[3];
      s.block_of(b, bc);
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], bc[a]);
        hi[a] = std::max(hi[a], bc[a] + 1);
      }
    }
    const double edge = static_cast<double>(kernels::kOccBlockEdge) * s.voxel;
    for (int a = 0; a < 3; ++a) {
      const double w0 = s.origin[a] + lo[a] * edge - s.voxel;
      const double w1 = s.origin[a] + hi[a] * edge + s.voxel;
      const double c0 = std::floor((w0 - origin[a]) / pitch - 0.5) - 1.0;
      const double c1 = std::ceil((w1 - origin[a]) / pitch - 0.5) + 1.0;
      cell_lo[3 * si + a] = static_cast<int>(std::max(0.0, std::min(c0, double(G))));
      cell_hi[3 * si + a] = static_cast<int>(std::max(-1.0, std::min(c1, double(G - 1))));
    }
  }
  // One task per few rows along z. Per source, the block of the previous voxel is remembered
  // (consecutive voxels of a row mostly share a block, which saves the block table lookup), and
  // the free channel's logistic is recomputed only when the background's log-odds changes (free
  // space holds few distinct values). Both are exact: the values are those of the per-voxel
  // formulas.
  parallel_for(
      rows,
      [&](std::int64_t r) {
        const int ix = static_cast<int>(r / G), iy = static_cast<int>(r % G);
        // per-thread scratch, reset per row (allocated once per thread, not per row)
        static thread_local std::vector<int> last_block;
        static thread_local std::vector<std::int64_t> last_index;
        last_block.assign(3 * S, 0);
        last_index.assign(S, -2);  // -2: nothing looked up yet
        float last_l = NAN, last_vf = 0.0f;
        for (int iz = 0; iz < G; ++iz) {
          const std::int64_t c = r * G + iz;
          const double p[3] = {origin[0] + (ix + 0.5) * pitch, origin[1] + (iy + 0.5) * pitch,
                               origin[2] + (iz + 0.5) * pitch};
          float vs = 0, vo = 0, vf = 0;
          bool seen = false;
          for (std::size_t si = 0; si < S; ++si) {
            const int* clo = &cell_lo[3 * si];
            const int* chi = &cell_hi[3 * si];
            if (ix < clo[0] || ix > chi[0] || iy < clo[1] || iy > chi[1] || iz < clo[2] ||
                iz > chi[2])
              continue;
            const SurroundingSource& src = sources[si];
            const OccupancyStore& s = *src.store;
            int k[3];
            bool in_range = true;
            for (int a = 0; a < 3; ++a) {
              const float q =
                  kernels::occ_to_grid(static_cast<float>(p[a]), s.origin[a], s.inv_voxel);
              // Cells beyond the key range (far centres, huge pitches) hold no voxel of this
              // grid.
              in_range = in_range && kernels::occ_in_key_range(q);
              k[a] = in_range ? kernels::occ_floor(q) : 0;
            }
            if (!in_range) continue;
            const int bk[3] = {k[0] >> kernels::kOccBlockShift, k[1] >> kernels::kOccBlockShift,
                               k[2] >> kernels::kOccBlockShift};
            int* lb = &last_block[3 * si];
            if (last_index[si] == -2 || bk[0] != lb[0] || bk[1] != lb[1] || bk[2] != lb[2]) {
              last_index[si] = s.block_index(bk[0], bk[1], bk[2]);
              lb[0] = bk[0];
              lb[1] = bk[1];
              lb[2] = bk[2];
            }
            const std::int64_t b = last_index[si];
            const float l =
                b < 0 ? NAN
                      : s.log_odds[b * kernels::kOccBlockVoxels +
                                   kernels::occ_voxel_offset(k[0], k[1], k[2])];
            if (std::isnan(l)) continue;
            seen = true;
            if (src.role == 0) {
              if (l > s.occupied_log_odds) vs = 1.0f;
            } else if (src.role == 1) {
              if (l >= other_log_odds) vo = 1.0f;
            } else {
              if (!(l == last_l)) {
                last_l = l;
                last_vf = static_cast<float>(1.0 - 1.0 / (1.0 + std::exp(-static_cast<double>(l))));
              }
              vf = last_vf;
            }
          }
          float vu = seen ? 0.0f : 1.0f;
          if (ground && p[2] < ground_z) {
            vf = 1.0f;
            vu = 0.0f;
          }
          self[c] = vs;
          other[c] = vo;
          free_ch[c] = vf;
          unknown[c] = vu;
        }
      },
      4);
}

}  // namespace cpu
}  // namespace pilekit
