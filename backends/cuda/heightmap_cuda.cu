// CUDA backend of the heightmap kernels: one thread per pixel (or point) evaluates the same
// kernels/heightmap.hpp functions as the CPU backend and folds its ordered height in with
// 32-bit atomicMax; max is order-independent, so the result is bit-identical to the CPU backend.

#include <vector>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/heightmap_cuda.hpp"
#include "backends/cuda/parallel_for.cuh"

namespace pilekit {
namespace cuda {
namespace {

__device__ __forceinline__ void fold_point(unsigned int* hmax, unsigned int* mmax,
                                           std::int32_t cell, float value, bool masked) {
  const unsigned int o = kernels::ordered_bits(value);
  atomicMax(hmax + cell, o);
  if (masked) atomicMax(mmax + cell, o);
}

// The two per-cell maxima (all points, masked points) in one zeroed device allocation.
struct Accumulators {
  explicit Accumulators(std::size_t cells) : cells(cells) {
    PK_CUDA_CHECK(cudaMalloc(&hmax, 2 * cells * sizeof(unsigned int)));
    const cudaError_t s = cudaMemsetAsync(hmax, 0, 2 * cells * sizeof(unsigned int));
    if (s != cudaSuccess) {
      release_status(cudaFree(hmax));
      PK_CUDA_CHECK(s);
    }
    mmax = hmax + cells;
  }
  ~Accumulators() { release_status(cudaFree(hmax)); }
  Accumulators(const Accumulators&) = delete;
  Accumulators& operator=(const Accumulators&) = delete;
  unsigned int* hmax = nullptr;
  unsigned int* mmax = nullptr;
  std::size_t cells;
};

void finalize(const Accumulators& a, const kernels::HeightmapParams& p,
              const HeightmapOutput& out) {
  const unsigned int* hmax = a.hmax;
  const unsigned int* mmax = a.mmax;
  const std::int32_t cols = p.cols;
  float* h = out.height.data;
  std::uint8_t* m = out.mask.data;
  std::uint8_t* o = out.observed.data;
  const std::int64_t hs0 = out.height.strides[0], hs1 = out.height.strides[1];
  const std::int64_t ms0 = out.mask.strides[0], ms1 = out.mask.strides[1];
  const std::int64_t os0 = out.observed.strides[0], os1 = out.observed.strides[1];
  parallel_for(static_cast<std::int64_t>(a.cells), [=] __device__(std::int64_t i) {
    const std::int64_t r = i / cols, c = i % cols;
    float hv;
    std::uint8_t mv, ov;
    kernels::finalize_cell(hmax[i], mmax[i], &hv, &mv, &ov);
    h[r * hs0 + c * hs1] = hv;
    if (m) m[r * ms0 + c * ms1] = mv;
    if (o) o[r * os0 + c * os1] = ov;
  });
  PK_CUDA_CHECK(cudaDeviceSynchronize());
}

}  // namespace

void heightmap_from_depth(const std::vector<DepthFrame>& frames,
                          const std::vector<kernels::HeightmapParams>& params,
                          const HeightmapOutput& out) {
  DeviceGuard guard(out.height.device.index());
  const kernels::HeightmapParams p0 = params.front();
  Accumulators acc(static_cast<std::size_t>(p0.rows) * p0.cols);
  unsigned int* hmax = acc.hmax;
  unsigned int* mmax = acc.mmax;
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const DepthFrame& f = frames[i];
    const kernels::HeightmapParams p = params[i];
    const std::int64_t width = f.depth.cols();
    const std::uint16_t* du16 = f.depth.u16.data;
    const float* df32 = f.depth.f32.data;
    const std::int64_t ds0 = du16 ? f.depth.u16.strides[0] : f.depth.f32.strides[0];
    const std::int64_t ds1 = du16 ? f.depth.u16.strides[1] : f.depth.f32.strides[1];
    const std::uint8_t* mask = f.mask.data;
    const std::int64_t ms0 = f.mask.strides[0], ms1 = f.mask.strides[1];
    parallel_for(f.depth.rows() * width, [=] __device__(std::int64_t k) {
      const int v = static_cast<int>(k / width), u = static_cast<int>(k % width);
      const float z = du16 ? kernels::depth_u16_to_m(du16[v * ds0 + u * ds1], p.depth_scale)
                           : df32[v * ds0 + u * ds1];
      if (!kernels::depth_valid(z)) return;
      float value;
      const std::int32_t cell = kernels::cell_of_pixel(p, u, v, z, &value);
      if (cell < 0) return;
      fold_point(hmax, mmax, cell, value, mask && mask[v * ms0 + u * ms1]);
    });
  }
  finalize(acc, p0, out);
}

void heightmap_from_points(PointsView<const float> points, ArrayView<const std::uint8_t> mask,
                           const kernels::HeightmapParams& p, const HeightmapOutput& out) {
  DeviceGuard guard(out.height.device.index());
  Accumulators acc(static_cast<std::size_t>(p.rows) * p.cols);
  unsigned int* hmax = acc.hmax;
  unsigned int* mmax = acc.mmax;
  const float* xyz = points.data;
  const std::int64_t s0 = points.strides[0], s1 = points.strides[1];
  const std::uint8_t* m = mask.data;
  const std::int64_t m0 = mask.strides[0];
  parallel_for(points.shape[0], [=] __device__(std::int64_t i) {
    float value;
    const std::int32_t cell =
        kernels::cell_of_point(p, xyz[i * s0], xyz[i * s0 + s1], xyz[i * s0 + 2 * s1], &value);
    if (cell < 0) return;
    fold_point(hmax, mmax, cell, value, m && m[i * m0]);
  });
  finalize(acc, p, out);
}

kernels::DifferenceSums heightmap_difference(ImageView<const float> before,
                                             ImageView<const float> after,
                                             ImageView<const std::uint8_t> ex_before,
                                             ImageView<const std::uint8_t> ex_after,
                                             float threshold,
                                             ImageView<std::uint8_t> changed_mask) {
  DeviceGuard guard(before.device.index());
  const std::int64_t rows = before.shape[0], cols = before.shape[1], n = rows * cols;
  // Per-cell |dh| and state on the device (the shared kernel), then a fixed-order double sum on
  // the host, the same order as the CPU backend, so both report identical figures.
  float* adh = nullptr;
  std::uint8_t* state = nullptr;
  PK_CUDA_CHECK(cudaMalloc(&adh, n * sizeof(float)));
  const cudaError_t s = cudaMalloc(&state, n);
  if (s != cudaSuccess) {
    release_status(cudaFree(adh));
    PK_CUDA_CHECK(s);
  }
  std::vector<float> h_adh;
  std::vector<std::uint8_t> h_state;
  try {
    h_adh.resize(n);
    h_state.resize(n);
    const float* b = before.data;
    const float* a = after.data;
    const std::uint8_t* eb = ex_before.data;
    const std::uint8_t* ea = ex_after.data;
    std::uint8_t* cm = changed_mask.data;
    const std::int64_t bs0 = before.strides[0], bs1 = before.strides[1], as0 = after.strides[0],
                       as1 = after.strides[1];
    const std::int64_t ebs0 = ex_before.strides[0], ebs1 = ex_before.strides[1];
    const std::int64_t eas0 = ex_after.strides[0], eas1 = ex_after.strides[1];
    const std::int64_t cs0 = changed_mask.strides[0], cs1 = changed_mask.strides[1];
    parallel_for(n, [=] __device__(std::int64_t i) {
      const std::int64_t v = i / cols, u = i % cols;
      const bool excluded = (eb && eb[v * ebs0 + u * ebs1]) || (ea && ea[v * eas0 + u * eas1]);
      int st;
      adh[i] = kernels::difference_cell(b[v * bs0 + u * bs1], a[v * as0 + u * as1], excluded,
                                        threshold, &st);
      state[i] = static_cast<std::uint8_t>(st);
      if (cm) cm[v * cs0 + u * cs1] = st == 2;
    });
    PK_CUDA_CHECK(cudaMemcpy(h_adh.data(), adh, n * sizeof(float), cudaMemcpyDeviceToHost));
    PK_CUDA_CHECK(cudaMemcpy(h_state.data(), state, n, cudaMemcpyDeviceToHost));
  } catch (...) {
    release_status(cudaFree(adh));
    release_status(cudaFree(state));
    throw;
  }
  release_status(cudaFree(adh));
  release_status(cudaFree(state));
  kernels::DifferenceSums sums;
  for (std::int64_t i = 0; i < n; ++i) sums.add(h_state[i], h_adh[i]);
  return sums;
}

}  // namespace cuda
}  // namespace pilekit
