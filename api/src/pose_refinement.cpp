// Collision loss, voxelization and pose refinement: validate every argument, pack the scene for
// the kernels, dispatch to the backend.

#include "pilekit/pose_refinement.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <exception>
#include <functional>
#include <memory>
#include <mutex>

#include "api/src/pose_refinement_cuda.hpp"
#include "api/src/validate.hpp"
#include "backends/cpu/collision_loss_cpu.hpp"
#include "backends/cpu/parallel_for.hpp"
#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/collision_loss_cuda.hpp"
#endif

namespace pilekit {

using detail::fail;
using detail::str;

VoxelGridSpec VoxelGridSpec::centered(const Eigen::Vector3d& center, double pitch, int size) {
  VoxelGridSpec g;
  g.pitch = pitch;
  g.size = size;
  g.origin = center - Eigen::Vector3d::Constant(0.5 * size * pitch);
  return g;
}

namespace {

constexpr int kMaxGridSize = 256;
constexpr std::int64_t kMaxPoints = std::int64_t{1} << 28;

void check_grid_spec(const VoxelGridSpec& g, const std::string& name) {
  for (int a = 0; a < 3; ++a) detail::check_finite(g.origin[a], (name + ".origin").c_str());
  detail::check_positive(g.pitch, (name + ".pitch").c_str());
  if (g.size < 1 || g.size > kMaxGridSize)
    fail(ErrorCode::kInvalidArgument,
         name + ".size must be in [1, " + str(kMaxGridSize) + "], got " + str(g.size));
  const double extent = g.origin.cwiseAbs().maxCoeff() + g.size * g.pitch;
  if (!(extent < 1e6 && g.pitch > 1e-7))
    fail(ErrorCode::kInvalidArgument, name + " does not fit in float32 index arithmetic");
}

// The grid for the kernels, its origin minus `shift` (in double; a collision scene's frame).
kernels::VoxGrid to_kernel(const VoxelGridSpec& g, const Eigen::Vector3d& shift = {0, 0, 0}) {
  kernels::VoxGrid k;
  k.ox = static_cast<float>(g.origin.x() - shift.x());
  k.oy = static_cast<float>(g.origin.y() - shift.y());
  k.oz = static_cast<float>(g.origin.z() - shift.z());
  k.pitch = static_cast<float>(g.pitch);
  k.n = g.size;
  return k;
}

kernels::VoxelizeMode to_kernel(VoxelizeVariant v) {
  kernels::VoxelizeMode m;
  m.dense = v == VoxelizeVariant::kDense ? 1 : 0;
  return m;
}

void check_options(const CollisionLossOptions& o) {
  detail::check_finite(o.sdf_offset, "options.sdf_offset");
  // The weights are formed in float (kernels::sdf_weights): an offset past float's range would
  // make them inf / inf. No object needs one beyond a kilometre.
  if (!(std::fabs(o.sdf_offset) <= 1e3))
    fail(ErrorCode::kInvalidArgument,
         "options.sdf_offset = " + str(o.sdf_offset) + " m is beyond +-1e3 m");
  if (o.variant != VoxelizeVariant::kWindowed && o.variant != VoxelizeVariant::kDense)
    fail(ErrorCode::kInvalidArgument, "options.variant is not a VoxelizeVariant");
  if (o.normalization != LossNormalization::kPerObjectMean &&
      o.normalization != LossNormalization::kBatchSum)
    fail(ErrorCode::kInvalidArgument, "options.normalization is not a LossNormalization");
}

// Weights of n sdf values (strided view), NaN/inf rejected. With w_pair (contiguous values
// only), also the (w_in, w_surf) pairs of cpu::CollisionScene::w_pair.
void form_weights(ArrayView<const float> sdf, double offset, const std::string& name, float* w_in,
                  float* w_surf, double* w_pair = nullptr) {
  const std::int64_t n = sdf.shape[0];
  if (sdf.strides[0] == 1) {  // vectors (the same values as the loops below)
    const std::int64_t bad = cpu::first_non_finite(sdf.data, n);
    if (bad >= 0)
      fail(ErrorCode::kInvalidArgument,
           name + "[" + str(bad) + "] is not finite (" + str(sdf.data[bad]) + ")");
    const float max_in = cpu::max_clamped_sdf(sdf.data, n, float(offset));
    if (w_pair) {
      cpu::sdf_weights_contiguous(sdf.data, n, float(offset), max_in, w_in, w_surf, w_pair);
      return;
    }
    for (std::int64_t i = 0; i < n; ++i)
      kernels::sdf_weights(sdf.data[i], float(offset), max_in, &w_in[i], &w_surf[i]);
    return;
  }
  float max_in = 0;
  for (std::int64_t i = 0; i < n; ++i) {
    const float v = sdf.data[i * sdf.strides[0]];
    if (!std::isfinite(v))
      fail(ErrorCode::kInvalidArgument, name + "[" + str(i) + "] is not finite (" + str(v) + ")");
    max_in = std::max(max_in, std::max(v + float(offset), 0.0f));
  }
  for (std::int64_t i = 0; i < n; ++i)
    kernels::sdf_weights(sdf.data[i * sdf.strides[0]], float(offset), max_in, &w_in[i], &w_surf[i]);
}

void check_points(PointsView<const float> p, const std::string& name, Device dev) {
  detail::check_view(p, name);
  detail::check_device(p, dev, name);
  if (p.shape[1] != 3)
    fail(ErrorCode::kShapeMismatch,
         name + " must be n x 3, got " + str(p.shape[0]) + " x " + str(p.shape[1]));
  if (p.shape[0] > kMaxPoints) fail(ErrorCode::kResourceLimit, name + " has more than 2^28 points");
}

// True when none of n contiguous floats is inf or NaN (the caller looks for the first bad value
// only when there is one).
bool all_finite(const float* p, std::int64_t n) { return cpu::first_non_finite(p, n) < 0; }

void check_points_finite(PointsView<const float> p, const std::string& name) {
  if (p.strides[0] == 3 && p.strides[1] == 1 && all_finite(p.data, 3 * p.shape[0])) return;
  for (std::int64_t i = 0; i < p.shape[0]; ++i)
    for (int a = 0; a < 3; ++a)
      if (!std::isfinite(p.data[i * p.strides[0] + a * p.strides[1]]))
        fail(ErrorCode::kInvalidArgument, name + " has a non-finite value at point " + str(i));
}

// Precomputed "all values in [0, 1]" of a grid view (-1: not scanned, check_grid_view scans).
using RangeFlag = signed char;

// True when v looks like a grid check_grid_view would accept up to its value scan, so the scan
// can run early (in parallel); anything else is left to check_grid_view's own checks.
bool scannable(GridView<const float> v, int size) {
  return !v.empty() && v.data != nullptr && v.device.is_cpu() && v.shape[0] == size &&
         v.shape[1] == size && v.shape[2] == size && v.is_contiguous();
}

void check_grid_view(GridView<const float> v, int size, const std::string& name, bool required,
                     RangeFlag in_range = -1) {
  if (v.empty()) {
    if (required) fail(ErrorCode::kNullPointer, name + " is required");
    return;
  }
  detail::check_view(v, name);
  detail::check_device(v, Device::cpu(), name);
  if (v.shape[0] != size || v.shape[1] != size || v.shape[2] != size)
    fail(ErrorCode::kShapeMismatch, name + " is " + str(v.shape[0]) + " x " + str(v.shape[1]) +
                                        " x " + str(v.shape[2]) + " but the object's grid is " +
                                        str(size) + "^3");
  if (!v.is_contiguous()) fail(ErrorCode::kBadStride, name + " must be contiguous (z fastest)");
  // values in [0, 1] as documented (a negative self grid made sum(self) <= 0 and L- silently 0;
  // other = 5 gave L+ > 1; found by a review)
  if (in_range == 1 || (in_range < 0 && cpu::first_outside_unit(v.data, v.size()) < 0)) return;
  for (std::int64_t k = 0; k < v.size(); ++k) {
    const float x = v.data[k];
    if (!std::isfinite(x))
      fail(ErrorCode::kInvalidArgument, name + " has a non-finite value at voxel " + str(k));
    if (!(x >= 0.0f && x <= 1.0f))
      fail(ErrorCode::kInvalidArgument,
           name + " has the value " + str(x) + " at voxel " + str(k) + ", outside [0, 1]");
  }
}

// Sum of n values in double, as 16 interleaved partial sums added in a fixed order (a sequential
// double sum of a 32^3 grid is bound by the add latency).
double grid_sum(const float* p, std::int64_t n) { return cpu::sum_in_16(p, n); }

void check_pose(const Eigen::Vector4d& q, const Eigen::Vector3d& t, const std::string& name) {
  if (!q.allFinite()) fail(ErrorCode::kInvalidArgument, name + ".quaternion_xyzw is not finite");
  if (!t.allFinite()) fail(ErrorCode::kInvalidArgument, name + ".translation is not finite");
  const double n = q.norm();
  if (!(n > 1e-6) || !(n < 1e6))
    fail(ErrorCode::kInvalidArgument,
         name + ".quaternion_xyzw has norm " + str(n) + " (must be in (1e-6, 1e6))");
  if (t.cwiseAbs().maxCoeff() > 1e6)
    fail(ErrorCode::kInvalidArgument, name + ".translation is larger than 1e6 m");
}

// Model points within 1e6 m of the model origin, as translations (r2: the largest squared norm of
// object n's points): beyond, the bounding radius overflowed its float cast (found by a review).
bool check_radius(double r2, int n, std::vector<std::exception_ptr>& errors) {
  if (r2 <= 1e12) return true;
  errors[n] = std::make_exception_ptr(
      Error(ErrorCode::kInvalidArgument,
            "objects[" + str(n) + "].points has a point farther than 1e6 m from the model origin"));
  return false;
}

// Validates the inputs and fills `s` (every member; a scene from an earlier call, whole or left
// half-filled by an error, keeps only its arrays' memory: the per-call loss and refinement take
// their scene from a pool, which spares them the allocation, zero-filling and page faults of
// about 1 MB of arrays per call).
void build_scene(const std::vector<CollisionObject>& objects, const std::vector<FusedGrids>& grids,
                 const CollisionLossOptions& options, cpu::CollisionScene& s) {
  check_options(options);
  if (objects.empty()) fail(ErrorCode::kInvalidArgument, "objects is empty");
  if (grids.size() != objects.size())
    fail(ErrorCode::kShapeMismatch,
         "grids has " + str(grids.size()) + " entries but objects has " + str(objects.size()));
  if (objects.size() > 4096) fail(ErrorCode::kResourceLimit, "objects has more than 4096 entries");
  // The value scans of the fused grids (3 x N x size^3 floats, the bulk of the validation) and
  // the sums of the self grids run first, over the CPU threads; errors are still reported in
  // argument order by the checks below.
  const std::size_t N0 = objects.size();
  std::vector<RangeFlag> in_range(3 * N0, -1);
  std::vector<double> self_sum(N0, 0.0);
  cpu::parallel_for(
      static_cast<std::int64_t>(3 * N0),
      [&](std::int64_t j) {
        const std::size_t i = static_cast<std::size_t>(j) / 3;
        const int size = objects[i].grid.size;
        const GridView<const float>* views[3] = {&grids[i].self, &grids[i].other, &grids[i].free};
        const GridView<const float>& v = *views[j % 3];
        if (size < 1 || size > kMaxGridSize || !scannable(v, size)) return;
        if (j % 3 == 0) {
          // one pass over the self grid: its sum and the range test; check_grid_view finds the
          // bad voxel for the message
          bool in_unit = false;
          const double sum = cpu::sum_in_16_unit(v.data, v.size(), &in_unit);
          in_range[j] = in_unit ? 1 : 0;
          if (in_unit) self_sum[i] = sum;
        } else {
          in_range[j] = cpu::first_outside_unit(v.data, v.size()) < 0 ? 1 : 0;
        }
      },
      1);
  std::int64_t total = 0;
  for (std::size_t i = 0; i < objects.size(); ++i) {
    const CollisionObject& o = objects[i];
    const std::string name = "objects[" + str(i) + "]";
    if (o.points.data != nullptr && o.points.shape[0] == 0)
      fail(ErrorCode::kInvalidArgument, name + ".points has no points");
    check_points(o.points, name + ".points", Device::cpu());
    check_points_finite(o.points, name + ".points");
    detail::check_view(o.sdf, name + ".sdf");
    detail::check_device(o.sdf, Device::cpu(), name + ".sdf");
    if (o.sdf.shape[0] != o.points.shape[0])
      fail(ErrorCode::kShapeMismatch, name + ".sdf has " + str(o.sdf.shape[0]) + " values but " +
                                          name + ".points has " + str(o.points.shape[0]) +
                                          " points");
    check_pose(o.quaternion_xyzw, o.translation, name);
    check_grid_spec(o.grid, name + ".grid");
    const std::string gname = "grids[" + str(i) + "]";
    if (grids[i].pitch != 0 && !(std::fabs(grids[i].pitch - o.grid.pitch) <= 1e-6 * o.grid.pitch))
      fail(ErrorCode::kShapeMismatch, gname + ".pitch = " + str(grids[i].pitch) +
                                          " does not match " + name +
                                          ".grid.pitch = " + str(o.grid.pitch));
    check_grid_view(grids[i].self, o.grid.size, gname + ".self", true, in_range[3 * i]);
    check_grid_view(grids[i].other, o.grid.size, gname + ".other", false, in_range[3 * i + 1]);
    check_grid_view(grids[i].free, o.grid.size, gname + ".free", false, in_range[3 * i + 2]);
    if (in_range[3 * i] != 1) self_sum[i] = grid_sum(grids[i].self.data, grids[i].self.size());
    total += o.points.shape[0];
    if (total > kMaxPoints) fail(ErrorCode::kResourceLimit, "objects have more than 2^28 points");
  }
  const int N = static_cast<int>(objects.size());
  s.N = N;
  s.mode = to_kernel(options.variant);
  s.batch_sum = options.normalization == LossNormalization::kBatchSum;
  s.px.resize(total);
  s.py.resize(total);
  s.pz.resize(total);
  s.w_in.resize(total);
  s.w_surf.resize(total);
  s.offsets.assign(N + 1, 0);
  s.grids.clear();
  s.self.clear();
  s.other.clear();
  s.free.clear();
  s.self_sum.clear();
  // the scene frame: world minus the first grid's origin (a pile's grids and poses lie near it)
  const Eigen::Vector3d shift = objects[0].grid.origin;
  for (int a = 0; a < 3; ++a) s.shift[a] = shift[a];
  for (int n = 0; n < N; ++n) {
    s.offsets[n + 1] = static_cast<std::int32_t>(s.offsets[n] + objects[n].points.shape[0]);
    s.grids.push_back(to_kernel(objects[n].grid, shift));
    s.self.push_back(grids[n].self.data);
    s.other.push_back(grids[n].other.empty() ? nullptr : grids[n].other.data);
    s.free.push_back(grids[n].free.empty() ? nullptr : grids[n].free.data);
    s.self_sum.push_back(self_sum[n]);
  }
  // weights (which reject NaN sdf values), packed points and culling blocks, per object over the
  // CPU threads; the first failing object in order reports its error
  s.radius.assign(N, 0.0f);
  cpu::layout_scene(s);
  std::vector<std::exception_ptr> errors(N);
  cpu::parallel_for(
      N,
      [&](std::int64_t ni) {
        const int n = static_cast<int>(ni);
        const CollisionObject& o = objects[n];
        const std::int64_t b = s.offsets[n], k = o.points.shape[0];
        // contiguous points and sdf values: vector loops, which also write hom and w_pair
        const bool packed =
            o.points.strides[0] == 3 && o.points.strides[1] == 1 && o.sdf.strides[0] == 1;
        try {
          form_weights(o.sdf, options.sdf_offset, "objects[" + str(n) + "].sdf", &s.w_in[b],
                       &s.w_surf[b], packed ? &s.w_pair[b] : nullptr);
        } catch (...) {
          errors[n] = std::current_exception();
          return;
        }
        if (packed) {
          const double r2 = cpu::pack_points_contiguous(o.points.data, k, &s.px[b], &s.py[b],
                                                        &s.pz[b], &s.hom[4 * std::size_t(b)]);
          if (!check_radius(r2, n, errors)) return;
          s.radius[n] = static_cast<float>(std::sqrt(r2) * (1 + 1e-5) + 1e-6);
          cpu::finish_object(s, n, true);
          return;
        }
        double r2 = 0;
        float* dst[3] = {&s.px[b], &s.py[b], &s.pz[b]};
        for (std::int64_t i = 0; i < k; ++i) {
          float x[3];
          for (int a = 0; a < 3; ++a) {
            x[a] = o.points.data[i * o.points.strides[0] + a * o.points.strides[1]];
            dst[a][i] = x[a];
          }
          r2 = std::max(r2, double(x[0]) * x[0] + double(x[1]) * x[1] + double(x[2]) * x[2]);
        }
        if (!check_radius(r2, n, errors)) return;
        s.radius[n] = static_cast<float>(std::sqrt(r2) * (1 + 1e-5) + 1e-6);
        cpu::finish_object(s, n);
      },
      1);
  for (const std::exception_ptr& e : errors)
    if (e) std::rethrow_exception(e);
}

cpu::CollisionScene build_scene(const std::vector<CollisionObject>& objects,
                                const std::vector<FusedGrids>& grids,
                                const CollisionLossOptions& options) {
  cpu::CollisionScene s;
  build_scene(objects, grids, options, s);
  return s;
}

std::vector<double> pack_poses(const std::vector<CollisionObject>& objects) {
  std::vector<double> p(7 * objects.size());
  for (std::size_t n = 0; n < objects.size(); ++n) {
    for (int i = 0; i < 4; ++i) p[7 * n + i] = objects[n].quaternion_xyzw[i];
    for (int i = 0; i < 3; ++i) p[7 * n + 4 + i] = objects[n].translation[i];
  }
  return p;
}

// A CUDA device must be present and have the backend (checked before any argument, as before).
void check_loss_device(Op op, Device device) {
  if (device.is_cpu()) return;
  detail::check_device_usable(op, device, "device");
#ifndef PILEKIT_HAS_CUDA
  fail(ErrorCode::kUnsupported, std::string(to_string(op)) + " runs on the CPU only in this build");
#endif
}

// Scratch grids are reused across calls (allocating and clearing 4 x N x 32^3 arrays would cost
// more than the loss), and so are the per-call scenes' arrays: small pools, so concurrent and
// nested calls each get their own.
template <class T>
class Pool {
 public:
  std::unique_ptr<T> take() {
    std::lock_guard<std::mutex> lock(mutex_);
    if (free_.empty()) return std::make_unique<T>();
    auto w = std::move(free_.back());
    free_.pop_back();
    return w;
  }
  // (called from destructors, also while an exception unwinds: never throws, as free_ holds
  // room for kKept entries from the start)
  void give(std::unique_ptr<T> w) noexcept {
    std::lock_guard<std::mutex> lock(mutex_);
    if (free_.size() < kKept) free_.push_back(std::move(w));
  }
  Pool() { free_.reserve(kKept); }

 private:
  static constexpr std::size_t kKept = 4;
  std::mutex mutex_;
  std::vector<std::unique_ptr<T>> free_;
};

template <class T>
Pool<T>& pool() {
  static Pool<T> p;
  return p;
}

// Whether a used object goes back to its pool: scenes of more than 2^20 points (about 48 MB of
// arrays: 44 bytes a point and the culling blocks) are freed instead, so one large call does
// not pin its memory for the process's life.
bool worth_keeping(const cpu::CollisionWorkspace&) { return true; }
bool worth_keeping(const cpu::CollisionScene& s) { return s.px.capacity() <= (1u << 20); }

// A pooled object, given back when this goes out of scope.
template <class T>
struct Pooled {
  std::unique_ptr<T> w = pool<T>().take();
  ~Pooled() {
    if (worth_keeping(*w)) pool<T>().give(std::move(w));
  }
};

using PooledWorkspace = Pooled<cpu::CollisionWorkspace>;
using PooledScene = Pooled<cpu::CollisionScene>;

double finite_loss(double loss) {
  if (!std::isfinite(loss)) fail(ErrorCode::kBackendError, "collision loss is not finite");
  return loss;
}

// One loss evaluation at poses x (N x 7): gradient into g and sums into `sums` when not null.
using LossFunction = std::function<double(const double* x, double* g, kernels::LossSums* sums)>;

#ifdef PILEKIT_HAS_CUDA
cuda::CollisionSceneView scene_view(const cpu::CollisionScene& s) {
  cuda::CollisionSceneView v;
  v.N = s.N;
  v.mode = s.mode;
  v.batch_sum = s.batch_sum;
  v.px = s.px.data();
  v.py = s.py.data();
  v.pz = s.pz.data();
  v.offsets = s.offsets.data();
  v.w_in = s.w_in.data();
  v.w_surf = s.w_surf.data();
  v.radius = s.radius.data();
  v.grids = s.grids.data();
  v.self = s.self.data();
  v.other = s.other.data();
  v.free = s.free.data();
  v.self_sum = s.self_sum.data();
  for (int a = 0; a < 3; ++a) v.shift[a] = s.shift[a];
  return v;
}
#endif

// Runs f with the loss of scene s on `device` (CPU or CUDA), or on the CUDA backend's host
// emulation (`emulate` 1: ascending order, 2: descending).
void with_loss_function(const cpu::CollisionScene& s, Device device, int emulate,
                        const std::function<void(const LossFunction&)>& f) {
#ifdef PILEKIT_HAS_CUDA
  if (device.is_cuda() || emulate) {
    cuda::CollisionLossCuda backend(scene_view(s), device.index(), emulate != 0, emulate == 2);
    f([&](const double* x, double* g, kernels::LossSums* sums) {
      return backend.evaluate(x, g, sums);
    });
    return;
  }
#else
  if (emulate) fail(ErrorCode::kUnsupported, "pilekit was built without the CUDA backend");
#endif
  (void)device;
  PooledWorkspace pw;
  cpu::CollisionWorkspace& ws = *pw.w;
  f([&](const double* x, double* g, kernels::LossSums* sums) {
    return cpu::collision_loss(s, x, g, sums, ws);
  });
}

// The public result of one evaluation (loss, per-object terms from the sums, N x 7 gradient).
CollisionLossResult loss_result(double loss, const std::vector<double>& grad,
                                const std::vector<kernels::LossSums>& sums) {
  const int N = static_cast<int>(sums.size());
  CollisionLossResult r;
  r.loss = finite_loss(loss);
  r.positive.resize(N);
  r.negative.resize(N);
  r.gradient.resize(N, 7);
  for (int n = 0; n < N; ++n) {
    r.positive[n] = sums[n].pos_den > 0 ? sums[n].pos_num / sums[n].pos_den : 0.0;
    r.negative[n] = sums[n].neg_den > 0 ? sums[n].neg_num / sums[n].neg_den : 0.0;
    for (int i = 0; i < 7; ++i) r.gradient(n, i) = grad[7 * n + i];
  }
  return r;
}

CollisionLossResult loss_on(const std::vector<CollisionObject>& objects,
                            const std::vector<FusedGrids>& grids,
                            const CollisionLossOptions& options, Device device, int emulate) {
  check_loss_device(Op::kCollisionLoss, device);
  PooledScene ps;
  build_scene(objects, grids, options, *ps.w);
  const cpu::CollisionScene& s = *ps.w;
  const std::vector<double> poses = pack_poses(objects);
  std::vector<double> grad(7 * s.N);
  std::vector<kernels::LossSums> sums(s.N);
  double loss = 0;
  with_loss_function(s, device, emulate, [&](const LossFunction& f) {
    loss = f(poses.data(), grad.data(), sums.data());
  });
  return loss_result(loss, grad, sums);
}

RefineResult refine_on(const std::vector<CollisionObject>& objects,
                       const std::vector<FusedGrids>& grids, const RefineOptions& o, Device device,
                       int emulate) {
  check_loss_device(Op::kRefinePoses, device);
  if (o.max_iterations < 0 || o.max_iterations > 100000)
    fail(ErrorCode::kInvalidArgument,
         "options.max_iterations must be in [0, 100000], got " + str(o.max_iterations));
  detail::check_positive(o.lr_quaternion, "options.lr_quaternion");
  detail::check_positive(o.lr_translation, "options.lr_translation");
  detail::check_positive(o.adam_eps, "options.adam_eps");
  if (!(o.adam_beta1 >= 0 && o.adam_beta1 < 1))
    fail(ErrorCode::kInvalidArgument, "options.adam_beta1 must be in [0, 1)");
  if (!(o.adam_beta2 >= 0 && o.adam_beta2 < 1))
    fail(ErrorCode::kInvalidArgument, "options.adam_beta2 must be in [0, 1)");
  if (o.early_stop_patience > 0) {
    if (o.early_stop_window < 1)
      fail(ErrorCode::kInvalidArgument, "options.early_stop_window must be >= 1");
    detail::check_finite(o.early_stop_threshold, "options.early_stop_threshold");
  }
  PooledScene ps;
  build_scene(objects, grids, o.loss, *ps.w);
  const cpu::CollisionScene& s = *ps.w;
  const int N = s.N;
  std::vector<double> x = pack_poses(objects), g(7 * N), m1(7 * N, 0.0), m2(7 * N, 0.0);
  // Adam's steps are about lr per component whatever the gradient's size, so the rotation a step
  // makes scales as 1 / |q|: initial quaternions are normalised (MoreFusion starts from unit
  // ones), except those within 1e-12 of unit norm, which keep their bits.
  for (int n = 0; n < N; ++n) {
    double qn = 0;
    for (int i = 0; i < 4; ++i) qn += x[7 * n + i] * x[7 * n + i];
    if (std::fabs(qn - 1.0) > 1e-12)
      for (int i = 0; i < 4; ++i) x[7 * n + i] /= std::sqrt(qn);
  }
  RefineResult r;
  with_loss_function(s, device, emulate, [&](const LossFunction& loss_at) {
    int calm = 0;
    double b1t = 1, b2t = 1;
    for (int it = 0; it < o.max_iterations; ++it) {
      const double loss = finite_loss(loss_at(x.data(), g.data(), nullptr));
      r.loss_history.push_back(loss);
      b1t *= o.adam_beta1;
      b2t *= o.adam_beta2;
      for (int i = 0; i < 7 * N; ++i) {
        const double lr = (i % 7) < 4 ? o.lr_quaternion : o.lr_translation;
        m1[i] = o.adam_beta1 * m1[i] + (1 - o.adam_beta1) * g[i];
        m2[i] = o.adam_beta2 * m2[i] + (1 - o.adam_beta2) * g[i] * g[i];
        const double mh = m1[i] / (1 - b1t), vh = m2[i] / (1 - b2t);
        x[i] -= lr * mh / (std::sqrt(vh) + o.adam_eps);
      }
      for (int n = 0; n < N; ++n) {
        double qn = 0;
        for (int i = 0; i < 4; ++i) qn += x[7 * n + i] * x[7 * n + i];
        if (!(qn > 1e-12)) fail(ErrorCode::kBackendError, "refinement drove a quaternion to zero");
        // Iterates stay where the loss is defined (check_pose's bounds): a huge learning rate
        // evaluated the kernels at 2e7 m before and returned poses the loss then refused (found
        // by a review).
        const double tmax =
            std::max({std::fabs(x[7 * n + 4]), std::fabs(x[7 * n + 5]), std::fabs(x[7 * n + 6])});
        if (!(qn < 1e12) || !(tmax <= 1e6))
          fail(ErrorCode::kBackendError,
               "refinement drove object " + str(n) +
                   "'s pose outside the loss's range (quaternion norm < 1e6, |translation| <= 1e6 "
                   "m): the learning rates are too large");
      }
      ++r.iterations;
      // early stop after the step, on the deltas of the history so far (MoreFusion's order)
      const std::size_t L = r.loss_history.size();
      const std::size_t deltas = std::min<std::size_t>(L - 1, o.early_stop_window);
      // (not after the last step: stopped_early means fewer than max_iterations steps)
      if (o.early_stop_patience > 0 && deltas > 0 && r.iterations < o.max_iterations &&
          (!o.early_stop_full_window || deltas == static_cast<std::size_t>(o.early_stop_window))) {
        double max_delta = 0;
        for (std::size_t j = L - deltas; j < L; ++j)
          max_delta = std::max(max_delta, std::fabs(r.loss_history[j] - r.loss_history[j - 1]));
        calm = max_delta < o.early_stop_threshold ? calm + 1 : 0;
        if (calm >= o.early_stop_patience) {
          r.stopped_early = true;
          break;
        }
      }
    }
    r.loss_history.push_back(finite_loss(loss_at(x.data(), nullptr, nullptr)));
  });
  for (int n = 0; n < N; ++n) {
    Eigen::Vector4d q(x[7 * n], x[7 * n + 1], x[7 * n + 2], x[7 * n + 3]);
    q.normalize();
    if (q[3] < 0) q = -q;
    r.quaternions_xyzw.push_back(q);
    r.translations.emplace_back(x[7 * n + 4], x[7 * n + 5], x[7 * n + 6]);
  }
  return r;
}

}  // namespace

CollisionLossResult collision_loss(const std::vector<CollisionObject>& objects,
                                   const std::vector<FusedGrids>& grids,
                                   const CollisionLossOptions& options, Device device) {
  return detail::out_of_memory_as_error(
      "collision_loss", [&] { return loss_on(objects, grids, options, device, 0); });
}

RefineResult refine_poses(const std::vector<CollisionObject>& objects,
                          const std::vector<FusedGrids>& grids, const RefineOptions& o,
                          Device device) {
  return detail::out_of_memory_as_error("refine_poses",
                                        [&] { return refine_on(objects, grids, o, device, 0); });
}

struct CollisionProblem::Impl {
  cpu::CollisionScene s;
  std::vector<double> initial;                        // N x 7
  std::vector<std::vector<float>> self, other, free;  // the scene's own copies of the grids
  Device device = Device::cpu();
#ifdef PILEKIT_HAS_CUDA
  std::unique_ptr<cuda::CollisionLossCuda> cuda;  // the uploaded scene (Device::cuda only)
  std::mutex cuda_mutex;
#endif
};

CollisionProblem::CollisionProblem(const std::vector<CollisionObject>& objects,
                                   const std::vector<FusedGrids>& grids,
                                   const CollisionLossOptions& options, Device device) {
  detail::out_of_memory_as_error("CollisionProblem", [&] {
    check_loss_device(Op::kCollisionLoss, device);
    auto m = std::make_unique<Impl>();
    m->s = build_scene(objects, grids, options);
    m->initial = pack_poses(objects);
    m->device = device;
    const int N = m->s.N;
    m->self.resize(N);
    m->other.resize(N);
    m->free.resize(N);
    for (int n = 0; n < N; ++n) {
      const std::size_t size = static_cast<std::size_t>(m->s.grids[n].n);
      const std::size_t count = size * size * size;
      auto own = [&](const float*& p, std::vector<float>& copy) {
        if (p == nullptr) return;
        copy.assign(p, p + count);
        p = copy.data();
      };
      own(m->s.self[n], m->self[n]);
      own(m->s.other[n], m->other[n]);
      own(m->s.free[n], m->free[n]);
    }
#ifdef PILEKIT_HAS_CUDA
    if (device.is_cuda())
      m->cuda = std::make_unique<cuda::CollisionLossCuda>(scene_view(m->s), device.index());
#endif
    impl_ = std::move(m);
  });
}

CollisionProblem::~CollisionProblem() = default;
CollisionProblem::CollisionProblem(CollisionProblem&&) noexcept = default;
CollisionProblem& CollisionProblem::operator=(CollisionProblem&&) noexcept = default;

namespace {
void check_not_moved_from(const void* impl) {
  if (impl == nullptr)
    fail(ErrorCode::kInvalidArgument, "CollisionProblem: this object was moved from");
}
}  // namespace

int CollisionProblem::object_count() const {
  check_not_moved_from(impl_.get());
  return impl_->s.N;
}

Eigen::MatrixXd CollisionProblem::initial_poses() const {
  check_not_moved_from(impl_.get());
  const int N = impl_->s.N;
  Eigen::MatrixXd p(N, 7);
  for (int n = 0; n < N; ++n)
    for (int i = 0; i < 7; ++i) p(n, i) = impl_->initial[7 * n + i];
  return p;
}

CollisionLossResult CollisionProblem::evaluate(const Eigen::MatrixXd& poses) const {
  return detail::out_of_memory_as_error("CollisionProblem::evaluate", [&] {
    check_not_moved_from(impl_.get());
    Impl& m = *impl_;
    const int N = m.s.N;
    if (poses.rows() != N || poses.cols() != 7)
      fail(ErrorCode::kShapeMismatch, "poses is " + str(poses.rows()) + " x " + str(poses.cols()) +
                                          ", expected " + str(N) +
                                          " x 7 (qx, qy, qz, qw, tx, ty, tz per object)");
    std::vector<double> x(7 * N);
    for (int n = 0; n < N; ++n) {
      const Eigen::Vector4d q = poses.row(n).head<4>().transpose();
      const Eigen::Vector3d t = poses.row(n).tail<3>().transpose();
      check_pose(q, t, "poses row " + str(n));
      for (int i = 0; i < 7; ++i) x[7 * n + i] = poses(n, i);
    }
    std::vector<double> grad(7 * N);
    std::vector<kernels::LossSums> sums(N);
    double loss = 0;
#ifdef PILEKIT_HAS_CUDA
    if (m.cuda) {
      std::lock_guard<std::mutex> lock(m.cuda_mutex);
      loss = m.cuda->evaluate(x.data(), grad.data(), sums.data());
      return loss_result(loss, grad, sums);
    }
#endif
    PooledWorkspace pw;
    loss = cpu::collision_loss(m.s, x.data(), grad.data(), sums.data(), *pw.w);
    return loss_result(loss, grad, sums);
  });
}

namespace detail {

CollisionLossResult collision_loss_cuda_emulated(const std::vector<CollisionObject>& objects,
                                                 const std::vector<FusedGrids>& grids,
                                                 const CollisionLossOptions& options,
                                                 bool reverse) {
  return loss_on(objects, grids, options, Device::cpu(), reverse ? 2 : 1);
}

CollisionLossResult collision_loss_without_block_culling(
    const std::vector<CollisionObject>& objects, const std::vector<FusedGrids>& grids,
    const CollisionLossOptions& options) {
  const cpu::CollisionScene s = build_scene(objects, grids, options);
  const std::vector<double> poses = pack_poses(objects);
  std::vector<double> grad(7 * s.N);
  std::vector<kernels::LossSums> sums(s.N);
  cpu::CollisionWorkspace ws;
  ws.block_culling = false;
  const double loss = cpu::collision_loss(s, poses.data(), grad.data(), sums.data(), ws);
  return loss_result(loss, grad, sums);
}

RefineResult refine_poses_cuda_emulated(const std::vector<CollisionObject>& objects,
                                        const std::vector<FusedGrids>& grids,
                                        const RefineOptions& options, bool reverse) {
  return refine_on(objects, grids, options, Device::cpu(), reverse ? 2 : 1);
}

struct CollisionProblemAccess {
  static CollisionProblem emulated(const std::vector<CollisionObject>& objects,
                                   const std::vector<FusedGrids>& grids,
                                   const CollisionLossOptions& options, bool reverse) {
#ifdef PILEKIT_HAS_CUDA
    CollisionProblem p(objects, grids, options, Device::cpu());
    CollisionProblem::Impl& m = *p.impl_;
    m.cuda = std::make_unique<cuda::CollisionLossCuda>(scene_view(m.s), Device::cpu().index(),
                                                         true, reverse);
    return p;
#else
    (void)objects, (void)grids, (void)options, (void)reverse;
    fail(ErrorCode::kUnsupported, "pilekit was built without the CUDA backend");
#endif
  }
};

CollisionProblem collision_problem_cuda_emulated(const std::vector<CollisionObject>& objects,
                                                 const std::vector<FusedGrids>& grids,
                                                 const CollisionLossOptions& options,
                                                 bool reverse) {
  return CollisionProblemAccess::emulated(objects, grids, options, reverse);
}

}  // namespace detail

namespace {

struct VoxelizeArgs {
  std::vector<float> w_in, w_surf;
};

VoxelizeArgs check_voxelize(PointsView<const float> points, ArrayView<const float> sdf,
                            const VoxelGridSpec& grid, const CollisionLossOptions& options,
                            bool need_weights, Device device) {
  check_options(options);
  check_grid_spec(grid, "grid");
  check_points(points, "points", device);
  VoxelizeArgs a;
  if (need_weights || !sdf.empty()) {
    detail::check_view(sdf, "sdf");
    detail::check_device(sdf, device, "sdf");
    if (sdf.shape[0] != points.shape[0])
      fail(ErrorCode::kShapeMismatch,
           "sdf has " + str(sdf.shape[0]) + " values but points has " + str(points.shape[0]));
  }
  if (device.is_cpu()) {
    check_points_finite(points, "points");
    a.w_in.assign(points.shape[0], 0.0f);
    a.w_surf.assign(points.shape[0], 0.0f);
    if (!sdf.empty()) form_weights(sdf, options.sdf_offset, "sdf", a.w_in.data(), a.w_surf.data());
  }
  return a;
}

template <typename V>
void check_out_grid(const V& v, int size, Device device, const std::string& name, bool required) {
  if (v.empty()) {
    if (required) fail(ErrorCode::kNullPointer, name + " is required");
    return;
  }
  detail::check_view(v, name);
  detail::check_device(v, device, name);
  if (v.shape[0] != size || v.shape[1] != size || v.shape[2] != size)
    fail(ErrorCode::kShapeMismatch, name + " is " + str(v.shape[0]) + " x " + str(v.shape[1]) +
                                        " x " + str(v.shape[2]) + " but grid.size is " + str(size));
}

std::vector<float> gather(GridView<const float> v) {
  if (v.empty()) return {};
  std::vector<float> c(v.size());
  std::int64_t i = 0;
  for (std::int64_t a = 0; a < v.shape[0]; ++a)
    for (std::int64_t b = 0; b < v.shape[1]; ++b)
      for (std::int64_t k = 0; k < v.shape[2]; ++k)
        c[i++] = v.data[a * v.strides[0] + b * v.strides[1] + k * v.strides[2]];
  return c;
}

void scatter_to(const std::vector<float>& c, GridView<float> v) {
  if (v.empty()) return;
  std::int64_t i = 0;
  for (std::int64_t a = 0; a < v.shape[0]; ++a)
    for (std::int64_t b = 0; b < v.shape[1]; ++b)
      for (std::int64_t k = 0; k < v.shape[2]; ++k)
        v.data[a * v.strides[0] + b * v.strides[1] + k * v.strides[2]] = c[i++];
}

std::vector<float> packed_points(PointsView<const float> p) {
  std::vector<float> c(3 * p.shape[0]);
  for (std::int64_t i = 0; i < p.shape[0]; ++i)
    for (int a = 0; a < 3; ++a) c[3 * i + a] = p.data[i * p.strides[0] + a * p.strides[1]];
  return c;
}

}  // namespace

void voxelize_points(PointsView<const float> points, ArrayView<const float> sdf,
                     const VoxelGridSpec& grid, const CollisionLossOptions& options,
                     const VoxelizeOutput& out, Device device) {
  return detail::out_of_memory_as_error("voxelize_points", [&] {
    const bool weights = !out.surface.empty() || !out.inside.empty();
    check_grid_spec(grid, "grid");  // first: the output shapes are checked against grid.size
    check_out_grid(out.grid, grid.size, device, "out.grid", true);
    check_out_grid(out.surface, grid.size, device, "out.surface", false);
    check_out_grid(out.inside, grid.size, device, "out.inside", false);
    detail::check_device_usable(Op::kVoxelizePoints, device, "device");
    VoxelizeArgs a = check_voxelize(points, sdf, grid, options, weights, device);
    const kernels::VoxGrid g = to_kernel(grid);
    const kernels::VoxelizeMode mode = to_kernel(options.variant);
#ifdef PILEKIT_HAS_CUDA
    if (device.is_cuda()) {
      cuda::voxelize(device.index(), points, sdf, float(options.sdf_offset), g, mode, out);
      return;
    }
#endif
    const std::vector<float> p = packed_points(points);
    const std::int64_t nv = out.grid.size();
    std::vector<float> gr(nv), su(weights ? nv : 0), in(weights ? nv : 0);
    cpu::voxelize(p.data(), 3, points.shape[0], a.w_in.data(), a.w_surf.data(), g, mode, gr.data(),
                  weights ? su.data() : nullptr, weights ? in.data() : nullptr);
    scatter_to(gr, out.grid);
    scatter_to(su, out.surface);
    scatter_to(in, out.inside);
  });
}

void voxelize_points_backward(PointsView<const float> points, ArrayView<const float> sdf,
                              const VoxelGridSpec& grid, const CollisionLossOptions& options,
                              GridView<const float> grad_grid, GridView<const float> grad_surface,
                              GridView<const float> grad_inside, PointsView<float> grad_points,
                              Device device) {
  return detail::out_of_memory_as_error("voxelize_points_backward", [&] {
    const bool weights = !grad_surface.empty() || !grad_inside.empty();
    check_grid_spec(grid, "grid");
    check_out_grid(grad_grid, grid.size, device, "grad_grid", false);
    check_out_grid(grad_surface, grid.size, device, "grad_surface", false);
    check_out_grid(grad_inside, grid.size, device, "grad_inside", false);
    check_points(PointsView<const float>(grad_points), "grad_points", device);
    detail::check_device_usable(Op::kVoxelizePoints, device, "device");
    VoxelizeArgs a = check_voxelize(points, sdf, grid, options, weights, device);
    if (grad_points.shape[0] != points.shape[0])
      fail(ErrorCode::kShapeMismatch, "grad_points has " + str(grad_points.shape[0]) +
                                          " rows but points has " + str(points.shape[0]));
    const kernels::VoxGrid g = to_kernel(grid);
    const kernels::VoxelizeMode mode = to_kernel(options.variant);
#ifdef PILEKIT_HAS_CUDA
    if (device.is_cuda()) {
      cuda::voxelize_backward(device.index(), points, sdf, float(options.sdf_offset), g, mode,
                              grad_grid, grad_surface, grad_inside, grad_points);
      return;
    }
#endif
    if (device.is_cpu()) {
      for (const auto* v : {&grad_grid, &grad_surface, &grad_inside})
        for (float x : gather(*v))
          if (!std::isfinite(x)) fail(ErrorCode::kInvalidArgument, "a gradient grid is not finite");
    }
    const std::vector<float> p = packed_points(points);
    const std::vector<float> gg = gather(grad_grid), gs = gather(grad_surface),
                             gi = gather(grad_inside);
    std::vector<float> out(3 * points.shape[0]);
    cpu::voxelize_backward(p.data(), 3, points.shape[0], a.w_in.data(), a.w_surf.data(), g, mode,
                           gg.empty() ? nullptr : gg.data(), gs.empty() ? nullptr : gs.data(),
                           gi.empty() ? nullptr : gi.data(), out.data(), 3);
    for (std::int64_t i = 0; i < points.shape[0]; ++i)
      for (int c = 0; c < 3; ++c)
        grad_points.data[i * grad_points.strides[0] + c * grad_points.strides[1]] = out[3 * i + c];
  });
}

}  // namespace pilekit
