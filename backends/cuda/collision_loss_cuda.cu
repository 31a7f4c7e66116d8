// CUDA backend of the differentiable voxelization: one thread per point runs the same
// kernels/collision_loss.hpp window walk as the CPU and folds (squared distance, point id) into
// each voxel with a 64-bit atomicMin on the packed key (kernels::pack_argmin_key): min is
// order-independent and the key orders ties by the smallest id, so the arg-min equals the CPU's
// sequential scan whatever the scheduling. The backward pass is a gather (each point sums the
// voxels of its own window whose arg-min it is), so it needs no float atomics either.
//
// The collision loss (CollisionLossCuda, after the voxelization) runs the CPU backend's
// algorithm (backends/cpu/collision_loss_cpu.cpp) as four phases over element indices, written
// as PK_HD functions so that the host emulation runs the very same code:
//  1. scatter: one element per (object o, target grid m, point of o) for the pairs whose bounding
//     sphere reaches the grid (host-side cull, per evaluation): the point's window folds packed
//     (d2, global point id) keys into grid m's "self" keys (o == m) or "other" keys (o != m) by
//     atomicMin. The other objects' union is one arg-min voxelization, the CPU's formulation;
//     ties go to the smallest global id, as the CPU's in-order culled lists do.
//  2. sums: one element per voxel of every grid: inside*noentry, inside, surface*self (double of
//     the float terms, kernels::voxel_terms), reduced per block of kBlock voxels of one grid by a
//     fixed shared-memory tree, then per grid over its blocks in block order (one thread).
//  3. host: loss and its coefficients from the sums, as the CPU backend.
//  4. gradient: one element per (o, m, point) again, a gather: the point walks its window in m
//     and differentiates the voxels whose self key (o == m) or other key (o != m, noentry came
//     from it) it holds, into 12 double accumulators (dL/dt, dL/dR); reduced per object as in 2;
//     the host chains dL/dR into the quaternion.
// No float atomics anywhere, so results are bit-identical run to run. The per-voxel float math
// is the CPU's operation for operation (no FMA: --fmad=false), so only the order of the double
// sums differs from the CPU.

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include "backends/cuda/collision_loss_cuda.hpp"
#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/parallel_for.cuh"
#include "pilekit/error.hpp"

namespace pilekit {
namespace cuda {
namespace {

template <typename T>
struct DeviceArray {
  explicit DeviceArray(std::size_t n) : n(n) { PK_CUDA_CHECK(cudaMalloc(&ptr, n * sizeof(T) + 8)); }
  ~DeviceArray() { release_status(cudaFree(ptr)); }
  DeviceArray(const DeviceArray&) = delete;
  DeviceArray& operator=(const DeviceArray&) = delete;
  T* ptr = nullptr;
  std::size_t n;
};

struct Weights {
  explicit Weights(std::int64_t n) : w_in(n), w_surf(n) {}
  DeviceArray<float> w_in, w_surf;
};

// Downloads the sdf, rejects non-finite values before anything is written, forms the weights on
// the host (as the CPU backend does) and uploads them.
void upload_weights(ArrayView<const float> sdf, std::int64_t n, float offset, Weights& w) {
  std::vector<float> s(n, 0.0f), wi(n, 0.0f), ws(n, 0.0f);
  if (!sdf.empty()) {
    // one copy (it was one 4-byte cudaMemcpy per point; found by a review)
    const std::size_t pitch = static_cast<std::size_t>(sdf.strides[0]) * sizeof(float);
    if (sdf.strides[0] == 1) {
      PK_CUDA_CHECK(cudaMemcpy(s.data(), sdf.data, n * sizeof(float), cudaMemcpyDeviceToHost));
    } else if (pitch >= (std::size_t{1} << 30)) {  // beyond cudaMemcpy2D's pitch limit (2^31)
      for (std::int64_t i = 0; i < n; ++i)
        PK_CUDA_CHECK(cudaMemcpy(&s[i], sdf.data + i * sdf.strides[0], sizeof(float),
                                 cudaMemcpyDeviceToHost));
    } else
      PK_CUDA_CHECK(cudaMemcpy2D(s.data(), sizeof(float), sdf.data, pitch, sizeof(float),
                                 static_cast<std::size_t>(n), cudaMemcpyDeviceToHost));
    float max_in = 0;
    for (std::int64_t i = 0; i < n; ++i) {
      if (!std::isfinite(s[i]))
        throw Error(ErrorCode::kInvalidArgument, "sdf[" + std::to_string(i) + "] is not finite");
      max_in = std::max(max_in, std::max(s[i] + offset, 0.0f));
    }
    for (std::int64_t i = 0; i < n; ++i) kernels::sdf_weights(s[i], offset, max_in, &wi[i], &ws[i]);
  }
  PK_CUDA_CHECK(cudaMemcpy(w.w_in.ptr, wi.data(), n * sizeof(float), cudaMemcpyHostToDevice));
  PK_CUDA_CHECK(cudaMemcpy(w.w_surf.ptr, ws.data(), n * sizeof(float), cudaMemcpyHostToDevice));
}

// Arg-min keys of all voxels (kEmptyArgminKey where no point reaches).
void argmin_keys(PointsView<const float> points, const kernels::VoxGrid& g,
                 kernels::VoxelizeMode mode, std::uint64_t* keys, std::int64_t nv) {
  PK_CUDA_CHECK(cudaMemset(keys, 0xFF, nv * sizeof(std::uint64_t)));
  const float* p = points.data;
  const std::int64_t s0 = points.strides[0], s1 = points.strides[1];
  unsigned long long* k = reinterpret_cast<unsigned long long*>(keys);
  parallel_for(points.shape[0], [=] __device__(std::int64_t q) {
    float l[3];
    kernels::continuous_index(g, p[q * s0], p[q * s0 + s1], p[q * s0 + 2 * s1], l);
    kernels::for_each_window_voxel(g, mode, l, [&](int v, float d2) {
      if (d2 < kernels::kTruncationVoxels * kernels::kTruncationVoxels)
        atomicMin(k + v, static_cast<unsigned long long>(
                             kernels::pack_argmin_key(d2, static_cast<std::int32_t>(q))));
    });
  });
}

// (squared distance, point id) of a packed key; false (distance 4, kNoPoint) for an empty one.
PK_HD bool unpack(std::uint64_t key, float* d2, std::int32_t* id) {
  if (key == kernels::kEmptyArgminKey) {
    *d2 = 4.0f;
    *id = kernels::kNoPoint;
    return false;
  }
  const std::uint32_t bits = static_cast<std::uint32_t>(key >> 32);
  memcpy(d2, &bits, sizeof(float));
  *id = static_cast<std::int32_t>(key & 0xFFFFFFFFu);
  return true;
}

// Strides of the three grids one kernel touches (grid/surface/inside or their gradients).
struct Strides3 {
  std::int64_t g[3], s[3], i[3];
};

__device__ __forceinline__ std::int64_t offset_of(const std::int64_t st[3], int n, int v) {
  return (v / (n * n)) * st[0] + ((v / n) % n) * st[1] + (v % n) * st[2];
}

}  // namespace

void voxelize(int device, PointsView<const float> points, ArrayView<const float> sdf,
              float sdf_offset, const kernels::VoxGrid& g, kernels::VoxelizeMode mode,
              const VoxelizeOutput& out) {
  DeviceGuard guard(device);
  const std::int64_t n = points.shape[0], nv = std::int64_t{g.n} * g.n * g.n;
  Weights w(n);
  upload_weights(sdf, n, sdf_offset, w);
  DeviceArray<std::uint64_t> keys(nv);
  argmin_keys(points, g, mode, keys.ptr, nv);
  const std::uint64_t* k = keys.ptr;
  const float* wi = w.w_in.ptr;
  const float* ws = w.w_surf.ptr;
  float* grid = out.grid.data;
  float* surf = out.surface.data;
  float* ins = out.inside.data;
  const std::int64_t sg[3] = {out.grid.strides[0], out.grid.strides[1], out.grid.strides[2]};
  const std::int64_t ss[3] = {out.surface.strides[0], out.surface.strides[1],
                              out.surface.strides[2]};
  const std::int64_t si[3] = {out.inside.strides[0], out.inside.strides[1], out.inside.strides[2]};
  Strides3 st;
  for (int a = 0; a < 3; ++a) st.g[a] = sg[a], st.s[a] = ss[a], st.i[a] = si[a];
  const int gn = g.n;
  parallel_for(nv, [=] __device__(std::int64_t v) {
    float d2;
    std::int32_t id;
    unpack(k[v], &d2, &id);
    const float occ = kernels::occupancy_from_argmin(d2, id, mode);
    grid[offset_of(st.g, gn, static_cast<int>(v))] = occ;
    if (surf)
      surf[offset_of(st.s, gn, static_cast<int>(v))] =
          id == kernels::kNoPoint ? 0.0f : occ * ws[id];
    if (ins)
      ins[offset_of(st.i, gn, static_cast<int>(v))] = id == kernels::kNoPoint ? 0.0f : occ * wi[id];
  });
  sync_library_stream();
}

void voxelize_backward(int device, PointsView<const float> points, ArrayView<const float> sdf,
                       float sdf_offset, const kernels::VoxGrid& g, kernels::VoxelizeMode mode,
                       GridView<const float> grad_grid, GridView<const float> grad_surface,
                       GridView<const float> grad_inside, PointsView<float> grad_points) {
  DeviceGuard guard(device);
  const std::int64_t n = points.shape[0], nv = std::int64_t{g.n} * g.n * g.n;
  Weights w(n);
  upload_weights(sdf, n, sdf_offset, w);
  DeviceArray<std::uint64_t> keys(nv);
  argmin_keys(points, g, mode, keys.ptr, nv);
  const std::uint64_t* k = keys.ptr;
  const float* wi = w.w_in.ptr;
  const float* ws = w.w_surf.ptr;
  const float* p = points.data;
  const std::int64_t s0 = points.strides[0], s1 = points.strides[1];
  const float* gg = grad_grid.data;
  const float* gs = grad_surface.data;
  const float* gi = grad_inside.data;
  Strides3 st;
  for (int a = 0; a < 3; ++a)
    st.g[a] = grad_grid.strides[a], st.s[a] = grad_surface.strides[a],
    st.i[a] = grad_inside.strides[a];
  float* out = grad_points.data;
  const std::int64_t o0 = grad_points.strides[0], o1 = grad_points.strides[1];
  const int gn = g.n;
  parallel_for(n, [=] __device__(std::int64_t q) {
    float l[3], gp[3] = {0, 0, 0};
    kernels::continuous_index(g, p[q * s0], p[q * s0 + s1], p[q * s0 + 2 * s1], l);
    kernels::for_each_window_voxel(g, mode, l, [&](int v, float) {
      float d2;
      std::int32_t id;
      unpack(k[v], &d2, &id);
      if (id != static_cast<std::int32_t>(q)) return;
      float up = gg ? gg[offset_of(st.g, gn, v)] : 0.0f;
      if (gs) up += gs[offset_of(st.s, gn, v)] * ws[q];
      if (gi) up += gi[offset_of(st.i, gn, v)] * wi[q];
      kernels::occupancy_point_gradient(g, mode, l, v, up, gp);
    });
    for (int a = 0; a < 3; ++a) out[q * o0 + a * o1] = gp[a];
  });
  sync_library_stream();
}

// ---- collision loss -----------------------------------------------------------------------

namespace {

constexpr int kBlock = 256;  // elements per reduction block (threads per block)
constexpr float kFar = kernels::kTruncationVoxels * kernels::kTruncationVoxels;

// Everything the phases read and write: device pointers on the GPU, host pointers in the
// emulation.
struct PhaseArgs {
  int N = 0;
  kernels::VoxelizeMode mode;
  const float *px = nullptr, *py = nullptr, *pz = nullptr;  // model frame, all points
  const float *w_in = nullptr, *w_surf = nullptr;
  const std::int32_t* offsets = nullptr;  // N + 1
  const kernels::VoxGrid* grids = nullptr;
  const std::int64_t* vox_off = nullptr;  // N + 1: grid m's voxels in the concatenated arrays
  const float* self = nullptr;            // concatenated self grids
  const float* impen = nullptr;           // concatenated max(other, free) (as the CPU forms it)
  const float* frames = nullptr;          // per object: R (row-major) then t, 12 floats
  const float* coef = nullptr;            // per grid: a, b, c (float, as the CPU passes them)
  int npairs = 0;
  const std::int32_t *pair_obj = nullptr, *pair_grid = nullptr;
  const std::int64_t* pair_elem = nullptr;  // npairs + 1: first element of each pair
  std::uint64_t *key_self = nullptr, *key_other = nullptr;  // concatenated, as vox_off
};

// Blocks of a reduction: block b reduces elements [begin[b], end[b]) of segment seg[b]
// (end - begin <= kBlock); segment s owns blocks [first[s], first[s + 1]).
struct BlockTable {
  std::int64_t count = 0;
  const std::int32_t* seg = nullptr;
  const std::int64_t *begin = nullptr, *end = nullptr;
};

// The pair holding element e: the last p with pair_elem[p] <= e.
PK_HD int find_pair(const PhaseArgs& a, std::int64_t e) {
  int lo = 0, hi = a.npairs - 1;
  while (lo < hi) {
    const int mid = (lo + hi + 1) / 2;
    if (a.pair_elem[mid] <= e)
      lo = mid;
    else
      hi = mid - 1;
  }
  return lo;
}

struct Element {
  int o, m;
  std::int32_t q;  // global point id (of object o)
  float l[3];      // the point in grid m's index space
};

PK_HD Element locate(const PhaseArgs& a, std::int64_t e) {
  Element x;
  const int p = find_pair(a, e);
  x.o = a.pair_obj[p];
  x.m = a.pair_grid[p];
  x.q = a.offsets[x.o] + static_cast<std::int32_t>(e - a.pair_elem[p]);
  const float* f = a.frames + 12 * x.o;
  kernels::model_to_index(a.grids[x.m], f, f + 9, a.px[x.q], a.py[x.q], a.pz[x.q], x.l);
  return x;
}

// 64-bit min: atomicMin on the device, a plain min in the (sequential) emulation.
struct KeyMin {
  PK_HD void operator()(std::uint64_t* p, std::uint64_t v) const {
#ifdef __CUDA_ARCH__
    atomicMin(reinterpret_cast<unsigned long long*>(p), static_cast<unsigned long long>(v));
#else
    if (v < *p) *p = v;
#endif
  }
};

// Phase 1: element e's point into its target grid's self or other keys.
PK_HD void scatter_element(const PhaseArgs& a, std::int64_t e) {
  const Element x = locate(a, e);
  std::uint64_t* key = (x.o == x.m ? a.key_self : a.key_other) + a.vox_off[x.m];
  const KeyMin amin;
  kernels::for_each_window_voxel(a.grids[x.m], a.mode, x.l, [&](int k, float d2) {
    if (d2 < kFar) amin(key + k, kernels::pack_argmin_key(d2, x.q));
  });
}

// Phase 2: the loss sums' terms of voxel v (global index): num+, den+, num-.
PK_HD void voxel_sums_element(const PhaseArgs& a, std::int64_t v, double out[3]) {
  out[0] = out[1] = out[2] = 0.0;
  float d2s, d2o;
  std::int32_t qs, qo;
  if (!unpack(a.key_self[v], &d2s, &qs)) return;
  const bool has_other = unpack(a.key_other[v], &d2o, &qo);
  const kernels::VoxelTerms t = kernels::voxel_terms(d2s, a.w_in[qs], a.w_surf[qs], has_other, d2o,
                                                     a.impen[v], a.self[v], a.mode);
  const float inside = t.occ * t.win, surface = t.occ * t.wsurf;
  out[0] = double(inside) * double(t.noentry);
  out[1] = double(inside);
  out[2] = double(surface) * double(t.selfv);
}

// Phase 4: element e's point's share of dL/dt (out[0..2]) and dL/dR (out[3 + 3i + j]) of its
// object, from the voxels of its window in the target grid whose arg-min it is.
PK_HD void gradient_element(const PhaseArgs& a, std::int64_t e, double out[12]) {
  for (int i = 0; i < 12; ++i) out[i] = 0.0;
  const Element x = locate(a, e);
  const kernels::VoxGrid& g = a.grids[x.m];
  const std::int64_t base = a.vox_off[x.m];
  const bool own = x.o == x.m;
  const float ca = a.coef[3 * x.m], cb = a.coef[3 * x.m + 1], cc = a.coef[3 * x.m + 2];
  const float xm[3] = {a.px[x.q], a.py[x.q], a.pz[x.q]};
  kernels::for_each_window_voxel(g, a.mode, x.l, [&](int k, float) {
    float d2s, d2o;
    std::int32_t qs, qo;
    if (!unpack(a.key_self[base + k], &d2s, &qs)) return;  // no own point: not in the loss
    const bool has_other = unpack(a.key_other[base + k], &d2o, &qo);
    if (own ? qs != x.q : qo != x.q) return;
    const kernels::VoxelTerms t = kernels::voxel_terms(
        d2s, a.w_in[qs], a.w_surf[qs], has_other, d2o, a.impen[base + k], a.self[base + k], a.mode);
    const float up = own ? kernels::own_upstream(t, ca, cb, cc) : kernels::other_upstream(t, ca);
    if (up == 0.0f) return;
    float gp[3] = {0.0f, 0.0f, 0.0f};
    kernels::occupancy_point_gradient(g, a.mode, x.l, k, up, gp);
    for (int i = 0; i < 3; ++i) {
      out[i] += double(gp[i]);
      for (int j = 0; j < 3; ++j) out[3 + 3 * i + j] += double(gp[i]) * double(xm[j]);
    }
  });
}

// One level of the block tree: v[t] += v[t + s] for t < s (K interleaved values per thread slot,
// v[k * kBlock + t]).
template <int K>
PK_HD void tree_level(double* v, int t, int s) {
  for (int k = 0; k < K; ++k) v[k * kBlock + t] += v[k * kBlock + t + s];
}

// Per segment s: the sum of its blocks' partials in block order.
template <int K>
PK_HD void final_sum(const std::int32_t* first, const double* partial, int s, double* out) {
  for (int k = 0; k < K; ++k) {
    double acc = 0.0;
    for (std::int32_t b = first[s]; b < first[s + 1]; ++b) acc += partial[std::int64_t(b) * K + k];
    out[std::int64_t(s) * K + k] = acc;
  }
}

struct SumsPhase {
  PhaseArgs a;
  PK_HD void operator()(std::int64_t e, double* out) const { voxel_sums_element(a, e, out); }
};
struct GradientPhase {
  PhaseArgs a;
  PK_HD void operator()(std::int64_t e, double* out) const { gradient_element(a, e, out); }
};

template <int K, class F>
__global__ void block_sums_kernel(BlockTable t, F f, double* partial) {
  __shared__ double v[K * kBlock];
  const int tid = threadIdx.x;
  for (std::int64_t b = blockIdx.x; b < t.count; b += gridDim.x) {
    const std::int64_t e = t.begin[b] + tid;
    double x[K];
    if (e < t.end[b]) {
      f(e, x);
    } else {
      for (int k = 0; k < K; ++k) x[k] = 0.0;
    }
    for (int k = 0; k < K; ++k) v[k * kBlock + tid] = x[k];
    __syncthreads();
    for (int s = kBlock / 2; s > 0; s >>= 1) {
      if (tid < s) tree_level<K>(v, tid, s);
      __syncthreads();
    }
    if (tid == 0)
      for (int k = 0; k < K; ++k) partial[b * K + k] = v[k * kBlock];
    __syncthreads();
  }
}

// The same reduction on the host: each block's elements in ascending or descending order, then
// the same tree levels (each level's additions are independent, so their order is free).
template <int K, class F>
void emulate_block_sums(const BlockTable& t, const F& f, double* partial, bool reverse) {
  std::vector<double> v(K * kBlock);
  for (std::int64_t i = 0; i < t.count; ++i) {
    const std::int64_t b = reverse ? t.count - 1 - i : i;
    for (int j = 0; j < kBlock; ++j) {
      const int tid = reverse ? kBlock - 1 - j : j;
      const std::int64_t e = t.begin[b] + tid;
      double x[K];
      if (e < t.end[b]) {
        f(e, x);
      } else {
        for (int k = 0; k < K; ++k) x[k] = 0.0;
      }
      for (int k = 0; k < K; ++k) v[k * kBlock + tid] = x[k];
    }
    for (int s = kBlock / 2; s > 0; s >>= 1)
      for (int j = 0; j < s; ++j) tree_level<K>(v.data(), reverse ? s - 1 - j : j, s);
    for (int k = 0; k < K; ++k) partial[b * K + k] = v[k * kBlock];
  }
}

// Host block table of segments [seg_begin[s], seg_begin[s + 1]).
struct HostBlocks {
  std::vector<std::int32_t> seg, first;
  std::vector<std::int64_t> begin, end;
  void build(const std::vector<std::int64_t>& seg_begin) {
    seg.clear();
    begin.clear();
    end.clear();
    first.assign(1, 0);
    for (std::size_t s = 0; s + 1 < seg_begin.size(); ++s) {
      for (std::int64_t b = seg_begin[s]; b < seg_begin[s + 1]; b += kBlock) {
        seg.push_back(static_cast<std::int32_t>(s));
        begin.push_back(b);
        end.push_back(std::min<std::int64_t>(b + kBlock, seg_begin[s + 1]));
      }
      first.push_back(static_cast<std::int32_t>(seg.size()));
    }
  }
  BlockTable table() const {
    return {static_cast<std::int64_t>(seg.size()), seg.data(), begin.data(), end.data()};
  }
};

// A growable device array (contents not kept on growth).
template <typename T>
struct DeviceVec {
  T* ptr = nullptr;
  std::size_t cap = 0;
  DeviceVec() = default;
  DeviceVec(const DeviceVec&) = delete;
  DeviceVec& operator=(const DeviceVec&) = delete;
  ~DeviceVec() {
    if (ptr) release_status(cudaFree(ptr));
  }
  void reserve(std::size_t n) {
    if (n <= cap && ptr) return;
    // forgotten before the free is checked: a failing cudaFree (an earlier launch's error)
    // left a freed pointer that the next reserve reused (found by a review)
    T* old = ptr;
    ptr = nullptr;
    cap = 0;
    if (old) PK_CUDA_CHECK(cudaFree(old));
    PK_CUDA_CHECK(cudaMalloc(&ptr, std::max<std::size_t>(n, 1) * sizeof(T)));
    cap = std::max<std::size_t>(n, 1);
  }
  void upload(const std::vector<T>& v) {
    reserve(v.size());
    if (!v.empty())
      PK_CUDA_CHECK(cudaMemcpy(ptr, v.data(), v.size() * sizeof(T), cudaMemcpyHostToDevice));
  }
  void download(std::vector<T>& v, std::size_t n) const {
    v.resize(n);
    if (n) PK_CUDA_CHECK(cudaMemcpy(v.data(), ptr, n * sizeof(T), cudaMemcpyDeviceToHost));
  }
};

}  // namespace

struct CollisionLossCuda::Impl {
  int device = 0;
  bool emulate = false, reverse = false;
  int N = 0;
  kernels::VoxelizeMode mode;
  bool batch_sum = false;
  std::vector<std::int32_t> offsets;
  std::vector<float> radius;
  std::vector<kernels::VoxGrid> grids;
  double shift[3] = {0.0, 0.0, 0.0};  // the scene frame (CollisionSceneView::shift)
  std::vector<double> self_sum;
  std::vector<std::int64_t> vox_off;
  // scene arrays (host; on the GPU only until uploaded)
  std::vector<float> px, py, pz, w_in, w_surf, self, impen;
  HostBlocks sum_blocks;
  // per evaluation (host)
  std::vector<float> frames, coef;
  std::vector<std::int32_t> pair_obj, pair_grid;
  std::vector<std::int64_t> pair_elem, obj_elem;
  HostBlocks grad_blocks;
  std::vector<double> seg_out;
  // emulation's memory
  std::vector<std::uint64_t> key_self, key_other;
  std::vector<double> partial;
  // device memory
  struct DeviceMemory {
    DeviceVec<float> px, py, pz, w_in, w_surf, self, impen, frames, coef;
    DeviceVec<std::int32_t> offsets, pair_obj, pair_grid, sum_seg, sum_first, grad_seg, grad_first;
    DeviceVec<std::int64_t> vox_off, pair_elem, sum_begin, sum_end, grad_begin, grad_end;
    DeviceVec<kernels::VoxGrid> grids;
    DeviceVec<std::uint64_t> key_self, key_other;
    DeviceVec<double> partial, seg_out;
  };
  std::unique_ptr<DeviceMemory> dev;

  std::int64_t voxels() const { return vox_off.back(); }

  void pack(const CollisionSceneView& s) {
    N = s.N;
    mode = s.mode;
    batch_sum = s.batch_sum;
    offsets.assign(s.offsets, s.offsets + N + 1);
    radius.assign(s.radius, s.radius + N);
    grids.assign(s.grids, s.grids + N);
    for (int a = 0; a < 3; ++a) shift[a] = s.shift[a];
    self_sum.assign(s.self_sum, s.self_sum + N);
    const std::int64_t P = offsets[N];
    px.assign(s.px, s.px + P);
    py.assign(s.py, s.py + P);
    pz.assign(s.pz, s.pz + P);
    w_in.assign(s.w_in, s.w_in + P);
    w_surf.assign(s.w_surf, s.w_surf + P);
    vox_off.assign(1, 0);
    for (int m = 0; m < N; ++m)
      vox_off.push_back(vox_off.back() + std::int64_t{grids[m].n} * grids[m].n * grids[m].n);
    self.resize(voxels());
    impen.resize(voxels());
    for (int m = 0; m < N; ++m) {
      const std::int64_t b = vox_off[m], nv = vox_off[m + 1] - b;
      std::copy(s.self[m], s.self[m] + nv, self.begin() + b);
      // as the CPU's pass 1: other (or 0), then max with free when given
      for (std::int64_t k = 0; k < nv; ++k) {
        float v = s.other[m] ? s.other[m][k] : 0.0f;
        if (s.free[m]) v = std::max(v, s.free[m][k]);
        impen[b + k] = v;
      }
    }
    sum_blocks.build(vox_off);
  }

  void upload() {
    DeviceGuard guard(device);
    // filled in a local first: when an upload throws, what was allocated is freed here, on the
    // scene's device, before the guard restores the caller's
    auto mem = std::make_unique<DeviceMemory>();
    DeviceMemory& d = *mem;
    d.px.upload(px);
    d.py.upload(py);
    d.pz.upload(pz);
    d.w_in.upload(w_in);
    d.w_surf.upload(w_surf);
    d.self.upload(self);
    d.impen.upload(impen);
    d.offsets.upload(offsets);
    d.grids.upload(grids);
    d.vox_off.upload(vox_off);
    d.sum_seg.upload(sum_blocks.seg);
    d.sum_first.upload(sum_blocks.first);
    d.sum_begin.upload(sum_blocks.begin);
    d.sum_end.upload(sum_blocks.end);
    d.key_self.reserve(voxels());
    d.key_other.reserve(voxels());
    dev = std::move(mem);
    // the host copies are not needed any more
    for (auto* v : {&px, &py, &pz, &w_in, &w_surf, &self, &impen}) std::vector<float>().swap(*v);
  }

  // Frames and the (object, grid) pairs of this evaluation; returns the number of elements.
  std::int64_t plan(const double* poses) {
    frames.assign(12 * std::size_t(N), 0.0f);
    for (int n = 0; n < N; ++n) {
      const float q[4] = {float(poses[7 * n]), float(poses[7 * n + 1]), float(poses[7 * n + 2]),
                          float(poses[7 * n + 3])};
      kernels::rotation_from_quaternion(q, &frames[12 * n]);
      for (int a = 0; a < 3; ++a) frames[12 * n + 9 + a] = float(poses[7 * n + 4 + a] - shift[a]);
    }
    pair_obj.clear();
    pair_grid.clear();
    pair_elem.assign(1, 0);
    obj_elem.assign(1, 0);
    for (int o = 0; o < N; ++o) {
      const double c[3] = {frames[12 * o + 9], frames[12 * o + 10], frames[12 * o + 11]};
      for (int m = 0; m < N; ++m) {
        if (m != o && !kernels::sphere_reaches_grid(grids[m], c, radius[o], mode.half_window()))
          continue;
        pair_obj.push_back(o);
        pair_grid.push_back(m);
        pair_elem.push_back(pair_elem.back() + (offsets[o + 1] - offsets[o]));
      }
      obj_elem.push_back(pair_elem.back());
    }
    return pair_elem.back();
  }

  PhaseArgs host_args() {
    PhaseArgs a;
    a.N = N;
    a.mode = mode;
    a.px = px.data();
    a.py = py.data();
    a.pz = pz.data();
    a.w_in = w_in.data();
    a.w_surf = w_surf.data();
    a.offsets = offsets.data();
    a.grids = grids.data();
    a.vox_off = vox_off.data();
    a.self = self.data();
    a.impen = impen.data();
    a.frames = frames.data();
    a.coef = coef.data();
    a.npairs = static_cast<int>(pair_obj.size());
    a.pair_obj = pair_obj.data();
    a.pair_grid = pair_grid.data();
    a.pair_elem = pair_elem.data();
    a.key_self = key_self.data();
    a.key_other = key_other.data();
    return a;
  }

  PhaseArgs device_args() {
    DeviceMemory& d = *dev;
    PhaseArgs a;
    a.N = N;
    a.mode = mode;
    a.px = d.px.ptr;
    a.py = d.py.ptr;
    a.pz = d.pz.ptr;
    a.w_in = d.w_in.ptr;
    a.w_surf = d.w_surf.ptr;
    a.offsets = d.offsets.ptr;
    a.grids = d.grids.ptr;
    a.vox_off = d.vox_off.ptr;
    a.self = d.self.ptr;
    a.impen = d.impen.ptr;
    a.frames = d.frames.ptr;
    a.coef = d.coef.ptr;
    a.npairs = static_cast<int>(pair_obj.size());
    a.pair_obj = d.pair_obj.ptr;
    a.pair_grid = d.pair_grid.ptr;
    a.pair_elem = d.pair_elem.ptr;
    a.key_self = d.key_self.ptr;
    a.key_other = d.key_other.ptr;
    return a;
  }

  // Phases 1 and 2: the per-grid sums (3 per grid) into seg_out.
  void forward(std::int64_t E) {
    const std::int64_t V = voxels();
    if (emulate) {
      key_self.assign(V, kernels::kEmptyArgminKey);
      key_other.assign(V, kernels::kEmptyArgminKey);
      const PhaseArgs a = host_args();
      for (std::int64_t i = 0; i < E; ++i) scatter_element(a, reverse ? E - 1 - i : i);
      partial.assign(3 * sum_blocks.seg.size(), 0.0);
      emulate_block_sums<3>(sum_blocks.table(), SumsPhase{a}, partial.data(), reverse);
      seg_out.assign(3 * std::size_t(N), 0.0);
      for (int s = 0; s < N; ++s)
        final_sum<3>(sum_blocks.first.data(), partial.data(), s, seg_out.data());
      return;
    }
    DeviceMemory& d = *dev;
    d.frames.upload(frames);
    d.pair_obj.upload(pair_obj);
    d.pair_grid.upload(pair_grid);
    d.pair_elem.upload(pair_elem);
    PK_CUDA_CHECK(cudaMemset(d.key_self.ptr, 0xFF, V * sizeof(std::uint64_t)));
    PK_CUDA_CHECK(cudaMemset(d.key_other.ptr, 0xFF, V * sizeof(std::uint64_t)));
    const PhaseArgs a = device_args();
    parallel_for(E, [=] __device__(std::int64_t e) { scatter_element(a, e); });
    reduce<3>(SumsPhase{a}, sum_blocks, false, d.sum_seg, d.sum_first, d.sum_begin, d.sum_end);
  }

  // Phase 4 (coefficients in coef): the per-object accumulators (12 per object) into seg_out.
  void backward() {
    grad_blocks.build(obj_elem);
    if (emulate) {
      const PhaseArgs a = host_args();
      partial.assign(12 * grad_blocks.seg.size(), 0.0);
      emulate_block_sums<12>(grad_blocks.table(), GradientPhase{a}, partial.data(), reverse);
      seg_out.assign(12 * std::size_t(N), 0.0);
      for (int s = 0; s < N; ++s)
        final_sum<12>(grad_blocks.first.data(), partial.data(), s, seg_out.data());
      return;
    }
    DeviceMemory& d = *dev;
    d.coef.upload(coef);
    const PhaseArgs a = device_args();
    reduce<12>(GradientPhase{a}, grad_blocks, true, d.grad_seg, d.grad_first, d.grad_begin,
               d.grad_end);
  }

  // Block sums of f over the table (uploaded first when `upload_table`), then the per-segment
  // final pass, downloaded into seg_out (K per segment).
  template <int K, class F>
  void reduce(const F& f, const HostBlocks& hb, bool upload_table, DeviceVec<std::int32_t>& seg,
              DeviceVec<std::int32_t>& first, DeviceVec<std::int64_t>& begin,
              DeviceVec<std::int64_t>& end) {
    DeviceMemory& d = *dev;
    if (upload_table) {
      seg.upload(hb.seg);
      first.upload(hb.first);
      begin.upload(hb.begin);
      end.upload(hb.end);
    }
    const std::int64_t blocks = static_cast<std::int64_t>(hb.seg.size());
    d.partial.reserve(K * blocks);
    d.seg_out.reserve(K * std::size_t(N));
    const BlockTable t{blocks, seg.ptr, begin.ptr, end.ptr};
    const unsigned grid = static_cast<unsigned>(std::min<std::int64_t>(blocks, 65535));
    block_sums_kernel<K><<<grid, kBlock>>>(t, f, d.partial.ptr);
    PK_CUDA_CHECK(cudaGetLastError());
    const std::int32_t* fp = first.ptr;
    const double* pp = d.partial.ptr;
    double* out = d.seg_out.ptr;
    parallel_for(
        N, [=] __device__(std::int64_t s) { final_sum<K>(fp, pp, static_cast<int>(s), out); });
    d.seg_out.download(seg_out, K * std::size_t(N));
  }
};

CollisionLossCuda::CollisionLossCuda(const CollisionSceneView& scene, int device, bool emulate,
                                     bool reverse)
    : impl_(std::make_unique<Impl>()) {
  impl_->device = device;
  impl_->emulate = emulate;
  impl_->reverse = reverse;
  impl_->pack(scene);
  if (!emulate) impl_->upload();
}

CollisionLossCuda::~CollisionLossCuda() {
  if (impl_ && impl_->dev) {
    // free on the scene's device (restoring the caller's), errors dropped with their status
    // cleared (DeviceGuard): a failed switch left an error pending that the next launch check
    // reported as its own (found by a review)
    try {
      DeviceGuard g(impl_->device);
      impl_->dev.reset();
    } catch (...) {
      impl_->dev.reset();
      (void)cudaGetLastError();
    }
  }
}

double CollisionLossCuda::evaluate(const double* poses, double* grad, kernels::LossSums* sums) {
  Impl& s = *impl_;
  const int N = s.N;
  std::unique_ptr<DeviceGuard> guard;
  if (!s.emulate) guard = std::make_unique<DeviceGuard>(s.device);
  const std::int64_t E = s.plan(poses);
  s.forward(E);
  std::vector<kernels::LossSums> S(N);
  for (int m = 0; m < N; ++m) {
    S[m].pos_num = s.seg_out[3 * m];
    S[m].pos_den = s.seg_out[3 * m + 1];
    S[m].neg_num = s.seg_out[3 * m + 2];
    S[m].neg_den = s.self_sum[m];
  }
  // Loss and coefficients: the CPU backend's formulas (collision_loss_cpu.cpp, step 3).
  double loss = 0;
  std::vector<kernels::LossCoefficients> coef(N);
  auto mean_coefficients = [N](const kernels::LossSums& T) {
    kernels::LossCoefficients c;
    if (T.pos_den > 0) {
      c.a = 1.0 / (T.pos_den * N);
      c.b = -T.pos_num / (T.pos_den * T.pos_den * N);
    }
    if (T.neg_den > 0) c.c = -1.0 / (T.neg_den * N);
    return c;
  };
  if (s.batch_sum) {
    kernels::LossSums T;
    for (int m = 0; m < N; ++m) {
      T.pos_num += S[m].pos_num;
      T.pos_den += S[m].pos_den;
      T.neg_num += S[m].neg_num;
      T.neg_den += S[m].neg_den;
    }
    kernels::LossCoefficients c;
    if (T.pos_den > 0) {
      loss += T.pos_num / T.pos_den;
      c.a = 1.0 / T.pos_den;
      c.b = -T.pos_num / (T.pos_den * T.pos_den);
    }
    if (T.neg_den > 0) {
      loss -= T.neg_num / T.neg_den;
      c.c = -1.0 / T.neg_den;
    }
    for (int m = 0; m < N; ++m) coef[m] = c;
  } else {
    for (int m = 0; m < N; ++m) {
      if (S[m].pos_den > 0) loss += S[m].pos_num / S[m].pos_den / N;
      if (S[m].neg_den > 0) loss -= S[m].neg_num / S[m].neg_den / N;
      coef[m] = mean_coefficients(S[m]);
    }
  }
  if (sums) std::copy(S.begin(), S.end(), sums);
  if (!grad) return loss;
  s.coef.resize(3 * std::size_t(N));
  for (int m = 0; m < N; ++m) {
    s.coef[3 * m] = float(coef[m].a);
    s.coef[3 * m + 1] = float(coef[m].b);
    s.coef[3 * m + 2] = float(coef[m].c);
  }
  s.backward();
  for (int n = 0; n < N; ++n) {
    const double* acc = &s.seg_out[12 * std::size_t(n)];
    const double q[4] = {poses[7 * n], poses[7 * n + 1], poses[7 * n + 2], poses[7 * n + 3]};
    double gq[4] = {0, 0, 0, 0};
    kernels::quaternion_gradient(q, acc + 3, gq);
    for (int i = 0; i < 4; ++i) grad[7 * n + i] = gq[i];
    for (int i = 0; i < 3; ++i) grad[7 * n + 4 + i] = acc[i];
  }
  return loss;
}

}  // namespace cuda
}  // namespace pilekit
