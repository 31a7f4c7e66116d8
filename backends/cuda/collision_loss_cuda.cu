// CUDA backend of the differentiable voxelization: one thread per point runs the same
// kernels/collision_loss.hpp window walk as the CPU and folds (squared distance, point id) into
// each voxel with a 64-bit atomicMin on the packed key (kernels::pack_argmin_key): min is
// order-independent and the key orders ties by the smallest id, so the arg-min equals the CPU's
// sequential scan whatever the scheduling. The backward pass is a gather (each point sums the
// voxels of its own window whose arg-min it is), so it needs no float atomics either.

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
  ~DeviceArray() { cudaFree(ptr); }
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
    for (std::int64_t i = 0; i < n; ++i)
      PK_CUDA_CHECK(
          cudaMemcpy(&s[i], sdf.data + i * sdf.strides[0], sizeof(float), cudaMemcpyDeviceToHost));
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

__device__ __forceinline__ void unpack(std::uint64_t key, float* d2, std::int32_t* id) {
  if (key == kernels::kEmptyArgminKey) {
    *d2 = 4.0f;
    *id = kernels::kNoPoint;
    return;
  }
  const std::uint32_t bits = static_cast<std::uint32_t>(key >> 32);
  memcpy(d2, &bits, sizeof(float));
  *id = static_cast<std::int32_t>(key & 0xFFFFFFFFu);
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
  PK_CUDA_CHECK(cudaDeviceSynchronize());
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
  PK_CUDA_CHECK(cudaDeviceSynchronize());
}

}  // namespace cuda
}  // namespace pilekit
