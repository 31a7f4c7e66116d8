// Instance mask rendering with SIMD lanes = pixels (Highway, runtime dispatch), the way
// occupancy_carve_cpu.cpp carves rays: each lane runs kernels::OccDda's stepping (same float
// operations, same axis choice, same stopping rule) on its own pixel's clipped ray, tests each
// voxel it reaches with two gathers (block index from the window table, then the log-odds), and
// takes the chunk's next pixel when its ray ends (an occupied voxel found, or the walk done). A
// pixel's setup (back-projection, clipping, OccDda::init, the start voxel) and the rare end-voxel
// check after a walk runs out of budget stay scalar, with the scalar loop's own functions. Each
// pixel gets the scalar walk's bit: render_mask_rows_scalar is the reference and the HWY_SCALAR
// path.

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/instance_render_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <cstdint>

#include "backends/cpu/instance_cpu.hpp"
#include "kernels/occupancy.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;
#include "backends/cpu/occ_dda_lanes.inc"

namespace {
constexpr int kMaxLanes = 16;
}  // namespace

void RenderMaskRows(const MaskRender& r, const BlockWindow& win, std::int64_t row_begin,
                    std::int64_t row_end) {
#if HWY_TARGET == HWY_SCALAR
  (void)win;
  render_mask_rows_scalar(r, row_begin, row_end);
#else
  constexpr int S = kernels::kOccBlockShift, E = kernels::kOccBlockEdge - 1;
  const hn::CappedTag<float, kMaxLanes> df;
  const hn::RebindToSigned<decltype(df)> di;
  using VF = hn::Vec<decltype(df)>;
  using VI = hn::Vec<decltype(di)>;
  using MI = hn::Mask<decltype(di)>;
  const int N = static_cast<int>(hn::Lanes(df));
  const OccupancyStore& s = *r.s;
  const float* L = s.log_odds.data();
  const float occ = s.occupied_log_odds;
  const int cols = r.cam.cols;

  // Whether voxel (x, y, z) is occupied, through the window (outside it there is no block).
  auto occupied = [&](int x, int y, int z) {
    const int rx = (x >> S) - win.lo[0], ry = (y >> S) - win.lo[1], rz = (z >> S) - win.lo[2];
    if (rx < 0 || ry < 0 || rz < 0 || rx >= win.n[0] || ry >= win.n[1] || rz >= win.n[2])
      return false;
    const int cell = (rx * win.n[1] + ry) * win.n[2] + rz;
    const int b = win.table[cell];
    return b >= 0 && L[b * kernels::kOccBlockVoxels + kernels::occ_voxel_offset(x, y, z)] > occ;
  };

  // Lane state (SoA), zeroed: idle lanes step on defined values. budget <= 0: the lane's walk is
  // over (or it has no pixel, pix < 0).
  alignas(64) float tx[kMaxLanes] = {}, ty[kMaxLanes] = {}, tz[kMaxLanes] = {}, dx[kMaxLanes] = {},
                    dy[kMaxLanes] = {}, dz[kMaxLanes] = {};
  alignas(64) std::int32_t kx[kMaxLanes] = {}, ky[kMaxLanes] = {}, kz[kMaxLanes] = {},
                           ex[kMaxLanes] = {}, ey[kMaxLanes] = {}, ez[kMaxLanes] = {},
                           sx[kMaxLanes] = {}, sy[kMaxLanes] = {}, sz[kMaxLanes] = {},
                           budget[kMaxLanes] = {}, found[kMaxLanes] = {}, spent[kMaxLanes] = {};
  std::int64_t pix[kMaxLanes];
  for (int l = 0; l < N; ++l) {
    budget[l] = 0;
    found[l] = 0;
    spent[l] = 0;
    pix[l] = -1;
  }
  auto lanes_of = [&](MI m) {
    std::uint8_t b[8] = {0};
    hn::StoreMaskBits(di, m, b);
    return static_cast<std::uint32_t>(b[0]) | (static_cast<std::uint32_t>(b[1]) << 8);
  };
  // The chunk's pixels, row by row: the next one is (nu, nv).
  int nu = r.u0, nv = r.v0 + static_cast<int>(row_begin) * r.stride;
  const int v_end = r.v0 + static_cast<int>(row_end) * r.stride;
  // Ends lane l's pixel: an occupied voxel on its walk, or (a walk ended by its budget, as
  // OccDda::next ends it before the stopping rule does) an occupied end voxel, sets its bit.
  auto finish = [&](int l) {
    if (pix[l] < 0) return;
    if (found[l] != 0 || (spent[l] != 0 && occupied(ex[l], ey[l], ez[l]))) r.out[pix[l]] = 1;
    pix[l] = -1;
  };
  // Gives lane l the next pixel whose walk has a step to take (pixels decided by their start
  // voxel, or with no step, are done here); false when the chunk has none left.
  auto refill = [&](int l) {
    while (nv < v_end) {
      const int u = nu, v = nv;
      nu += r.stride;
      if (nu > r.u1) nu = r.u0, nv += r.stride;
      float a[3], b[3];
      if (!mask_ray(r, u, v, a, b)) continue;
      kernels::OccDda d;
      d.init(a, b);
      const std::int64_t px = static_cast<std::int64_t>(v) * cols + u;
      if (d.pending && occupied(d.kx, d.ky, d.kz)) {
        r.out[px] = 1;
        continue;
      }
      if (d.budget <= 0) {  // start voxel = end voxel: only the end check
        if (occupied(d.ex, d.ey, d.ez)) r.out[px] = 1;
        continue;
      }
      kx[l] = d.kx, ky[l] = d.ky, kz[l] = d.kz;
      ex[l] = d.ex, ey[l] = d.ey, ez[l] = d.ez;
      sx[l] = d.sx, sy[l] = d.sy, sz[l] = d.sz;
      tx[l] = d.tx, ty[l] = d.ty, tz[l] = d.tz;
      dx[l] = d.dx, dy[l] = d.dy, dz[l] = d.dz;
      budget[l] = d.budget;
      found[l] = 0;
      spent[l] = 0;
      pix[l] = px;
      return true;
    }
    return false;
  };
  for (int l = 0; l < N; ++l) refill(l);

  const VI zero = hn::Zero(di), one = hn::Set(di, 1), m1 = hn::Set(di, -1), e7 = hn::Set(di, E);
  const VF f1 = hn::Set(df, 1.0f), vocc = hn::Set(df, occ);
  const VI wx0 = hn::Set(di, win.lo[0]), wy0 = hn::Set(di, win.lo[1]), wz0 = hn::Set(di, win.lo[2]);
  const VI wnx = hn::Set(di, win.n[0]), wny = hn::Set(di, win.n[1]), wnz = hn::Set(di, win.n[2]);
  VF vtx = hn::Load(df, tx), vty = hn::Load(df, ty), vtz = hn::Load(df, tz);
  VF vdx = hn::Load(df, dx), vdy = hn::Load(df, dy), vdz = hn::Load(df, dz);
  VI vkx = hn::Load(di, kx), vky = hn::Load(di, ky), vkz = hn::Load(di, kz);
  VI vex = hn::Load(di, ex), vey = hn::Load(di, ey), vez = hn::Load(di, ez);
  VI vsx = hn::Load(di, sx), vsy = hn::Load(di, sy), vsz = hn::Load(di, sz);
  VI vb = hn::Load(di, budget), vfound = hn::Load(di, found), vspent = hn::Load(di, spent);
  bool ended = true;  // some lane's walk has ended (or none has started)
  std::uint32_t step = 0;
  MI live = hn::FirstN(di, 0);  // the lanes that had a walk after the last service
  for (;;) {
    MI active = hn::Gt(vb, zero);
    if (ended) {
      // Some lanes are done: write their bits and give them the chunk's next pixels.
      hn::Store(vtx, df, tx), hn::Store(vty, df, ty), hn::Store(vtz, df, tz);
      hn::Store(vdx, df, dx), hn::Store(vdy, df, dy), hn::Store(vdz, df, dz);
      hn::Store(vkx, di, kx), hn::Store(vky, di, ky), hn::Store(vkz, di, kz);
      hn::Store(vex, di, ex), hn::Store(vey, di, ey), hn::Store(vez, di, ez);
      hn::Store(vsx, di, sx), hn::Store(vsy, di, sy), hn::Store(vsz, di, sz);
      hn::Store(vb, di, budget), hn::Store(vfound, di, found), hn::Store(vspent, di, spent);
      for (std::uint32_t f = lanes_of(hn::Not(active)); f != 0; f &= f - 1) {
        const int l = __builtin_ctz(f);
        finish(l);
        if (nv < v_end) refill(l);
      }
      vtx = hn::Load(df, tx), vty = hn::Load(df, ty), vtz = hn::Load(df, tz);
      vdx = hn::Load(df, dx), vdy = hn::Load(df, dy), vdz = hn::Load(df, dz);
      vkx = hn::Load(di, kx), vky = hn::Load(di, ky), vkz = hn::Load(di, kz);
      vex = hn::Load(di, ex), vey = hn::Load(di, ey), vez = hn::Load(di, ez);
      vsx = hn::Load(di, sx), vsy = hn::Load(di, sy), vsz = hn::Load(di, sz);
      vb = hn::Load(di, budget), vfound = hn::Load(di, found), vspent = hn::Load(di, spent);
      active = hn::Gt(vb, zero);
      if (hn::AllFalse(di, active)) break;
      live = active;
      ended = false;
    }
    vb = hn::Sub(vb, one);
    const MI stop = OccDdaStepLanes(di, vtx, vty, vtz, vdx, vdy, vdz, vkx, vky, vkz, vsx, vsy,
                                     vsz, vex, vey, vez, f1);  // occ_dda_lanes.inc
    // The voxel to test: the step's voxel, or, when the walk stops here, the end voxel (the
    // scalar loop's check after its walk; at the end voxel the two are the same).
    const VI cx = hn::IfThenElse(stop, vex, vkx), cy = hn::IfThenElse(stop, vey, vky),
             cz = hn::IfThenElse(stop, vez, vkz);
    const VI rx = hn::Sub(hn::ShiftRight<S>(cx), wx0), ry = hn::Sub(hn::ShiftRight<S>(cy), wy0),
             rz = hn::Sub(hn::ShiftRight<S>(cz), wz0);
    const MI in = hn::And(
        hn::And(hn::And(hn::Gt(rx, m1), hn::Lt(rx, wnx)), hn::And(hn::Gt(ry, m1), hn::Lt(ry, wny))),
        hn::And(hn::Gt(rz, m1), hn::Lt(rz, wnz)));
    const VI cell = hn::Add((hn::Add(rx * wny, ry)) * wnz, rz);
    const VI blk =
        hn::IfThenElse(in, hn::GatherIndex(di, win.table, hn::IfThenElseZero(in, cell)), m1);
    const VI off =
        hn::Or(hn::Or(hn::ShiftLeft<2 * S>(hn::And(cx, e7)), hn::ShiftLeft<S>(hn::And(cy, e7))),
               hn::And(cz, e7));
    const MI valid = hn::And(active, hn::Gt(blk, m1));
    const VI vidx = hn::IfThenElseZero(valid, hn::Or(hn::ShiftLeft<3 * S>(blk), off));
    const VF l = hn::GatherIndex(df, L, vidx);
    const MI hit = hn::And(valid, hn::RebindMask(di, hn::Gt(l, vocc)));  // NaN compares false
    // A walk that stepped but ran out of budget still has the end check to do (in finish).
    const MI out_of_budget = hn::AndNot(hn::Or(stop, hit), hn::And(active, hn::Eq(vb, zero)));
    vfound = hn::IfThenElse(hit, m1, vfound);
    vspent = hn::IfThenElse(out_of_budget, m1, vspent);
    vb = hn::IfThenElse(hn::Or(stop, hit), zero, vb);
    // Lanes stop only here: after a refill every lane has a walk unless the chunk has no pixel
    // left, so the lanes need service only when one of those live after the last service has
    // ended. Checked every fourth step: a branch on every step's gather result stalls the walk,
    // and an ended lane only idles (its budget is <= 0, so it changes nothing) until the check.
    if ((++step & 3) == 0) ended = !hn::AllFalse(di, hn::AndNot(hn::Gt(vb, zero), live));
  }
#endif
}

}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
namespace pilekit {
namespace cpu {

HWY_EXPORT(RenderMaskRows);

void render_mask_rows(const MaskRender& r, const BlockWindow& win, std::int64_t row_begin,
                      std::int64_t row_end) {
  HWY_DYNAMIC_DISPATCH(RenderMaskRows)(r, win, row_begin, row_end);
}

}  // namespace cpu
}  // namespace pilekit
#endif
