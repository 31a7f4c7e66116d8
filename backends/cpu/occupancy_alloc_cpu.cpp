// The coarse block walks of the sparse allocation pass (allocate_for_rays) with SIMD lanes = rays
// (Highway, runtime dispatch). Each lane runs kernels::OccDda's stepping over blocks (same float
// operations, same axis choice, same stopping rule, as CarveRays does over voxels), drops the
// blocks the store already has (a gather from the window table over the rays' blocks: the
// collector would drop them too) and, with a first-listed table, the blocks an earlier ray
// already listed, and scatters the others into its ray's own slots; the rays' lists then go to
// the block collector in ray order. Over the chunks merged in order, each new block is thus
// first added at the place in the sequence where the scalar loop (the HWY_SCALAR path here)
// first adds it, so the merged new blocks (first-added order, merge_new_blocks) are the same set
// in the same order.

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/occupancy_alloc_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <algorithm>
#include <cstdint>
#include <vector>

#include "backends/cpu/occupancy_cpu.hpp"
#include "kernels/occupancy.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;
#include "backends/cpu/occ_dda_lanes.inc"

namespace {
constexpr int kMaxLanes = 16;
constexpr std::int64_t kBatch = 256;  // rays whose lists are held at once
}  // namespace

void CollectRayBlocks(const OccupancyStore& s, const BlockWindow& win, const float c0[3],
                      const float* q1, float inv_edge, std::int64_t begin, std::int64_t end,
                      BlockCollector& col, std::int32_t* first) {
#if HWY_TARGET == HWY_SCALAR
  (void)win;
  (void)first;
  for (std::int64_t i = begin; i < end; ++i) {
    const float* p = q1 + 3 * i;
    const float c1[3] = {p[0] * inv_edge, p[1] * inv_edge, p[2] * inv_edge};
    col.add(s, kernels::occ_floor(c1[0]), kernels::occ_floor(c1[1]), kernels::occ_floor(c1[2]));
    kernels::OccDda dda;
    dda.init(c0, c1);
    int k[3];
    while (dda.next(k)) col.add(s, k[0], k[1], k[2]);
  }
#else
  const hn::CappedTag<float, kMaxLanes> df;
  const hn::RebindToSigned<decltype(df)> di;
  using VF = hn::Vec<decltype(df)>;
  using VI = hn::Vec<decltype(di)>;
  using MI = hn::Mask<decltype(di)>;
  const int N = static_cast<int>(hn::Lanes(df));
  // Per ray of a batch: its walk's state after init, its first slot and its end.
  std::vector<kernels::OccDda> ray(kBatch);
  std::vector<std::int32_t> start(kBatch), stop_at(kBatch);
  std::vector<std::int32_t> slots;
  // Lane state in registers (OccDdaSetLane fills a lane); each lane's ray and list position.
  alignas(64) std::int32_t pos[kMaxLanes] = {}, lane_ray[kMaxLanes] = {};
  const VI zero = hn::Zero(di), one = hn::Set(di, 1), three = hn::Set(di, 3);
  const VI lane = hn::Iota(di, 0);
  VF vtx = hn::Zero(df), vty = vtx, vtz = vtx, vdx = vtx, vdy = vtx, vdz = vtx;
  VI vkx = zero, vky = zero, vkz = zero, vex = zero, vey = zero, vez = zero;
  VI vsx = zero, vsy = zero, vsz = zero, vb = zero, vpos = zero;
  VI vray = zero;  // each lane's ray (its index in q1)
  // Whether block (x, y, z) is in the store, by the window (false outside it: then add decides).
  auto known = [&](int x, int y, int z) {
    const int rx = x - win.lo[0], ry = y - win.lo[1], rz = z - win.lo[2];
    return rx >= 0 && ry >= 0 && rz >= 0 && rx < win.n[0] && ry < win.n[1] && rz < win.n[2] &&
           win.table[(rx * win.n[1] + ry) * win.n[2] + rz] >= 0;
  };
  auto lanes_of = [&](MI m) {
    std::uint8_t b[8] = {0};
    hn::StoreMaskBits(di, m, b);
    return static_cast<std::uint32_t>(b[0]) | (static_cast<std::uint32_t>(b[1]) << 8);
  };
  for (std::int64_t b0 = begin; b0 < end; b0 += kBatch) {
    const int nr = static_cast<int>(std::min(kBatch, end - b0));
    // Scalar part: each ray's end block and start block (unless known) in its first slots, and
    // room for the blocks of its steps (at most its budget).
    std::int32_t total = 0;
    for (int j = 0; j < nr; ++j) {
      const float* p = q1 + 3 * (b0 + j);
      const float c1[3] = {p[0] * inv_edge, p[1] * inv_edge, p[2] * inv_edge};
      kernels::OccDda& d = ray[j];
      d.init(c0, c1);
      start[j] = total;
      total += 2 + (d.pending ? d.budget : 0);
    }
    slots.resize(3 * (static_cast<std::size_t>(total) + 1));  // + 1: where idle lanes write
    std::int32_t* out = slots.data();
    for (int j = 0; j < nr; ++j) {
      const kernels::OccDda& d = ray[j];
      std::int32_t* o = out + 3 * start[j];
      if (!known(d.ex, d.ey, d.ez)) o[0] = d.ex, o[1] = d.ey, o[2] = d.ez, o += 3;
      if (d.pending && !known(d.kx, d.ky, d.kz)) o[0] = d.kx, o[1] = d.ky, o[2] = d.kz, o += 3;
      stop_at[j] = static_cast<std::int32_t>((o - out) / 3);
    }
    // Lanes: the rays' walks.
    int next = 0;
    auto refill = [&](int l) {
      const MI ml = hn::Eq(lane, hn::Set(di, l));
      while (next < nr) {
        const int j = next++;
        const kernels::OccDda& d = ray[j];
        if (!d.pending || d.budget <= 0) continue;
        OccDdaSetLane(di, ml, d, vtx, vty, vtz, vdx, vdy, vdz, vkx, vky, vkz, vex, vey, vez, vsx,
                      vsy, vsz, vb);
        vpos = hn::IfThenElse(ml, hn::Set(di, stop_at[j]), vpos);
        vray = hn::IfThenElse(ml, hn::Set(di, static_cast<std::int32_t>(b0 + j)), vray);
        lane_ray[l] = j;
        return true;
      }
      vb = hn::IfThenElse(ml, zero, vb);
      lane_ray[l] = -1;
      return false;
    };
    for (int l = 0; l < N; ++l) refill(l);
    const VI idle = hn::Set(di, 3 * total);
    const VF f1 = hn::Set(df, 1.0f);
    const VI m1 = hn::Set(di, -1);
    const VI wx0 = hn::Set(di, win.lo[0]), wy0 = hn::Set(di, win.lo[1]),
             wz0 = hn::Set(di, win.lo[2]);
    const VI wnx = hn::Set(di, win.n[0]), wny = hn::Set(di, win.n[1]), wnz = hn::Set(di, win.n[2]);
    const VI vcells = hn::Set(di, win.n[0] * win.n[1] * win.n[2]);  // first's spare entry
    bool ended = false;
    for (;;) {
      MI active = hn::Gt(vb, zero);
      if (ended) {
        // Some walks are over: note where their lists end, give the lanes the next rays.
        hn::Store(vpos, di, pos);  // (lane reads below; a vector store forwards to them)
        for (std::uint32_t f = lanes_of(hn::Not(active)); f != 0; f &= f - 1) {
          const int l = __builtin_ctz(f);
          if (lane_ray[l] >= 0) stop_at[lane_ray[l]] = pos[l];
          lane_ray[l] = -1;
          if (next < nr) refill(l);
        }
        active = hn::Gt(vb, zero);
      }
      if (hn::AllFalse(di, active)) break;
      vb = hn::Sub(vb, one);
      const MI stop = OccDdaStepLanes(di, vtx, vty, vtz, vdx, vdy, vdz, vkx, vky, vkz, vsx, vsy,
                                      vsz, vex, vey, vez, f1);  // occ_dda_lanes.inc
      vb = hn::IfThenElse(stop, zero, vb);
      // The step's block goes to the ray's list unless the store has it.
      const VI rx = hn::Sub(vkx, wx0), ry = hn::Sub(vky, wy0), rz = hn::Sub(vkz, wz0);
      const MI in = hn::And(hn::And(hn::And(hn::Gt(rx, m1), hn::Lt(rx, wnx)),
                                    hn::And(hn::Gt(ry, m1), hn::Lt(ry, wny))),
                            hn::And(hn::Gt(rz, m1), hn::Lt(rz, wnz)));
      const VI cell = hn::Add((hn::Add(rx * wny, ry)) * wnz, rz);
      const VI at_cell = hn::IfThenElseZero(in, cell);
      MI keep;
      if (first) {
        // Dropped when the store has the block (-1) or an earlier ray of this task's chunks
        // listed it; the others list it and mark it as listed by their ray.
        const VI f = hn::GatherIndex(di, first, at_cell);
        keep = hn::AndNot(hn::AndNot(hn::Gt(f, vray), in), hn::AndNot(stop, active));
        const MI mark = hn::And(keep, in);
        if (!hn::AllFalse(di, mark))
          hn::ScatterIndex(vray, di, first, hn::IfThenElse(mark, cell, vcells));
      } else {
        const VI blk = hn::GatherIndex(di, win.table, at_cell);
        keep = hn::AndNot(hn::And(in, hn::Gt(blk, m1)), hn::AndNot(stop, active));
      }
      if (!hn::AllFalse(di, keep)) {
        const VI at = hn::IfThenElse(keep, hn::Mul(vpos, three), idle);
        hn::ScatterIndex(vkx, di, out, at);
        hn::ScatterIndex(vky, di, out + 1, at);
        hn::ScatterIndex(vkz, di, out + 2, at);
        vpos = hn::IfThenElse(keep, hn::Add(vpos, one), vpos);
      }
      ended = !hn::AllFalse(di, hn::AndNot(hn::Gt(vb, zero), active));
    }
    for (int j = 0; j < nr; ++j)
      for (const std::int32_t* b = out + 3 * start[j]; b < out + 3 * stop_at[j]; b += 3)
        col.add(s, b[0], b[1], b[2]);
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

HWY_EXPORT(CollectRayBlocks);

void collect_ray_blocks(const OccupancyStore& s, const BlockWindow& win, const float c0[3],
                        const float* q1, float inv_edge, std::int64_t begin, std::int64_t end,
                        BlockCollector& col, std::int32_t* first) {
  HWY_DYNAMIC_DISPATCH(CollectRayBlocks)(s, win, c0, q1, inv_edge, begin, end, col, first);
}

}  // namespace cpu
}  // namespace pilekit
#endif
