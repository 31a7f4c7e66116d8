// CPU backend of the heightmap kernels: oneTBB splits the pixel rows into fixed chunks, each chunk
// accumulating into private per-cell maxima; Highway vectors do the per-pixel math of
// kernels/heightmap.hpp (the same templates, instantiated on SIMD lanes) and compress the cells
// that were hit; a scalar loop scatters them with max. Private maxima are merged with max, which
// is order-independent, so the result is bit-identical for any thread count.

#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/heightmap_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>

#include <cstdint>
#include <cstring>
#include <vector>

#include "kernels/heightmap.hpp"

#ifndef PILEKIT_HEIGHTMAP_CELL_LISTS
#define PILEKIT_HEIGHTMAP_CELL_LISTS
namespace pilekit {
namespace cpu {
// Cells hit by a run of pixels or points, in input order: cell index and ordered height of every
// kept point, and the same for the masked points again (few, and kept apart so the main scatter
// has no per-point branch). Each array has room for the input length plus one vector of slack.
struct CellLists {
  std::uint32_t* cell;
  std::uint32_t* ord;
  std::size_t n;
  std::uint32_t* mcell;
  std::uint32_t* mord;
  std::size_t mn;
};
}  // namespace cpu
}  // namespace pilekit
#endif

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

#include "backends/cpu/hwy_lanes.inc"
// The shared lane-generic math, compiled for this target (see the .inc file's header).
#include "kernels/heightmap_lanes.inc"

// Cell index floor(gr) * cols + floor(gc) of in-grid lanes (garbage elsewhere, dropped later).
// The product is an exact integer below 2^22 in float; adding 2^23 leaves it in the low mantissa
// bits, so no float->int conversion (and its overflow fix-ups) is needed.
template <class DU, class VF>
HWY_INLINE hn::Vec<DU> CellIndex(DU du, VF gc, VF gr, VF cols_f) {
  const hn::RebindToFloat<DU> df;
  const auto f = hn::Floor(gr) * cols_f + hn::Floor(gc) + hn::Set(df, 8388608.0f);
  return hn::And(hn::BitCast(du, f), hn::Set(du, 0x007FFFFFu));
}

// The grid half of the per-point kernel on one vector of world points (x, y, z): range tests,
// cell index, ordered height, and compressed appends to `out` (masked lanes once more to the
// masked list). Shared by the depth and the point paths.
struct GridLanes {
  using DF = hn::ScalableTag<float>;
  using DU = hn::RebindToUnsigned<DF>;
  using DI = hn::RebindToSigned<DF>;
  using VF = hn::Vec<DF>;
  VF x_min, y_min, inv_cell, z_lo, z_hi, offset, cols_f, rows_f;
  explicit GridLanes(const kernels::HeightmapParams& p)
      : x_min(hn::Set(DF(), p.x_min)), y_min(hn::Set(DF(), p.y_min)),
        inv_cell(hn::Set(DF(), p.inv_cell)), z_lo(hn::Set(DF(), p.z_min)),
        z_hi(hn::Set(DF(), p.z_max)), offset(hn::Set(DF(), p.value_offset)),
        cols_f(hn::Set(DF(), static_cast<float>(p.cols))),
        rows_f(hn::Set(DF(), static_cast<float>(p.rows))) {}

  // `mask` points at this vector's mask bytes, or is null.
  HWY_INLINE void Append(VF x, VF y, VF z, hn::Mask<DF> valid, const std::uint8_t* mask,
                         CellLists* out, std::size_t& n, std::size_t& mn) const {
    const DF df;
    const DU du;
    const DI di;
    const hn::Rebind<std::uint8_t, DF> du8;
    const auto zero = hn::Zero(df);
    const auto gc = grid_coord(x, x_min, inv_cell);
    const auto gr = grid_coord(y, y_min, inv_cell);
    auto ok = hn::And(valid, hn::And(hn::Ge(z, z_lo), hn::Lt(z, z_hi)));
    ok = hn::And(ok, hn::And(hn::Ge(gc, zero), hn::Lt(gc, cols_f)));
    ok = hn::And(ok, hn::And(hn::Ge(gr, zero), hn::Lt(gr, rows_f)));
    if (hn::AllFalse(df, ok)) return;
    const auto cell = CellIndex(du, gc, gr, cols_f);
    const auto value = z - offset;
    const auto bits = hn::BitCast(du, hn::IfThenZeroElse(hn::Eq(value, zero), value));  // (-0: +0)
    const auto flip =
        hn::Or(hn::BitCast(du, hn::ShiftRight<31>(hn::BitCast(di, bits))), hn::Set(du, 0x80000000u));
    const auto ord = hn::Xor(bits, flip);  // kernels::ordered_bits, lane-wise
    const auto ok_u = hn::RebindMask(du, ok);
    // Compress in registers and store whole vectors (the arrays have a vector of slack): AVX-512's
    // compress-to-memory form is microcoded and slow on Intel cores.
    hn::StoreU(PkCompress(cell, ok_u), du, out->cell + n);
    hn::StoreU(PkCompress(ord, ok_u), du, out->ord + n);
    n += hn::CountTrue(du, ok_u);
    if (mask) {
      const auto mm = hn::And(ok_u, hn::Ne(hn::PromoteTo(du, hn::LoadU(du8, mask)), hn::Zero(du)));
      if (!hn::AllFalse(du, mm)) {
        hn::StoreU(PkCompress(cell, mm), du, out->mcell + mn);
        hn::StoreU(PkCompress(ord, mm), du, out->mord + mn);
        mn += hn::CountTrue(du, mm);
      }
    }
  }
};

// Appends to `out` the cells hit by one row of contiguous pixels [0, width). `row_term` holds
// ray_row_term(ray_y, R(i,1), R(i,2)) for i = 0..2. Pixels past the last full vector go through
// the scalar kernel, which performs the same operations.
template <bool kHasMask, typename DepthT>
void RowCellsImpl(const kernels::HeightmapParams& p, const float* HWY_RESTRICT ray_x,
                  const float* row_term, const DepthT* HWY_RESTRICT depth,
                  const std::uint8_t* HWY_RESTRICT mask, int v, int width, CellLists* out) {
  const hn::ScalableTag<float> df;
  const hn::RebindToSigned<decltype(df)> di;
  const hn::RebindToUnsigned<decltype(df)> du;
  const int N = static_cast<int>(hn::Lanes(df));

  const auto r0 = hn::Set(df, p.r[0]), r3 = hn::Set(df, p.r[3]), r6 = hn::Set(df, p.r[6]);
  const auto tx = hn::Set(df, row_term[0]), ty = hn::Set(df, row_term[1]),
             tz = hn::Set(df, row_term[2]);
  const auto t0 = hn::Set(df, p.t[0]), t1 = hn::Set(df, p.t[1]), t2 = hn::Set(df, p.t[2]);
  const auto zero = hn::Zero(df);
  const GridLanes grid(p);

  std::size_t n = out->n, mn = out->mn;
  int u = 0;
  for (; u + N <= width; u += N) {
    hn::Vec<decltype(df)> z;
    hn::Mask<decltype(df)> valid;
    if constexpr (sizeof(DepthT) == 2) {
      const hn::Rebind<std::uint16_t, decltype(df)> du16;
      const auto d = hn::PromoteTo(du, hn::LoadU(du16, depth + u));
      z = hn::ConvertTo(df, hn::BitCast(di, d)) * hn::Set(df, p.depth_scale);
      valid = hn::RebindMask(df, hn::And(hn::Ne(d, hn::Zero(du)), hn::Ne(d, hn::Set(du, 0xFFFFu))));
    } else {
      z = hn::LoadU(df, depth + u);
      valid = hn::And(hn::Gt(z, zero), hn::Lt(z, hn::Set(df, 3.402823466e+38f)));
    }
    const auto rx = hn::LoadU(df, ray_x + u);
    const auto x = world_coord(world_ray(rx, r0, tx), z, t0);
    const auto y = world_coord(world_ray(rx, r3, ty), z, t1);
    const auto zw = world_coord(world_ray(rx, r6, tz), z, t2);
    grid.Append(x, y, zw, valid, kHasMask ? mask + u : nullptr, out, n, mn);
  }
  for (; u < width; ++u) {
    const float z = sizeof(DepthT) == 2 ? kernels::depth_u16_to_m(
                                              static_cast<std::uint16_t>(depth[u]), p.depth_scale)
                                        : static_cast<float>(depth[u]);
    if (!kernels::depth_valid(z)) continue;
    float value;
    const std::int32_t cell = kernels::cell_of_pixel(p, u, v, z, &value);
    if (cell < 0) continue;
    out->cell[n] = static_cast<std::uint32_t>(cell);
    out->ord[n++] = kernels::ordered_bits(value);
    if (kHasMask && mask[u]) {
      out->mcell[mn] = static_cast<std::uint32_t>(cell);
      out->mord[mn++] = kernels::ordered_bits(value);
    }
  }
  out->n = n;
  out->mn = mn;
}

void RowCellsU16(const kernels::HeightmapParams& p, const float* ray_x, const float* row_term,
                 const std::uint16_t* depth, const std::uint8_t* mask, int v, int width,
                 CellLists* out) {
  if (mask)
    RowCellsImpl<true>(p, ray_x, row_term, depth, mask, v, width, out);
  else
    RowCellsImpl<false>(p, ray_x, row_term, depth, mask, v, width, out);
}
void RowCellsF32(const kernels::HeightmapParams& p, const float* ray_x, const float* row_term,
                 const float* depth, const std::uint8_t* mask, int v, int width, CellLists* out) {
  if (mask)
    RowCellsImpl<true>(p, ray_x, row_term, depth, mask, v, width, out);
  else
    RowCellsImpl<false>(p, ray_x, row_term, depth, mask, v, width, out);
}

// Appends to `out` the cells of n world points (x, y, z interleaved, stride 3).
void PointCells(const kernels::HeightmapParams& p, const float* HWY_RESTRICT xyz,
                const std::uint8_t* HWY_RESTRICT mask, std::size_t count, CellLists* out) {
  const hn::ScalableTag<float> df;
  const std::size_t N = hn::Lanes(df);
  const GridLanes grid(p);
  std::size_t n = out->n, mn = out->mn, i = 0;
  for (; i + N <= count; i += N) {
    hn::Vec<decltype(df)> x, y, z;
    hn::LoadInterleaved3(df, xyz + 3 * i, x, y, z);
    grid.Append(x, y, z, hn::FirstN(df, N), mask ? mask + i : nullptr, out, n, mn);
  }
  for (; i < count; ++i) {
    float value;
    const std::int32_t cell =
        kernels::cell_of_point(p, xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2], &value);
    if (cell < 0) continue;
    out->cell[n] = static_cast<std::uint32_t>(cell);
    out->ord[n++] = kernels::ordered_bits(value);
    if (mask && mask[i]) {
      out->mcell[mn] = static_cast<std::uint32_t>(cell);
      out->mord[mn++] = kernels::ordered_bits(value);
    }
  }
  out->n = n;
  out->mn = mn;
}

// Decodes one row of accumulators into height / mask / observed (contiguous outputs; masked,
// mask and observed may be null). Same result as kernels::finalize_cell per cell.
void FinalizeRow(const std::uint32_t* HWY_RESTRICT hmax, const std::uint32_t* HWY_RESTRICT mmax,
                 std::size_t n, float* HWY_RESTRICT height, std::uint8_t* HWY_RESTRICT mask,
                 std::uint8_t* HWY_RESTRICT observed) {
  const hn::ScalableTag<std::uint32_t> du;
  const hn::RebindToFloat<decltype(du)> df;
  const hn::RebindToSigned<decltype(du)> di;
  const hn::Rebind<std::uint8_t, decltype(du)> d8;
  const std::size_t N = hn::Lanes(du);
  const auto one = hn::Set(du, 1u);
  std::size_t i = 0;
  for (; i + N <= n; i += N) {
    const auto o = hn::LoadU(du, hmax + i);
    const auto seen = hn::Ne(o, hn::Zero(du));
    // Inverse of ordered_bits: top bit set -> clear it; clear -> flip all bits.
    const auto flip = hn::Or(hn::Not(hn::BitCast(du, hn::ShiftRight<31>(hn::BitCast(di, o)))),
                             hn::Set(du, 0x80000000u));
    hn::StoreU(hn::IfThenElseZero(hn::RebindMask(df, seen), hn::BitCast(df, hn::Xor(o, flip))), df,
               height + i);
    if (mask) {
      const auto m =
          mmax ? hn::IfThenElseZero(hn::And(seen, hn::Eq(hn::LoadU(du, mmax + i), o)), one)
               : hn::Zero(du);
      hn::StoreU(hn::DemoteTo(d8, hn::BitCast(di, m)), d8, mask + i);
    }
    if (observed)
      hn::StoreU(hn::DemoteTo(d8, hn::BitCast(di, hn::IfThenElseZero(seen, one))), d8,
                 observed + i);
  }
  for (; i < n; ++i) {
    float h;
    std::uint8_t m, o;
    kernels::finalize_cell(hmax[i], mmax ? mmax[i] : 0u, &h, &m, &o);
    height[i] = h;
    if (mask) mask[i] = m;
    if (observed) observed[i] = o;
  }
}

// grid[i] = max(grid[i], other[i]) over n accumulators.
void MaxInto(std::uint32_t* HWY_RESTRICT grid, const std::uint32_t* HWY_RESTRICT other,
             std::size_t n) {
  const hn::ScalableTag<std::uint32_t> d;
  const std::size_t N = hn::Lanes(d);
  std::size_t i = 0;
  for (; i + N <= n; i += N)
    hn::StoreU(hn::Max(hn::LoadU(d, grid + i), hn::LoadU(d, other + i)), d, grid + i);
  for (; i < n; ++i) grid[i] = kernels::fold_max(grid[i], other[i]);
}

}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
#include <algorithm>
#include <memory>
#include <mutex>

#include "backends/cpu/heightmap_cpu.hpp"
#include "backends/cpu/parallel_for.hpp"

namespace pilekit {
namespace cpu {

HWY_EXPORT(RowCellsU16);
HWY_EXPORT(RowCellsF32);
HWY_EXPORT(PointCells);
HWY_EXPORT(MaxInto);
HWY_EXPORT(FinalizeRow);

namespace {

// Scatter of the cell lists into a chunk's private accumulators: the one unvectorisable step.
// (Folding runs of equal cells in a register first was measured slower here: its branch
// mispredicts cost more than the store-forwarding chains it removes.)
inline void scatter_max(std::uint32_t* acc, const std::uint32_t* cell, const std::uint32_t* ord,
                        std::size_t n) {
  for (std::size_t k = 0; k < n; ++k) acc[cell[k]] = kernels::fold_max(acc[cell[k]], ord[k]);
}

// Working arrays for one chunk: cell lists with room for `capacity` points.
struct ListBuffers {
  explicit ListBuffers(std::size_t capacity) : storage(4 * (capacity + 64)), cap(capacity + 64) {}
  CellLists lists() {
    return {storage.data(),           storage.data() + cap,     0,
            storage.data() + 2 * cap, storage.data() + 3 * cap, 0};
  }
  std::vector<std::uint32_t> storage;
  std::size_t cap;
};

void scatter_lists(const CellLists& l, std::uint32_t* hmax, std::uint32_t* mmax) {
  scatter_max(hmax, l.cell, l.ord, l.n);
  scatter_max(mmax, l.mcell, l.mord, l.mn);
}

// Per-chunk accumulators (all-points max and masked-points max, `cells` each). Kept in a pool and
// reused across calls so the hot path takes no page faults. A pool rather than thread_local
// storage: under oneTBB a thread waiting inside one call may run another call's task (nested
// parallelism), and the two must never share accumulators.
struct Accumulators {
  std::vector<std::uint32_t> storage;
  std::size_t cells = 0;
  std::uint32_t* hmax(int c) { return storage.data() + 2 * c * cells; }
  std::uint32_t* mmax(int c) { return storage.data() + (2 * c + 1) * cells; }
};

class AccumulatorLease {
 public:
  AccumulatorLease(int chunks, std::size_t cells) {
    {
      std::lock_guard<std::mutex> lock(pool_mutex());
      if (!pool().empty()) {
        acc_ = std::move(pool().back());
        pool().pop_back();
      }
    }
    if (!acc_) acc_ = std::make_unique<Accumulators>();
    if (acc_->storage.size() < 2 * chunks * cells) acc_->storage.resize(2 * chunks * cells);
    acc_->cells = cells;
  }
  ~AccumulatorLease() {
    std::lock_guard<std::mutex> lock(pool_mutex());
    if (pool().size() < 8) pool().push_back(std::move(acc_));  // keep a few; free the rest
  }
  AccumulatorLease(const AccumulatorLease&) = delete;
  AccumulatorLease& operator=(const AccumulatorLease&) = delete;
  Accumulators& get() { return *acc_; }

 private:
  static std::mutex& pool_mutex() {
    static std::mutex m;
    return m;
  }
  static std::vector<std::unique_ptr<Accumulators>>& pool() {
    static std::vector<std::unique_ptr<Accumulators>> p;
    return p;
  }
  std::unique_ptr<Accumulators> acc_;
};

// Fewer private grids when the grid is large relative to the input: merging and zeroing a grid
// must stay cheaper than the points it absorbs.
int choose_chunks(std::int64_t items, std::size_t cells) {
  const std::int64_t by_work = items / static_cast<std::int64_t>(4 * cells) + 1;
  return static_cast<int>(
      std::max<std::int64_t>(1, std::min<std::int64_t>(thread_count(), by_work)));
}

// Merges the chunks' accumulators (cell-wise max) and writes the outputs, rows over the threads.
void merge_and_finalize(Accumulators& a, int chunks, bool masked, const kernels::HeightmapParams& p,
                        const HeightmapOutput& out) {
  parallel_chunks(
      p.rows, std::min(thread_count(), p.rows), [&](int, std::int64_t rb, std::int64_t re) {
        for (std::int64_t r = rb; r < re; ++r) {
          std::uint32_t* hrow = a.hmax(0) + r * p.cols;
          std::uint32_t* mrow = masked ? a.mmax(0) + r * p.cols : nullptr;
          for (int c = 1; c < chunks; ++c) {
            HWY_DYNAMIC_DISPATCH(MaxInto)(hrow, a.hmax(c) + r * p.cols, p.cols);
            if (masked) HWY_DYNAMIC_DISPATCH(MaxInto)(mrow, a.mmax(c) + r * p.cols, p.cols);
          }
          float* h = out.height.data + r * out.height.strides[0];
          std::uint8_t* m = out.mask.data ? out.mask.data + r * out.mask.strides[0] : nullptr;
          std::uint8_t* o =
              out.observed.data ? out.observed.data + r * out.observed.strides[0] : nullptr;
          const bool contiguous = out.height.strides[1] == 1 && (!m || out.mask.strides[1] == 1) &&
                                  (!o || out.observed.strides[1] == 1);
          if (contiguous) {
            HWY_DYNAMIC_DISPATCH(FinalizeRow)(hrow, mrow, p.cols, h, m, o);
            continue;
          }
          for (std::int32_t c = 0; c < p.cols; ++c) {
            float hv;
            std::uint8_t mv, ov;
            kernels::finalize_cell(hrow[c], mrow ? mrow[c] : 0u, &hv, &mv, &ov);
            h[c * out.height.strides[1]] = hv;
            if (m) m[c * out.mask.strides[1]] = mv;
            if (o) o[c * out.observed.strides[1]] = ov;
          }
        }
      });
}

}  // namespace

void heightmap_from_depth(const std::vector<DepthFrame>& frames,
                          const std::vector<kernels::HeightmapParams>& params,
                          const HeightmapOutput& out) {
  const kernels::HeightmapParams& p0 = params.front();
  const std::size_t cells = static_cast<std::size_t>(p0.rows) * p0.cols;
  std::int64_t total_rows = 0, pixels = 0, max_width = 0;
  for (const DepthFrame& f : frames) {
    total_rows += f.depth.rows();
    pixels += f.depth.rows() * f.depth.cols();
    max_width = std::max(max_width, f.depth.cols());
  }
  const int chunks = choose_chunks(pixels, cells);
  AccumulatorLease lease(chunks, cells);
  Accumulators& acc = lease.get();
  bool masked = false;
  for (const DepthFrame& f : frames) masked = masked || f.mask.data;

  // Rays of every column, per frame (the same ray_coord the scalar kernel evaluates per pixel).
  std::vector<std::vector<float>> ray_x(frames.size());
  for (std::size_t i = 0; i < frames.size(); ++i) {
    ray_x[i].resize(static_cast<std::size_t>(frames[i].depth.cols()));
    for (std::size_t u = 0; u < ray_x[i].size(); ++u)
      ray_x[i][u] = kernels::ray_coord(static_cast<float>(u), params[i].cx, params[i].fx);
  }

  // All rows of all frames form one index space, split into fixed chunks.
  parallel_chunks(total_rows, chunks, [&](int c, std::int64_t begin, std::int64_t end) {
    std::uint32_t* hmax = acc.hmax(c);
    std::uint32_t* mmax = acc.mmax(c);
    std::memset(hmax, 0, cells * sizeof(std::uint32_t));
    if (masked) std::memset(mmax, 0, cells * sizeof(std::uint32_t));
    ListBuffers buf(static_cast<std::size_t>(max_width));
    std::vector<std::uint16_t> row_u16;
    std::vector<float> row_f32;
    std::vector<std::uint8_t> row_mask;
    std::int64_t first = 0;
    for (std::size_t i = 0; i < frames.size(); ++i) {
      const DepthFrame& f = frames[i];
      const kernels::HeightmapParams& p = params[i];
      const std::int64_t rows = f.depth.rows(), width = f.depth.cols();
      const std::int64_t vb = std::max<std::int64_t>(begin - first, 0),
                         ve = std::min<std::int64_t>(end - first, rows);
      for (std::int64_t v = vb; v < ve; ++v) {
        const float ry = kernels::ray_coord(static_cast<float>(v), p.cy, p.fy);
        const float row_term[3] = {kernels::ray_row_term(ry, p.r[1], p.r[2]),
                                   kernels::ray_row_term(ry, p.r[4], p.r[5]),
                                   kernels::ray_row_term(ry, p.r[7], p.r[8])};
        const std::uint8_t* mrow = nullptr;
        if (f.mask.data) {
          mrow = f.mask.data + v * f.mask.strides[0];
          if (f.mask.strides[1] != 1) {  // gather a strided mask row into a contiguous one
            row_mask.resize(static_cast<std::size_t>(width));
            for (std::int64_t u = 0; u < width; ++u)
              row_mask[u] = f.mask.data[v * f.mask.strides[0] + u * f.mask.strides[1]];
            mrow = row_mask.data();
          }
        }
        CellLists lists = buf.lists();
        if (f.depth.u16.data) {
          const ImageView<const std::uint16_t>& d = f.depth.u16;
          const std::uint16_t* drow = d.data + v * d.strides[0];
          if (d.strides[1] != 1) {
            row_u16.resize(static_cast<std::size_t>(width));
            for (std::int64_t u = 0; u < width; ++u)
              row_u16[u] = d.data[v * d.strides[0] + u * d.strides[1]];
            drow = row_u16.data();
          }
          HWY_DYNAMIC_DISPATCH(RowCellsU16)
          (p, ray_x[i].data(), row_term, drow, mrow, static_cast<int>(v), static_cast<int>(width),
           &lists);
        } else {
          const ImageView<const float>& d = f.depth.f32;
          const float* drow = d.data + v * d.strides[0];
          if (d.strides[1] != 1) {
            row_f32.resize(static_cast<std::size_t>(width));
            for (std::int64_t u = 0; u < width; ++u)
              row_f32[u] = d.data[v * d.strides[0] + u * d.strides[1]];
            drow = row_f32.data();
          }
          HWY_DYNAMIC_DISPATCH(RowCellsF32)
          (p, ray_x[i].data(), row_term, drow, mrow, static_cast<int>(v), static_cast<int>(width),
           &lists);
        }
        scatter_lists(lists, hmax, mmax);
      }
      first += rows;
    }
  });
  merge_and_finalize(acc, chunks, masked, p0, out);
}

void heightmap_from_points(PointsView<const float> points, ArrayView<const std::uint8_t> mask,
                           const kernels::HeightmapParams& p, const HeightmapOutput& out) {
  const std::size_t cells = static_cast<std::size_t>(p.rows) * p.cols;
  const std::int64_t n = points.shape[0];
  const int chunks = choose_chunks(n, cells);
  AccumulatorLease lease(chunks, cells);
  Accumulators& acc = lease.get();
  const bool masked = mask.data != nullptr;
  constexpr std::int64_t kBlock = 4096;  // points gathered into a contiguous xyz block at a time
  parallel_chunks(n, chunks, [&](int c, std::int64_t begin, std::int64_t end) {
    std::uint32_t* hmax = acc.hmax(c);
    std::uint32_t* mmax = acc.mmax(c);
    std::memset(hmax, 0, cells * sizeof(std::uint32_t));
    if (masked) std::memset(mmax, 0, cells * sizeof(std::uint32_t));
    std::vector<float> xyz(3 * kBlock);
    std::vector<std::uint8_t> m(kBlock);
    ListBuffers buf(kBlock);
    for (std::int64_t b = begin; b < end; b += kBlock) {
      const std::int64_t e = std::min(end, b + kBlock);
      const float* src = points.data + b * points.strides[0];
      const float* block = src;
      if (!(points.strides[0] == 3 && points.strides[1] == 1)) {
        for (std::int64_t i = b; i < e; ++i)
          for (int k = 0; k < 3; ++k)
            xyz[3 * (i - b) + k] = points.data[i * points.strides[0] + k * points.strides[1]];
        block = xyz.data();
      }
      const std::uint8_t* mb = nullptr;
      if (mask.data) {
        for (std::int64_t i = b; i < e; ++i) m[i - b] = mask.data[i * mask.strides[0]];
        mb = m.data();
      }
      CellLists lists = buf.lists();
      HWY_DYNAMIC_DISPATCH(PointCells)(p, block, mb, static_cast<std::size_t>(e - b), &lists);
      scatter_lists(lists, hmax, mmax);
    }
  });
  merge_and_finalize(acc, chunks, masked, p, out);
}

kernels::DifferenceSums heightmap_difference(ImageView<const float> before,
                                             ImageView<const float> after,
                                             ImageView<const std::uint8_t> ex_before,
                                             ImageView<const std::uint8_t> ex_after,
                                             float threshold,
                                             ImageView<std::uint8_t> changed_mask) {
  // 16k cells: one thread, in a fixed order, so the double sum matches the CUDA backend's.
  kernels::DifferenceSums sums;
  for (std::int64_t v = 0; v < before.shape[0]; ++v) {
    for (std::int64_t u = 0; u < before.shape[1]; ++u) {
      const bool excluded =
          (ex_before.data && ex_before.data[v * ex_before.strides[0] + u * ex_before.strides[1]]) ||
          (ex_after.data && ex_after.data[v * ex_after.strides[0] + u * ex_after.strides[1]]);
      int state;
      const float adh = kernels::difference_cell(
          before.data[v * before.strides[0] + u * before.strides[1]],
          after.data[v * after.strides[0] + u * after.strides[1]], excluded, threshold, &state);
      sums.add(state, adh);
      if (changed_mask.data)
        changed_mask.data[v * changed_mask.strides[0] + u * changed_mask.strides[1]] = state == 2;
    }
  }
  return sums;
}

}  // namespace cpu
}  // namespace pilekit
#endif  // HWY_ONCE
