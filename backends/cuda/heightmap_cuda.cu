// CUDA backend of the heightmap kernels: one thread per pixel (or point) evaluates the same
// kernels/heightmap.hpp functions as the CPU backend and folds its ordered height in with
// 32-bit atomicMax; max is order-independent, so the result is bit-identical to the CPU backend.
// The phases are functors with PK_HD call operators: with CudaRun::emulate they run on the host,
// one element after the other, on host memory (tests on machines without a GPU).

#include <vector>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/heightmap_cuda.hpp"
#include "backends/cuda/parallel_for.cuh"
#include "pilekit/buffer.hpp"

namespace pilekit {
namespace cuda {
namespace {

PK_HD void fold_point(unsigned int* hmax, unsigned int* mmax, std::int32_t cell, float value,
                      bool masked) {
  const unsigned int o = kernels::ordered_bits(value);
  atomic_max_u32(hmax + cell, o);
  if (masked) atomic_max_u32(mmax + cell, o);
}

// Element = pixel of one frame: its ordered height folded into its cell.
struct DepthPhase {
  kernels::HeightmapParams p;
  std::int64_t width;
  const std::uint16_t* du16;
  const float* df32;
  std::int64_t ds0, ds1;
  const std::uint8_t* mask;
  std::int64_t ms0, ms1;
  unsigned int *hmax, *mmax;
  PK_HD void operator()(std::int64_t k) const {
    const int v = static_cast<int>(k / width), u = static_cast<int>(k % width);
    const float z = du16 ? kernels::depth_u16_to_m(du16[v * ds0 + u * ds1], p.depth_scale)
                         : df32[v * ds0 + u * ds1];
    if (!kernels::depth_valid(z)) return;
    float value;
    const std::int32_t cell = kernels::cell_of_pixel(p, u, v, z, &value);
    if (cell < 0) return;
    fold_point(hmax, mmax, cell, value, mask && mask[v * ms0 + u * ms1]);
  }
};

// Element = point.
struct PointsPhase {
  kernels::HeightmapParams p;
  const float* xyz;
  std::int64_t s0, s1;
  const std::uint8_t* m;
  std::int64_t m0;
  unsigned int *hmax, *mmax;
  PK_HD void operator()(std::int64_t i) const {
    float value;
    const std::int32_t cell =
        kernels::cell_of_point(p, xyz[i * s0], xyz[i * s0 + s1], xyz[i * s0 + 2 * s1], &value);
    if (cell < 0) return;
    fold_point(hmax, mmax, cell, value, m && m[i * m0]);
  }
};

// Element = cell: the maxima to height, mask and observed.
struct FinalizePhase {
  const unsigned int *hmax, *mmax;
  std::int32_t cols;
  float* h;
  std::uint8_t* m;
  std::uint8_t* o;
  std::int64_t hs0, hs1, ms0, ms1, os0, os1;
  PK_HD void operator()(std::int64_t i) const {
    const std::int64_t r = i / cols, c = i % cols;
    float hv;
    std::uint8_t mv, ov;
    kernels::finalize_cell(hmax[i], mmax[i], &hv, &mv, &ov);
    h[r * hs0 + c * hs1] = hv;
    if (m) m[r * ms0 + c * ms1] = mv;
    if (o) o[r * os0 + c * os1] = ov;
  }
};

// The two per-cell maxima (all points, masked points) in one zeroed allocation.
struct Accumulators {
  Accumulators(Device dev, std::size_t cells) : cells(cells), mem(2 * cells, dev) {
    mem.zero();
    hmax = mem.data();
    mmax = hmax + cells;
  }
  std::size_t cells;
  DeviceBuffer<unsigned int> mem;
  unsigned int* hmax = nullptr;
  unsigned int* mmax = nullptr;
};

void finalize(const CudaRun& r, const Accumulators& a, const kernels::HeightmapParams& p,
              const HeightmapOutput& out) {
  run_phases(
      r, static_cast<std::int64_t>(a.cells),
      FinalizePhase{a.hmax, a.mmax, p.cols, out.height.data, out.mask.data, out.observed.data,
                    out.height.strides[0], out.height.strides[1], out.mask.strides[0],
                    out.mask.strides[1], out.observed.strides[0], out.observed.strides[1]});
  sync_phases(r);
}

// Element = cell of the difference: |dh| and state, the changed mask.
struct DifferencePhase {
  const float *b, *a;
  const std::uint8_t *eb, *ea;
  std::uint8_t* cm;
  std::int64_t cols, bs0, bs1, as0, as1, ebs0, ebs1, eas0, eas1, cs0, cs1;
  float threshold;
  float* adh;
  std::uint8_t* state;
  PK_HD void operator()(std::int64_t i) const {
    const std::int64_t v = i / cols, u = i % cols;
    const bool excluded = (eb && eb[v * ebs0 + u * ebs1]) || (ea && ea[v * eas0 + u * eas1]);
    int st;
    adh[i] = kernels::difference_cell(b[v * bs0 + u * bs1], a[v * as0 + u * as1], excluded,
                                      threshold, &st);
    state[i] = static_cast<std::uint8_t>(st);
    if (cm) cm[v * cs0 + u * cs1] = st == 2;
  }
};

}  // namespace

void heightmap_from_depth(const std::vector<DepthFrame>& frames,
                          const std::vector<kernels::HeightmapParams>& params,
                          const HeightmapOutput& out, const CudaRun& r) {
  const PhaseDevice scope(r, out.height.device.index());
  const kernels::HeightmapParams p0 = params.front();
  Accumulators acc(buffer_device(r, out.height.device),
                   static_cast<std::size_t>(p0.rows) * p0.cols);
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const DepthFrame& f = frames[i];
    const std::uint16_t* du16 = f.depth.u16.data;
    DepthPhase ph{};
    ph.p = params[i];
    ph.width = f.depth.cols();
    ph.du16 = du16;
    ph.df32 = f.depth.f32.data;
    ph.ds0 = du16 ? f.depth.u16.strides[0] : f.depth.f32.strides[0];
    ph.ds1 = du16 ? f.depth.u16.strides[1] : f.depth.f32.strides[1];
    ph.mask = f.mask.data;
    ph.ms0 = f.mask.strides[0];
    ph.ms1 = f.mask.strides[1];
    ph.hmax = acc.hmax;
    ph.mmax = acc.mmax;
    run_phases(r, f.depth.rows() * ph.width, ph);
  }
  finalize(r, acc, p0, out);
}

void heightmap_from_points(PointsView<const float> points, ArrayView<const std::uint8_t> mask,
                           const kernels::HeightmapParams& p, const HeightmapOutput& out,
                           const CudaRun& r) {
  const PhaseDevice scope(r, out.height.device.index());
  Accumulators acc(buffer_device(r, out.height.device), static_cast<std::size_t>(p.rows) * p.cols);
  run_phases(r, points.shape[0],
             PointsPhase{p, points.data, points.strides[0], points.strides[1], mask.data,
                         mask.strides[0], acc.hmax, acc.mmax});
  finalize(r, acc, p, out);
}

kernels::DifferenceSums heightmap_difference(ImageView<const float> before,
                                             ImageView<const float> after,
                                             ImageView<const std::uint8_t> ex_before,
                                             ImageView<const std::uint8_t> ex_after,
                                             float threshold, ImageView<std::uint8_t> changed_mask,
                                             const CudaRun& r) {
  const PhaseDevice scope(r, before.device.index());
  const std::int64_t rows = before.shape[0], cols = before.shape[1], n = rows * cols;
  // Per-cell |dh| and state on the device (the shared kernel), then a fixed-order double sum on
  // the host, the same order as the CPU backend, so both report identical figures.
  const Device dev = buffer_device(r, before.device);
  DeviceBuffer<float> adh(static_cast<std::size_t>(n), dev);
  DeviceBuffer<std::uint8_t> state(static_cast<std::size_t>(n), dev);
  std::vector<float> h_adh(static_cast<std::size_t>(n));
  std::vector<std::uint8_t> h_state(static_cast<std::size_t>(n));
  DifferencePhase ph{};
  ph.b = before.data;
  ph.a = after.data;
  ph.eb = ex_before.data;
  ph.ea = ex_after.data;
  ph.cm = changed_mask.data;
  ph.cols = cols;
  ph.bs0 = before.strides[0];
  ph.bs1 = before.strides[1];
  ph.as0 = after.strides[0];
  ph.as1 = after.strides[1];
  ph.ebs0 = ex_before.strides[0];
  ph.ebs1 = ex_before.strides[1];
  ph.eas0 = ex_after.strides[0];
  ph.eas1 = ex_after.strides[1];
  ph.cs0 = changed_mask.strides[0];
  ph.cs1 = changed_mask.strides[1];
  ph.threshold = threshold;
  ph.adh = adh.data();
  ph.state = state.data();
  run_phases(r, n, ph);
  adh.copy_to_host(h_adh.data(), static_cast<std::size_t>(n));
  state.copy_to_host(h_state.data(), static_cast<std::size_t>(n));
  kernels::DifferenceSums sums;
  for (std::int64_t i = 0; i < n; ++i) sums.add(h_state[i], h_adh[i]);
  return sums;
}

}  // namespace cuda
}  // namespace pilekit
