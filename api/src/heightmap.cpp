// Heightmap operations: validate every argument, convert to kernel parameters, pick the backend.

#include "pilekit/heightmap.hpp"

#include <cmath>
#include <new>
#include <utility>

#include "api/src/heightmap_cuda_emulated.hpp"
#include "api/src/validate.hpp"
#include "backends/cpu/heightmap_cpu.hpp"
#include "pilekit/buffer.hpp"
#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/cuda_runtime_api.hpp"
#include "backends/cuda/heightmap_cuda.hpp"
#endif

namespace pilekit {

using detail::fail;
using detail::str;

HeightmapSpec HeightmapSpec::safepicking(double grasp_x, double grasp_y) {
  HeightmapSpec s;
  s.center_x = grasp_x;
  s.center_y = grasp_y;
  return s;
}

HeightmapSpec HeightmapSpec::reorientbot(double pile_x, double pile_y) {
  HeightmapSpec s;
  s.center_x = pile_x;
  s.center_y = pile_y;
  s.z_min = 0.0;
  s.z_max = 0.5;
  s.value_mode = ValueMode::kAbsoluteZ;
  return s;
}

namespace {
// HeightmapCudaEmulation's state on this thread: 0 none, 1 ascending, 2 descending.
thread_local int g_cuda_emulation = 0;
}  // namespace

detail::HeightmapCudaEmulation::HeightmapCudaEmulation(bool reverse) : previous_(g_cuda_emulation) {
#ifndef PILEKIT_HAS_CUDA
  (void)reverse;
  fail(ErrorCode::kUnsupported, "HeightmapCudaEmulation: pilekit was built without CUDA");
#else
  g_cuda_emulation = reverse ? 2 : 1;
#endif
}
detail::HeightmapCudaEmulation::~HeightmapCudaEmulation() { g_cuda_emulation = previous_; }

namespace {

// True where the CPU backend runs the call: host views, and no HeightmapCudaEmulation.
bool on_cpu_backend(Device dev) { return dev.is_cpu() && g_cuda_emulation == 0; }

#ifdef PILEKIT_HAS_CUDA
// How a CUDA backend call runs: on the GPU, or emulated for a CPU call under the test hook.
cuda::CudaRun cuda_run(Device dev) {
  cuda::CudaRun r;
  r.emulate = dev.is_cpu();
  r.reverse = g_cuda_emulation == 2;
  return r;
}
#endif

constexpr int kMaxSide = 16384;
constexpr std::int64_t kMaxCells = std::int64_t{1}
                                   << 22;  // 2048 x 2048; cell indices stay exact in float

void check_spec(const HeightmapSpec& s) {
  detail::check_finite(s.center_x, "spec.center_x");
  detail::check_finite(s.center_y, "spec.center_y");
  detail::check_positive(s.cell_size, "spec.cell_size");
  if (s.rows <= 0) fail(ErrorCode::kInvalidArgument, "spec.rows must be >= 1, got " + str(s.rows));
  if (s.cols <= 0) fail(ErrorCode::kInvalidArgument, "spec.cols must be >= 1, got " + str(s.cols));
  if (s.rows > kMaxSide || s.cols > kMaxSide || std::int64_t{s.rows} * s.cols > kMaxCells)
    fail(ErrorCode::kResourceLimit,
         "spec.rows x spec.cols = " + str(s.rows) + " x " + str(s.cols) +
             " exceeds the limit (each side <= 16384, at most 2^22 cells)");
  detail::check_finite(s.z_min, "spec.z_min");
  detail::check_finite(s.z_max, "spec.z_max");
  if (!(s.z_max > s.z_min))
    fail(ErrorCode::kInvalidArgument,
         "spec.z_max (" + str(s.z_max) + ") must be > spec.z_min (" + str(s.z_min) + ")");
  // the kernels use them as float32: finite there, and still ordered (found by a review: z_min =
  // -1e39 became -inf and every height +inf; z_max = z_min + 1e-10 gave an empty heightmap)
  if (!(std::fabs(s.z_min) <= 1e30 && std::fabs(s.z_max) <= 1e30))
    fail(ErrorCode::kInvalidArgument, "spec.z_min / spec.z_max must be within +-1e30 m (float32)");
  if (!(static_cast<float>(s.z_max) > static_cast<float>(s.z_min)))
    fail(ErrorCode::kInvalidArgument, "spec.z_max (" + str(s.z_max) + ") must be > spec.z_min (" +
                                          str(s.z_min) + ") in float32 too");
  if (!(s.cell_size >= 1e-9 && s.cell_size <= 1e9))
    fail(ErrorCode::kInvalidArgument,
         "spec.cell_size must be in [1e-9, 1e9] m, got " + str(s.cell_size));
  const double half_x = 0.5 * s.cols * s.cell_size, half_y = 0.5 * s.rows * s.cell_size;
  if (!(std::fabs(s.center_x) + half_x < 1e30 && std::fabs(s.center_y) + half_y < 1e30))
    fail(ErrorCode::kInvalidArgument, "spec extent does not fit in float32");
  // (any other value read as kAbsoluteZ before; found by a review)
  if (s.value_mode != ValueMode::kRelativeToZMin && s.value_mode != ValueMode::kAbsoluteZ)
    fail(ErrorCode::kInvalidArgument,
         "spec.value_mode is " + str(static_cast<int>(s.value_mode)) + ", not a ValueMode");
}

// Checks the outputs and returns their common device.
Device check_output(const HeightmapOutput& out, const HeightmapSpec& s) {
  detail::check_view(out.height, "out.height");
  detail::check_shape(out.height, s.rows, s.cols, "out.height");
  const Device dev = out.height.device;
  // (the memory itself: host memory labelled cuda:0 faulted the kernel; found by a review)
  detail::check_device(out.height, dev, "out.height");
  if (!out.mask.empty()) {
    detail::check_view(out.mask, "out.mask");
    detail::check_shape(out.mask, s.rows, s.cols, "out.mask");
    detail::check_device(out.mask, dev, "out.mask");
  }
  if (!out.observed.empty()) {
    detail::check_view(out.observed, "out.observed");
    detail::check_shape(out.observed, s.rows, s.cols, "out.observed");
    detail::check_device(out.observed, dev, "out.observed");
  }
  return dev;
}

kernels::HeightmapParams grid_params(const HeightmapSpec& s) {
  kernels::HeightmapParams p{};
  p.x_min = static_cast<float>(s.center_x - 0.5 * s.cols * s.cell_size);
  p.y_min = static_cast<float>(s.center_y - 0.5 * s.rows * s.cell_size);
  p.inv_cell = static_cast<float>(1.0 / s.cell_size);
  p.z_min = static_cast<float>(s.z_min);
  p.z_max = static_cast<float>(s.z_max);
  p.value_offset = s.value_mode == ValueMode::kRelativeToZMin ? p.z_min : 0.0f;
  p.rows = s.rows;
  p.cols = s.cols;
  return p;
}

kernels::HeightmapParams frame_params(const DepthFrame& f, const HeightmapSpec& s) {
  kernels::HeightmapParams p = grid_params(s);
  p.fx = static_cast<float>(f.intrinsics.fx);
  p.fy = static_cast<float>(f.intrinsics.fy);
  p.cx = static_cast<float>(f.intrinsics.cx);
  p.cy = static_cast<float>(f.intrinsics.cy);
  p.depth_scale = static_cast<float>(f.depth.depth_scale);
  const Eigen::Matrix4d& M = f.T_W_C.matrix();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) p.r[3 * i + j] = static_cast<float>(M(i, j));
    p.t[i] = static_cast<float>(M(i, 3));
  }
  return p;
}

// The kernels run in float32: values that pass the double checks but under- or overflow there
// (fx = 1e-300, a translation of 1e300, ...) are refused here, naming the argument.
bool normal_float(float v) { return std::isfinite(v) && std::fabs(v) >= 1e-30f; }
// (depth_scale only matters for uint16 depth)
void check_float32(const kernels::HeightmapParams& p, const std::string& name,
                   bool uses_depth_scale) {
  if (!normal_float(p.fx) || !normal_float(p.fy))
    fail(ErrorCode::kInvalidArgument, name + ".intrinsics.fx/fy is out of float32 range");
  if (!std::isfinite(p.cx) || !std::isfinite(p.cy))
    fail(ErrorCode::kInvalidArgument, name + ".intrinsics.cx/cy is out of float32 range");
  if (uses_depth_scale && !normal_float(p.depth_scale))
    fail(ErrorCode::kInvalidArgument, name + ".depth.depth_scale is out of float32 range");
  for (float t : p.t)
    if (!std::isfinite(t) || std::fabs(t) > 1e15f)
      fail(ErrorCode::kInvalidArgument,
           name + ".T_W_C translation is out of range (|t| <= 1e15 m)");
}

// Runs `build` (which fills out.height/out.mask and an observed grid), then the optional hole
// filling, which needs the observed grid even when the caller did not ask for it.
template <typename Build>
void build_with_holes(const HeightmapSpec& spec, Device dev, const HeightmapOutput& out,
                      Build&& build);

// Running out of host memory (the per-chunk point lists of very wide images, the hole filling's
// system) is kOutOfMemory, not std::bad_alloc (found by a review).
template <typename Build>
void build_heightmap(const HeightmapSpec& spec, Device dev, const HeightmapOutput& out,
                     Build&& build) {
  try {
    build_with_holes(spec, dev, out, std::forward<Build>(build));
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory,
         "heightmap: out of host memory (the outputs may be partly "
         "written)");
  }
}

template <typename Build>
void build_with_holes(const HeightmapSpec& spec, Device dev, const HeightmapOutput& out,
                      Build&& build) {
  if (!spec.fill_holes) {
    build(out);
    return;
  }
  HeightmapOutput o = out;
  DeviceBuffer<std::uint8_t> observed_tmp;
  if (o.observed.empty()) {
    observed_tmp = DeviceBuffer<std::uint8_t>(static_cast<std::size_t>(spec.rows) * spec.cols, dev);
    o.observed = observed_tmp.image(spec.rows, spec.cols);
  }
  build(o);
  if (dev.is_cpu()) {
    fill_heightmap_holes(o.height, o.observed);
    return;
  }
#ifdef PILEKIT_HAS_CUDA
  // Hole filling is a host sparse solve: round-trip the two grids through host memory.
  const std::size_t rows = spec.rows, cols = spec.cols;
  std::vector<float> h(rows * cols);
  std::vector<std::uint8_t> ob(rows * cols);
  // (one row: its stride is free and may be below the width, which cudaMemcpy2D refuses)
  const std::size_t hp = rows == 1 ? cols : static_cast<std::size_t>(o.height.strides[0]);
  const std::size_t op = rows == 1 ? cols : static_cast<std::size_t>(o.observed.strides[0]);
  cuda::copy_2d_device_to_host(h.data(), cols * sizeof(float), o.height.data, hp * sizeof(float),
                               cols * sizeof(float), rows, dev.index());
  cuda::copy_2d_device_to_host(ob.data(), cols, o.observed.data, op, cols, rows, dev.index());
  fill_heightmap_holes(image_view(h.data(), spec.rows, spec.cols),
                       image_view<const std::uint8_t>(ob.data(), spec.rows, spec.cols));
  cuda::copy_2d_host_to_device(o.height.data, hp * sizeof(float), h.data(), cols * sizeof(float),
                               cols * sizeof(float), rows, dev.index());
#endif
}

void check_fill_holes_on(Device dev, const HeightmapSpec& spec, const HeightmapOutput& out) {
  if (spec.fill_holes && dev.is_cuda() &&
      (out.height.strides[1] != 1 || (!out.observed.empty() && out.observed.strides[1] != 1)))
    fail(ErrorCode::kUnsupported,
         "spec.fill_holes on a CUDA device needs out.height and out.observed with "
         "strides[1] == 1");
}

}  // namespace

void heightmap_from_depth(const std::vector<DepthFrame>& frames, const HeightmapSpec& spec,
                          const HeightmapOutput& out) {
  check_spec(spec);
  const Device dev = check_output(out, spec);
  detail::check_device_usable(Op::kHeightmapFromDepth, dev, "out.height");
  check_fill_holes_on(dev, spec, out);
  if (frames.empty())
    fail(ErrorCode::kInvalidArgument, "frames is empty (need at least one depth view)");
  std::vector<kernels::HeightmapParams> params;
  params.reserve(frames.size());
  for (std::size_t i = 0; i < frames.size(); ++i) {
    const DepthFrame& f = frames[i];
    const std::string name = "frames[" + str(i) + "]";
    const bool has_u16 = !f.depth.u16.empty(), has_f32 = !f.depth.f32.empty();
    if (has_u16 == has_f32)
      fail(has_u16 ? ErrorCode::kInvalidArgument : ErrorCode::kNullPointer,
           name + ".depth must hold exactly one of a uint16 or a float32 image");
    if (has_u16) {
      detail::check_view(f.depth.u16, name + ".depth");
      detail::check_device(f.depth.u16, dev, name + ".depth");
      detail::check_positive(f.depth.depth_scale, (name + ".depth.depth_scale").c_str());
    } else {
      detail::check_view(f.depth.f32, name + ".depth");
      detail::check_device(f.depth.f32, dev, name + ".depth");
    }
    if (!f.mask.empty()) {
      detail::check_view(f.mask, name + ".mask");
      detail::check_shape(f.mask, f.depth.rows(), f.depth.cols(), name + ".mask");
      detail::check_device(f.mask, dev, name + ".mask");
    }
    detail::check_intrinsics(f.intrinsics, name + ".intrinsics");
    detail::check_rigid(f.T_W_C, name + ".T_W_C");
    params.push_back(frame_params(f, spec));
    check_float32(params.back(), name, has_u16);
  }
  build_heightmap(spec, dev, out, [&](const HeightmapOutput& o) {
    if (on_cpu_backend(dev)) {
      cpu::heightmap_from_depth(frames, params, o);
    } else {
#ifdef PILEKIT_HAS_CUDA
      cuda::heightmap_from_depth(frames, params, o, cuda_run(dev));
#endif
    }
  });
}

void heightmap_from_points(PointsView<const float> points_W,
                           ArrayView<const std::uint8_t> point_mask, const HeightmapSpec& spec,
                           const HeightmapOutput& out) {
  check_spec(spec);
  const Device dev = check_output(out, spec);
  detail::check_device_usable(Op::kHeightmapFromPoints, dev, "out.height");
  check_fill_holes_on(dev, spec, out);
  // (before check_view: an empty std::vector's data() is null, and the documented
  // kInvalidArgument came back as kNullPointer; found by a review)
  if (points_W.shape[0] == 0) fail(ErrorCode::kInvalidArgument, "points_W is empty (n = 0)");
  detail::check_view(points_W, "points_W");
  if (points_W.shape[1] != 3)
    fail(ErrorCode::kShapeMismatch, "points_W must be n x 3, got n x " + str(points_W.shape[1]));
  detail::check_device(points_W, dev, "points_W");
  if (!point_mask.empty()) {
    detail::check_view(point_mask, "point_mask");
    if (point_mask.shape[0] != points_W.shape[0])
      fail(ErrorCode::kShapeMismatch, "point_mask has " + str(point_mask.shape[0]) +
                                          " entries for " + str(points_W.shape[0]) + " points");
    detail::check_device(point_mask, dev, "point_mask");
  }
  const kernels::HeightmapParams p = grid_params(spec);
  build_heightmap(spec, dev, out, [&](const HeightmapOutput& o) {
    if (on_cpu_backend(dev)) {
      cpu::heightmap_from_points(points_W, point_mask, p, o);
    } else {
#ifdef PILEKIT_HAS_CUDA
      cuda::heightmap_from_points(points_W, point_mask, p, o, cuda_run(dev));
#endif
    }
  });
}

HeightmapOutput Heightmap::view() {
  return {image_view(height.data(), spec.rows, spec.cols),
          image_view(mask.data(), spec.rows, spec.cols),
          image_view(observed.data(), spec.rows, spec.cols)};
}

namespace {
Heightmap allocate(const HeightmapSpec& spec) {
  check_spec(spec);
  Heightmap h;
  h.spec = spec;
  const std::size_t n = static_cast<std::size_t>(spec.rows) * spec.cols;
  h.height.assign(n, 0.0f);
  h.mask.assign(n, 0);
  h.observed.assign(n, 0);
  return h;
}
}  // namespace

// (allocate's std::bad_alloc escaped raw; found by a review)
Heightmap make_heightmap(const std::vector<DepthFrame>& frames, const HeightmapSpec& spec) {
  Heightmap h = detail::out_of_memory_as_error("make_heightmap", [&] { return allocate(spec); });
  heightmap_from_depth(frames, spec, h.view());
  return h;
}

Heightmap make_heightmap(PointsView<const float> points_W, ArrayView<const std::uint8_t> point_mask,
                         const HeightmapSpec& spec) {
  Heightmap h = detail::out_of_memory_as_error("make_heightmap", [&] { return allocate(spec); });
  heightmap_from_points(points_W, point_mask, spec, h.view());
  return h;
}

HeightmapDifference heightmap_difference(ImageView<const float> before,
                                         ImageView<const float> after,
                                         ImageView<const std::uint8_t> exclude_before,
                                         ImageView<const std::uint8_t> exclude_after,
                                         double cell_size, double threshold,
                                         ImageView<std::uint8_t> changed_mask) {
  detail::check_view(before, "before");
  const Device dev = before.device;
  detail::check_device(before, dev, "before");  // (the memory itself; found by a review)
  detail::check_device_usable(Op::kHeightmapDifference, dev, "before");
  const std::int64_t rows = before.shape[0], cols = before.shape[1];
  detail::check_view(after, "after");
  detail::check_shape(after, rows, cols, "after");
  detail::check_device(after, dev, "after");
  if (!exclude_before.empty()) {
    detail::check_view(exclude_before, "exclude_before");
    detail::check_shape(exclude_before, rows, cols, "exclude_before");
    detail::check_device(exclude_before, dev, "exclude_before");
  }
  if (!exclude_after.empty()) {
    detail::check_view(exclude_after, "exclude_after");
    detail::check_shape(exclude_after, rows, cols, "exclude_after");
    detail::check_device(exclude_after, dev, "exclude_after");
  }
  if (!changed_mask.empty()) {
    detail::check_view(changed_mask, "changed_mask");
    detail::check_shape(changed_mask, rows, cols, "changed_mask");
    detail::check_device(changed_mask, dev, "changed_mask");
  }
  detail::check_positive(cell_size, "cell_size");
  if (!(std::isfinite(threshold) && threshold >= 0))
    fail(ErrorCode::kInvalidArgument, "threshold must be finite and >= 0, got " + str(threshold));
  kernels::DifferenceSums sums;
  const float thr = static_cast<float>(threshold);
  if (on_cpu_backend(dev)) {
    sums =
        cpu::heightmap_difference(before, after, exclude_before, exclude_after, thr, changed_mask);
  } else {
#ifdef PILEKIT_HAS_CUDA
    // (its host copies of the per-cell values can run out of memory; the CPU path allocates
    // nothing)
    sums = detail::out_of_memory_as_error("heightmap_difference", [&] {
      return cuda::heightmap_difference(before, after, exclude_before, exclude_after, thr,
                                        changed_mask, cuda_run(dev));
    });
#endif
  }
  HeightmapDifference r;
  r.changed_cells = sums.changed;
  r.compared_cells = sums.compared;
  r.volume_litres = sums.sum_abs_dh * cell_size * cell_size * 1000.0;
  r.changed_fraction_percent =
      sums.compared ? 100.0 * static_cast<double>(sums.changed) / sums.compared : 0.0;
  return r;
}

}  // namespace pilekit
