// CUDA backend of the dense occupancy map (see occupancy_cuda.hpp). Every phase is a functor with
// a PK_HD operator()(element index): on the device one thread per element (grid-stride), in the
// host emulation a loop over the elements. Atomics (claim words, list counters, the discretize
// hash set, the projective pass's largest depth) are the device's atomics on the GPU and plain
// read-modify-writes in the sequential emulation, where they are exact.
#include <cooperative_groups.h>

#include <algorithm>
#include <cstring>
#include <limits>
#include <memory>
#include <string>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/occupancy_cuda.hpp"
#include "backends/cuda/parallel_for.cuh"
#include "pilekit/buffer.hpp"

namespace pilekit {
namespace cuda {
namespace {

using kernels::kOccBlockShift;
using kernels::kOccBlockVoxels;
using ull = unsigned long long;

// Claim bits per voxel, as the CPU backend's (occupancy_cpu.cpp): 2 bits, zero between updates.
constexpr std::uint64_t kHitBit = 1, kMissBit = 2;
// Per-ray flag: end voxel beyond max range (no hit), end voxel a hit, no ray (invalid point).
constexpr std::uint8_t kRayNoEnd = 0, kRayHit = 1, kRaySkip = 3;
// Device counters of one update.
// kFarDepth: the largest valid depth of a projective update, as the bits of a positive float
// (whose order is the unsigned order of its bits). kSkipped: blocks the projective update skips.
enum Counter : int { kRays = 0, kBound, kHits, kMisses, kFarDepth, kSkipped, kCounterCount };

// ---- atomics: device atomics on the GPU, plain operations in the sequential emulation ---------

PK_HD ull atomic_add(ull* p, ull v) {
#ifdef __CUDA_ARCH__
  return atomicAdd(p, v);
#else
  const ull old = *p;
  *p = old + v;
  return old;
#endif
}

PK_HD std::uint64_t atomic_or(std::uint64_t* p, std::uint64_t v) {
#ifdef __CUDA_ARCH__
  return atomicOr(reinterpret_cast<ull*>(p), static_cast<ull>(v));
#else
  const std::uint64_t old = *p;
  *p = old | v;
  return old;
#endif
}

PK_HD void atomic_max(ull* p, ull v) {
#ifdef __CUDA_ARCH__
  // most threads see a value as large already and need no atomic (the value only grows)
  if (*reinterpret_cast<const volatile ull*>(p) >= v) return;
  atomicMax(p, v);
#else
  if (v > *p) *p = v;
#endif
}

PK_HD unsigned float_bits(float f) {
#ifdef __CUDA_ARCH__
  return __float_as_uint(f);
#else
  unsigned u;
  std::memcpy(&u, &f, sizeof u);
  return u;
#endif
}

PK_HD float bits_float(unsigned u) {
#ifdef __CUDA_ARCH__
  return __uint_as_float(u);
#else
  float f;
  std::memcpy(&f, &u, sizeof f);
  return f;
#endif
}

PK_HD std::uint64_t load_word(const std::uint64_t* p) {
#ifdef __CUDA_ARCH__
  return *reinterpret_cast<const volatile ull*>(p);
#else
  return *p;
#endif
}

PK_HD ull atomic_cas(ull* p, ull expected, ull desired) {
#ifdef __CUDA_ARCH__
  return atomicCAS(p, expected, desired);
#else
  const ull old = *p;
  if (old == expected) *p = desired;
  return old;
#endif
}

// Adds 1 to *c for every calling thread with `pred` (one atomic per coalesced group on the GPU).
PK_HD void count_if(ull* c, bool pred) {
#ifdef __CUDA_ARCH__
  namespace cg = cooperative_groups;
  const cg::coalesced_group g = cg::coalesced_threads();
  const unsigned votes = g.ballot(pred);
  if (g.thread_rank() == 0 && votes != 0) atomicAdd(c, static_cast<ull>(__popc(votes)));
#else
  if (pred) ++*c;
#endif
}

// ---- the dense box
// -------------------------------------------------------------------------------

struct Box {
  int nb[3];
  float origin[3];
  float voxel, inv_voxel;
};

// Storage index of voxel key (x, y, z), or -1 outside the box (cpu::OccupancyStore::voxel_index).
PK_HD std::int64_t voxel_index(const Box& b, int x, int y, int z) {
  const int bx = x >> kOccBlockShift, by = y >> kOccBlockShift, bz = z >> kOccBlockShift;
  if (bx < 0 || by < 0 || bz < 0 || bx >= b.nb[0] || by >= b.nb[1] || bz >= b.nb[2]) return -1;
  return ((static_cast<std::int64_t>(bx) * b.nb[1] + by) * b.nb[2] + bz) * kOccBlockVoxels +
         kernels::occ_voxel_offset(x, y, z);
}

// Grid coordinates of a world point; false when non-finite or outside the key range (the CPU
// backend's grid_point).
PK_HD bool grid_point(const Box& b, const float p[3], float q[3]) {
  return kernels::occ_grid_point(p, b.origin, b.inv_voxel, q);
}

// The CPU backend's claim: true when this call is the first to mark voxel v in this update.
PK_HD bool claim(std::uint64_t* bits, std::int64_t v, std::uint64_t bit) {
  std::uint64_t* w = bits + (v >> 5);
  const int sh = static_cast<int>(v & 31) * 2;
  const std::uint64_t both = std::uint64_t{3} << sh;
  if (load_word(w) & both) return false;
  return (atomic_or(w, bit << sh) & both) == 0;
}

// Depth in metres of a raw value (cpu::depth_to_metres): <= 0 for invalid pixels.
struct DepthSource {
  const std::uint16_t* u16 = nullptr;  // null: f32
  const float* f32 = nullptr;
  std::int64_t s0 = 0, s1 = 0;
  float scale = 0.001f;
  PK_HD float metres(std::int64_t v, std::int64_t u) const {
    if (u16 != nullptr) {
      const std::uint16_t r = u16[v * s0 + u * s1];
      return (r == 0 || r == 65535) ? 0.0f : static_cast<float>(r) * scale;
    }
    const float d = f32[v * s0 + u * s1];
    return (d > 0.0f && d <= 3.40282347e38f) ? d : 0.0f;  // finite and positive, else invalid
  }
};

DepthSource depth_source(const OccCudaDepth& d) {
  DepthSource s;
  s.u16 = d.u16;
  s.f32 = d.f32;
  s.s0 = d.s0;
  s.s1 = d.s1;
  s.scale = d.scale;
  return s;
}

struct Pose {
  float r[9], t[3];
};

// ---- phases
// ----------------------------------------------------------------------------------------

// Ray carving from depth, element = strided pixel: its world point, NaN for an invalid pixel (the
// next phase drops it, as cpu::depth_to_points omits it).
struct DepthPointsPhase {
  DepthSource src;
  std::int64_t nc;
  int stride;
  float fx, fy, cx, cy;
  Pose pose;
  float* pts;
  float nan;  // quiet NaN, set on the host
  PK_HD void operator()(std::int64_t j) const {
    const std::int64_t v = (j / nc) * stride, u = (j % nc) * stride;
    const float z = src.metres(v, u);
    float* p = pts + 3 * j;
    if (!(z > 0.0f)) {
      p[0] = p[1] = p[2] = nan;
      return;
    }
    kernels::occ_backproject(static_cast<float>(u), static_cast<float>(v), z, fx, fy, cx, cy,
                             pose.r, pose.t, p);
  }
};

// Element = input point. Without discretize, ray i is point i (ok[i] = 0 drops it); with it, the
// first point of each distinct end voxel (a hash set of packed voxel keys + 1, 0 = empty) takes
// the next ray slot and aims at the voxel's centre, as OctoMap's discretize.
struct PointsPhase {
  Box box;
  const float* pts;
  std::int64_t s0, s1;
  bool discretize;
  float* qp;         // 3 per ray
  std::uint8_t* ok;  // per ray
  ull* hash;         // discretize: capacity mask + 1 entries
  std::uint64_t mask;
  ull* counters;
  PK_HD void operator()(std::int64_t i) const {
    const float p[3] = {pts[i * s0], pts[i * s0 + s1], pts[i * s0 + 2 * s1]};
    float q[3];
    const bool valid = grid_point(box, p, q);
    if (!discretize) {
      ok[i] = valid ? 1 : 0;
      if (!valid) return;
      for (int a = 0; a < 3; ++a) qp[3 * i + a] = q[a];
      atomic_add(counters + kRays, 1);
      return;
    }
    if (!valid) return;
    const int k[3] = {kernels::occ_floor(q[0]), kernels::occ_floor(q[1]), kernels::occ_floor(q[2])};
    const ull key = static_cast<ull>(kernels::occ_pack_block(k[0], k[1], k[2])) + 1;
    std::uint64_t h = key;
    h ^= h >> 31;
    h *= 0x9E3779B97F4A7C15ull;
    h = (h ^ (h >> 29)) & mask;
    for (;;) {
      const ull prev = atomic_cas(hash + h, 0, key);
      if (prev == key) return;  // another point already holds this end voxel
      if (prev == 0) break;
      h = (h + 1) & mask;
    }
    const std::int64_t r = static_cast<std::int64_t>(atomic_add(counters + kRays, 1));
    for (int a = 0; a < 3; ++a) qp[3 * r + a] = static_cast<float>(k[a]) + 0.5f;
    ok[r] = 1;
  }
};

// Element = ray: the segment end after the max-range rule, the hit flag, and the DDA's voxel count
// (start voxel + steps) into the bound that sizes the miss list.
struct RaysPhase {
  float o[3];
  float max_vox;
  const float* qp;
  const std::uint8_t* ok;
  float* q1;
  std::uint8_t* hit;
  ull* counters;
  PK_HD void operator()(std::int64_t r) const {
    if (!ok[r]) {
      hit[r] = kRaySkip;
      return;
    }
    hit[r] = kernels::occ_ray_end(o, qp + 3 * r, max_vox, q1 + 3 * r) ? kRayHit : kRayNoEnd;
    kernels::OccDda d;
    d.init(o, q1 + 3 * r);
    atomic_add(counters + kBound,
               static_cast<ull>((d.pending ? 1 : 0) + (d.budget > 0 ? d.budget : 0)));
  }
};

// Element = ray: its end voxel claimed as a hit (all hits before any miss, so a voxel both hit
// and passed keeps the hit only).
struct HitPhase {
  Box box;
  const float* q1;
  const std::uint8_t* hit;
  std::uint64_t* bits;
  std::int32_t* list;
  ull* counters;
  PK_HD void operator()(std::int64_t r) const {
    if (hit[r] != kRayHit) return;
    const float* q = q1 + 3 * r;
    const std::int64_t v = voxel_index(box, kernels::occ_floor(q[0]), kernels::occ_floor(q[1]),
                                       kernels::occ_floor(q[2]));
    if (v >= 0 && claim(bits, v, kHitBit))
      list[atomic_add(counters + kHits, 1)] = static_cast<std::int32_t>(v);
  }
};

// Element = ray: every voxel kernels::OccDda emits, claimed as a miss.
struct CarvePhase {
  Box box;
  float o[3];
  const float* q1;
  const std::uint8_t* hit;
  std::uint64_t* bits;
  std::int32_t* list;
  std::int64_t capacity;
  ull* counters;
  PK_HD void operator()(std::int64_t r) const {
    if (hit[r] == kRaySkip) return;
    kernels::OccDda d;
    d.init(o, q1 + 3 * r);
    int k[3];
    while (d.next(k)) {
      const std::int64_t v = voxel_index(box, k[0], k[1], k[2]);
      if (v < 0 || !claim(bits, v, kMissBit)) continue;
      const std::int64_t j = static_cast<std::int64_t>(atomic_add(counters + kMisses, 1));
      if (j < capacity) list[j] = static_cast<std::int32_t>(v);  // always: see the bound
    }
  }
};

// Element = claimed voxel (hits, then misses): one update, and its claim word cleared (every bit
// set in a word belongs to a listed voxel, so all writers store the same 0).
struct ApplyPhase {
  float* L;
  std::uint64_t* bits;
  const std::int32_t* hits;
  std::int64_t nh;
  const std::int32_t* misses;
  kernels::OccModel m;
  PK_HD void operator()(std::int64_t j) const {
    const bool is_hit = j < nh;
    const std::int64_t v = is_hit ? hits[j] : misses[j - nh];
    L[v] = kernels::occ_update(L[v], is_hit ? m.hit : m.miss, m.lmin, m.lmax);
    bits[v >> 5] = 0;
  }
};

// Element = pixel: depth in metres (<= 0 invalid), rows x cols contiguous.
struct DepthMetresPhase {
  DepthSource src;
  std::int64_t cols;
  float* out;
  PK_HD void operator()(std::int64_t j) const { out[j] = src.metres(j / cols, j % cols); }
};

// Element = pixel: the largest valid depth into counters[kFarDepth] (cpu::occupancy_projective's
// far_depth: every pixel with a depth > 0, also beyond max_range).
struct FarDepthPhase {
  const float* depth;
  ull* counters;
  PK_HD void operator()(std::int64_t j) const {
    const float d = depth[j];
    if (d > 0.0f) atomic_max(counters + kFarDepth, float_bits(d));  // (false for NaN)
  }
};

// Element = block of the box: 1 where none of its voxels can change
// (kernels::occ_projective_skip_block, as the CPU backend skips them).
struct BlockSkipPhase {
  Box box;
  Pose cw;  // T_C_W
  float fx, fy, cx, cy, band;
  int rows, cols;
  ull* counters;
  std::uint8_t* skip;
  PK_HD void operator()(std::int64_t b) const {
    const int bc[3] = {static_cast<int>(b / (static_cast<std::int64_t>(box.nb[1]) * box.nb[2])),
                       static_cast<int>((b / box.nb[2]) % box.nb[1]),
                       static_cast<int>(b % box.nb[2])};
    const float far_depth = bits_float(static_cast<unsigned>(counters[kFarDepth]));
    const bool skipped = kernels::occ_projective_skip_block(
        bc, box.origin, box.voxel, cw.r, cw.t, fx, fy, cx, cy, rows, cols, band, far_depth);
    skip[b] = skipped ? 1 : 0;
    if (skipped) atomic_add(counters + kSkipped, 1);
  }
};

struct DepthAt {
  const float* d;
  int cols;
  PK_HD float operator()(int r, int c) const { return d[static_cast<std::int64_t>(r) * cols + c]; }
};

// Element = voxel of the box: the projective test and update (cpu::occupancy_projective's loop).
struct ProjectivePhase {
  Box box;
  kernels::OccModel m;
  Pose cw;  // T_C_W
  float fx, fy, cx, cy, band, max_range;
  int rows, cols;
  const float* depth;
  const std::uint8_t* skip;
  float* L;
  ull* counters;
  PK_HD void operator()(std::int64_t i) const {
    const std::int64_t b = i / kOccBlockVoxels;
    if (skip[b]) return;
    const int k = static_cast<int>(i % kOccBlockVoxels);
    const int bz = static_cast<int>(b % box.nb[2]);
    const int by = static_cast<int>((b / box.nb[2]) % box.nb[1]);
    const int bx = static_cast<int>(b / (static_cast<std::int64_t>(box.nb[1]) * box.nb[2]));
    int key[3];
    kernels::occ_voxel_key(bx, by, bz, k, key);
    float c[3];
    kernels::occ_voxel_centre(box.origin, box.voxel, key, c);
    const DepthAt at{depth, cols};
    const int r =
        kernels::occ_projective(c, cw.r, cw.t, fx, fy, cx, cy, rows, cols, band, max_range, at);
    if (r == kernels::kOccHit)
      L[i] = kernels::occ_update(L[i], m.hit, m.lmin, m.lmax);
    else if (r == kernels::kOccMiss)
      L[i] = kernels::occ_update(L[i], m.miss, m.lmin, m.lmax);
    count_if(counters + kHits, r == kernels::kOccHit);
    count_if(counters + kMisses, r == kernels::kOccMiss);
  }
};

struct FillPhase {
  float* L;
  float value;
  PK_HD void operator()(std::int64_t i) const { L[i] = value; }
};

}  // namespace

// ---- the store
// --------------------------------------------------------------------------------------

struct OccupancyCuda::Impl {
  Box box{};
  kernels::OccModel model{};
  int device = 0;
  CudaRun mode;  // on the GPU, or emulated on the host (cuda_run.hpp)
  std::int64_t nvox = 0;
  DeviceBuffer<float> L;
  DeviceBuffer<std::uint64_t> bits;
  // Workspace, grown on demand and kept between updates.
  DeviceBuffer<ull> counters;
  DeviceBuffer<ull> hash;
  DeviceBuffer<float> pts, qp, q1, depth;
  DeviceBuffer<std::uint8_t> ok, hit, skip;
  DeviceBuffer<std::int32_t> hit_list, miss_list;

  Device dev() const { return buffer_device(mode, Device::cuda(device)); }

  // Makes the store's device current for the scope (nothing in the emulation).
  struct Scope {
    PhaseDevice device;
    explicit Scope(const Impl& s) : device(s.mode, s.device) {}
  };

  template <class F>
  void run(std::int64_t n, const F& f) {
    run_phases(mode, n, f);
  }
  void sync() { sync_phases(mode); }
  template <class T>
  void ensure(DeviceBuffer<T>& b, std::int64_t n) {
    const std::size_t want = static_cast<std::size_t>(std::max<std::int64_t>(n, 1));
    if (b.size() >= want) return;
    b = DeviceBuffer<T>();
    b = DeviceBuffer<T>(want, dev());
  }
  void read_counters(ull out[kCounterCount]) const {
    counters.copy_to_host(out, kCounterCount);  // after the queued kernels (stream order)
  }

  void allocate() {
    L = DeviceBuffer<float>(static_cast<std::size_t>(nvox), dev());
    bits = DeviceBuffer<std::uint64_t>(static_cast<std::size_t>(nvox / 32), dev());
    bits.zero();
    counters = DeviceBuffer<ull>(kCounterCount, dev());
  }
  void fill_unknown() {
    run(nvox, FillPhase{L.data(), std::numeric_limits<float>::quiet_NaN()});
    bits.zero();  // (claim bits a failed update left set: clear() gives a usable map)
    sync();
  }

  OccCudaStats carve(const float* p, std::int64_t n, std::int64_t s0, std::int64_t s1,
                     const float origin_W[3], float max_range, bool discretize);
};

OccupancyCuda::OccupancyCuda(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

OccupancyCuda::OccupancyCuda(const OccCudaGrid& g, int device, bool emulate, bool reverse)
    : impl_(std::make_unique<Impl>()) {
  Impl& s = *impl_;
  for (int a = 0; a < 3; ++a) {
    s.box.nb[a] = g.nb[a];
    s.box.origin[a] = g.origin[a];
  }
  s.box.voxel = g.voxel;
  s.box.inv_voxel = g.inv_voxel;
  s.model = g.model;
  s.device = device;
  s.mode.emulate = emulate;
  s.mode.reverse = reverse;
  s.nvox = std::int64_t{g.nb[0]} * g.nb[1] * g.nb[2] * kOccBlockVoxels;
  const Impl::Scope scope(s);
  s.allocate();
  s.fill_unknown();
}

OccupancyCuda::~OccupancyCuda() = default;

std::unique_ptr<OccupancyCuda> OccupancyCuda::clone() const {
  const Impl& s = *impl_;
  auto c = std::make_unique<Impl>();
  c->box = s.box;
  c->model = s.model;
  c->device = s.device;
  c->mode = s.mode;
  c->nvox = s.nvox;
  const Impl::Scope scope(s);
  c->allocate();
  const std::size_t bytes = static_cast<std::size_t>(s.nvox) * sizeof(float);
  if (s.mode.emulate)
    std::memcpy(c->L.data(), s.L.data(), bytes);
  else
    PK_CUDA_CHECK(cudaMemcpy(c->L.data(), s.L.data(), bytes, cudaMemcpyDeviceToDevice));
  return std::unique_ptr<OccupancyCuda>(new OccupancyCuda(std::move(c)));
}

OccCudaStats OccupancyCuda::Impl::carve(const float* p, std::int64_t n, std::int64_t s0,
                                        std::int64_t s1, const float origin_W[3], float max_range,
                                        bool discretize) {
  OccCudaStats stats;
  float o[3];
  if (!grid_point(box, origin_W, o) || n <= 0) return stats;
  const float max_vox = max_range > 0 ? max_range * box.inv_voxel : -1.0f;

  // 1. Points -> rays (no map state is written before phase 3: an allocation failure up to there
  // leaves the map unchanged).
  ensure(qp, 3 * n);
  ensure(ok, n);
  std::uint64_t mask = 0;
  if (discretize) {
    std::int64_t cap = 1024;
    while (cap < 2 * n) cap *= 2;
    ensure(hash, cap);
    hash.zero();
    mask = static_cast<std::uint64_t>(cap - 1);
  }
  counters.zero();
  run(n, PointsPhase{box, p, s0, s1, discretize, qp.data(), ok.data(), hash.data(), mask,
                     counters.data()});
  ull c[kCounterCount];
  std::int64_t R = n;
  if (discretize) {
    read_counters(c);
    R = static_cast<std::int64_t>(c[kRays]);
  }
  if (R == 0) return stats;
  // 2. Segment ends, hit flags and the miss-list bound.
  ensure(q1, 3 * R);
  ensure(hit, R);
  RaysPhase rays{{o[0], o[1], o[2]}, max_vox,    qp.data(),      ok.data(),
                 q1.data(),          hit.data(), counters.data()};
  run(R, rays);
  read_counters(c);
  stats.rays = static_cast<std::int64_t>(c[kRays]);
  if (stats.rays == 0) return stats;
  // Each voxel is claimed at most once and each DDA step claims at most one voxel.
  const std::int64_t cap_miss = std::min<std::int64_t>(static_cast<std::int64_t>(c[kBound]), nvox);
  ensure(hit_list, std::min<std::int64_t>(R, nvox));
  ensure(miss_list, cap_miss);
  // 3. Hits, then 4. misses (a kernel boundary between them on the device), then 5. the
  // updates, which reset the claim bits; a failure between leaves them set, so they are zeroed
  // then (best effort: a broken context fails that too), and clear() zeroes them as well.
  try {
    run(R, HitPhase{box, q1.data(), hit.data(), bits.data(), hit_list.data(), counters.data()});
    CarvePhase carve_rays{box,         {o[0], o[1], o[2]}, q1.data(), hit.data(),
                          bits.data(), miss_list.data(),   cap_miss,  counters.data()};
    run(R, carve_rays);
    read_counters(c);
    const std::int64_t nh = static_cast<std::int64_t>(c[kHits]);
    const std::int64_t nm = static_cast<std::int64_t>(c[kMisses]);
    if (nm > cap_miss)  // cannot happen (see the bound); the claim words are then left set
      throw Error(ErrorCode::kBackendError,
                  "occupancy CUDA: miss list overflow (" + std::to_string(nm) + " > " +
                      std::to_string(cap_miss) + "); the map must be cleared");
    // 5. One update per claimed voxel.
    run(nh + nm, ApplyPhase{L.data(), bits.data(), hit_list.data(), nh, miss_list.data(), model});
    sync();
    stats.hit_voxels = nh;
    stats.miss_voxels = nm;
    return stats;
  } catch (...) {
    try {
      bits.zero();
      sync();
    } catch (...) {
    }
    throw;
  }
}

OccCudaStats OccupancyCuda::insert_points(const float* pts, std::int64_t n, std::int64_t s0,
                                          std::int64_t s1, const float origin_W[3], float max_range,
                                          bool discretize) {
  Impl& s = *impl_;
  const Impl::Scope scope(s);
  return s.carve(pts, n, s0, s1, origin_W, max_range, discretize);
}

OccCudaStats OccupancyCuda::insert_depth(const OccCudaDepth& depth, float fx, float fy, float cx,
                                         float cy, const float r_wc[9], const float t_wc[3],
                                         int stride, float max_range, bool discretize) {
  Impl& s = *impl_;
  const Impl::Scope scope(s);
  const std::int64_t rows = depth.rows, cols = depth.cols;
  const std::int64_t nr = (rows + stride - 1) / stride, nc = (cols + stride - 1) / stride;
  const std::int64_t n = nr * nc;
  if (n <= 0) return {};
  s.ensure(s.pts, 3 * n);
  DepthPointsPhase ph{depth_source(depth),
                      nc,
                      stride,
                      fx,
                      fy,
                      cx,
                      cy,
                      {},
                      s.pts.data(),
                      std::numeric_limits<float>::quiet_NaN()};
  for (int i = 0; i < 9; ++i) ph.pose.r[i] = r_wc[i];
  for (int i = 0; i < 3; ++i) ph.pose.t[i] = t_wc[i];
  s.run(n, ph);
  return s.carve(s.pts.data(), n, 3, 1, t_wc, max_range, discretize);
}

OccCudaStats OccupancyCuda::projective(const OccCudaDepth& depth, float fx, float fy, float cx,
                                       float cy, const float r_wc[9], const float t_wc[3],
                                       float band, float max_range) {
  Impl& s = *impl_;
  const Impl::Scope scope(s);
  const std::int64_t rows = depth.rows, cols = depth.cols;
  const std::int64_t nb = s.nvox / kOccBlockVoxels;
  s.ensure(s.depth, rows * cols);
  s.ensure(s.skip, nb);
  s.run(rows * cols, DepthMetresPhase{depth_source(depth), cols, s.depth.data()});
  // T_C_W from T_W_C, as cpu::occupancy_projective forms it.
  ProjectivePhase ph{};
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 3; ++b) ph.cw.r[3 * a + b] = r_wc[3 * b + a];
  for (int a = 0; a < 3; ++a)
    ph.cw.t[a] =
        -(ph.cw.r[3 * a] * t_wc[0] + (ph.cw.r[3 * a + 1] * t_wc[1] + ph.cw.r[3 * a + 2] * t_wc[2]));
  ph.box = s.box;
  ph.m = s.model;
  ph.fx = fx;
  ph.fy = fy;
  ph.cx = cx;
  ph.cy = cy;
  ph.band = band;
  ph.max_range = max_range;
  ph.rows = static_cast<int>(rows);
  ph.cols = static_cast<int>(cols);
  ph.depth = s.depth.data();
  ph.L = s.L.data();
  ph.counters = s.counters.data();
  s.counters.zero();
  s.run(rows * cols, FarDepthPhase{s.depth.data(), s.counters.data()});
  s.run(nb, BlockSkipPhase{s.box, ph.cw, fx, fy, cx, cy, band, ph.rows, ph.cols, s.counters.data(),
                           s.skip.data()});
  ph.skip = s.skip.data();
  s.run(s.nvox, ph);
  s.sync();
  ull c[kCounterCount];
  s.read_counters(c);
  OccCudaStats stats;
  stats.hit_voxels = static_cast<std::int64_t>(c[kHits]);
  stats.miss_voxels = static_cast<std::int64_t>(c[kMisses]);
  stats.skipped_blocks = static_cast<std::int64_t>(c[kSkipped]);
  return stats;
}

void OccupancyCuda::clear() {
  const Impl::Scope scope(*impl_);
  impl_->fill_unknown();
}

void OccupancyCuda::download(float* log_odds) const {
  const Impl::Scope scope(*impl_);
  impl_->L.copy_to_host(log_odds, static_cast<std::size_t>(impl_->nvox));
}

void OccupancyCuda::upload(const float* log_odds) {
  const Impl::Scope scope(*impl_);
  impl_->L.copy_from_host(log_odds, static_cast<std::size_t>(impl_->nvox));
}

std::int64_t OccupancyCuda::voxels() const { return impl_->nvox; }

std::uint64_t OccupancyCuda::device_bytes() const {
  const Impl& s = *impl_;
  return s.L.size() * 4 + s.bits.size() * 8 + s.counters.size() * 8 + s.hash.size() * 8 +
         (s.pts.size() + s.qp.size() + s.q1.size() + s.depth.size()) * 4 + s.ok.size() +
         s.hit.size() + s.skip.size() + (s.hit_list.size() + s.miss_list.size()) * 4;
}

}  // namespace cuda
}  // namespace pilekit
