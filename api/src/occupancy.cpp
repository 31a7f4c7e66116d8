#include "pilekit/occupancy.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <limits>
#include <new>
#include <sstream>
#include <stdexcept>

#include "api/src/file_io.hpp"
#include "api/src/occupancy_cuda_emulated.hpp"
#include "api/src/occupancy_impl.hpp"
#include "api/src/validate.hpp"

#ifdef PILEKIT_HAS_CUDA
#include "backends/cuda/occupancy_cuda.hpp"
#endif

#ifdef PILEKIT_WITH_OCTOMAP
#include <octomap/OcTree.h>
#endif

namespace pilekit {

using detail::fail;
using detail::str;

float occupancy_log_odds(double p) { return static_cast<float>(std::log(p / (1.0 - p))); }

void OccupancyCudaDeleter::operator()(cuda::OccupancyCuda* p) const noexcept {
#ifdef PILEKIT_HAS_CUDA
  delete p;
#else
  (void)p;  // never created without CUDA
#endif
}

namespace detail {

void check_occupancy_config(const OccupancyMapConfig& c) {
  check_positive(c.voxel_size, "config.voxel_size");
  // (as the TSDF's: a float inverse of a tiny size is infinite, and every point was dropped)
  if (!(c.voxel_size >= 1e-5 && c.voxel_size <= 100))
    fail(ErrorCode::kInvalidArgument,
         "config.voxel_size must be in [1e-5, 100] m, got " + str(c.voxel_size));
  // (within 1e9 m, as every position: the store holds it in float, where 1e39 was inf and every
  // point was dropped)
  check_position(c.origin, "config.origin");
  const OccupancySensorModel& m = c.model;
  const double ps[5] = {m.prob_hit, m.prob_miss, m.clamp_min, m.clamp_max, m.occupied_threshold};
  const char* names[5] = {"config.model.prob_hit", "config.model.prob_miss",
                          "config.model.clamp_min", "config.model.clamp_max",
                          "config.model.occupied_threshold"};
  for (int i = 0; i < 5; ++i)
    if (!(ps[i] > 0.0 && ps[i] < 1.0))
      fail(ErrorCode::kInvalidArgument,
           std::string(names[i]) + " must be a probability in (0, 1), got " + str(ps[i]));
  if (!(m.clamp_min < m.clamp_max))
    fail(ErrorCode::kInvalidArgument, "config.model.clamp_min must be < config.model.clamp_max");
  // (an unknown storage became block-sparse; found by a review)
  if (c.storage != OccupancyStorage::kDense && c.storage != OccupancyStorage::kBlockSparse)
    fail(ErrorCode::kInvalidArgument, "config.storage is not an OccupancyStorage (value " +
                                          str(static_cast<int>(c.storage)) + ")");
  if (c.storage == OccupancyStorage::kDense) {
    for (int a = 0; a < 3; ++a)
      if (c.dense_dims[a] < 1)
        fail(ErrorCode::kInvalidArgument,
             "config.dense_dims[" + str(a) + "] = " + str(c.dense_dims[a]) + " (must be >= 1)");
    // Dense keys count from the box's origin, but the kernels take world coordinates in float:
    // within 2^20 voxels of the world origin their resolution is at most 0.06 voxel. A box
    // farther out is refused (a review asked why).
    const double v = c.voxel_size;
    for (int a = 0; a < 3; ++a)
      if (std::abs(c.origin[a] / v) + c.dense_dims[a] >= kernels::kOccMaxKey)
        fail(ErrorCode::kInvalidArgument,
             "config.dense_dims / config.origin reach beyond the key range: the box must lie "
             "within 2^20 voxels of the world origin along each axis (world coordinates are "
             "float32; farther out they resolve less than 1/16 voxel)");
  } else {
    // Sparse keys count from config.origin, but the kernels take world coordinates in float too:
    // an origin 1e6 m out at 1 cm gave keys in steps of 6 voxels, silently (a review finding).
    // Within 2^20 voxels of the world origin the map resolves at least 1/16 voxel near its
    // origin and 1/8 at the far end of its key range; farther origins are refused.
    const double v = c.voxel_size;
    for (int a = 0; a < 3; ++a)
      if (!(std::abs(c.origin[a] / v) < kernels::kOccMaxKey))
        fail(ErrorCode::kInvalidArgument,
             "config.origin[" + str(a) + "] = " + str(c.origin[a]) +
                 " m lies 2^20 voxels or more from the world origin: world coordinates are "
                 "float32, so keys there would be coarser than 1/16 voxel (express the map in a "
                 "local frame)");
  }
  if (c.storage != OccupancyStorage::kDense && c.memory_cap_bytes < kOccMinSparseCapBytes) {
    // (accepted, such a map refused every update that reaches a voxel)
    fail(ErrorCode::kInvalidArgument,
         "config.memory_cap_bytes = " + str(c.memory_cap_bytes) +
             " holds no block of a block-sparse map (it needs at least " +
             str(kOccMinSparseCapBytes) + " bytes)");
  }
}

std::uint64_t dense_bytes(const Eigen::Vector3i& dims) {
  std::uint64_t n = 1;
  for (int a = 0; a < 3; ++a)
    n *=
        static_cast<std::uint64_t>((dims[a] + kernels::kOccBlockEdge - 1) / kernels::kOccBlockEdge);
  return n * kOccBytesPerBlock;
}

}  // namespace detail

void OccupancyMap::Impl::init(const OccupancyMapConfig& c, Device d) {
  cfg = c;
  device = d;
  cpu::OccupancyStore& s = store;
  for (int a = 0; a < 3; ++a) s.origin[a] = static_cast<float>(c.origin[a]);
  s.voxel = static_cast<float>(c.voxel_size);
  s.inv_voxel = static_cast<float>(1.0 / c.voxel_size);
  s.model = {occupancy_log_odds(c.model.prob_hit), occupancy_log_odds(c.model.prob_miss),
             occupancy_log_odds(c.model.clamp_min), occupancy_log_odds(c.model.clamp_max)};
  s.occupied_log_odds = occupancy_log_odds(c.model.occupied_threshold);
  const std::uint64_t per_block = kOccBytesPerBlock + kOccTableBytesPerBlock;
  s.cap_blocks = c.memory_cap_bytes > kOccTableFixedBytes
                     ? (c.memory_cap_bytes - kOccTableFixedBytes) / per_block
                     : 0;
  // Storage indices must stay below 2^31 blocks of voxels.
  s.cap_blocks =
      std::min<std::uint64_t>(s.cap_blocks, (std::uint64_t{1} << 31) / kernels::kOccBlockVoxels);
  if (c.storage == OccupancyStorage::kDense) {
    const int e = kernels::kOccBlockEdge;
    s.reset_dense((c.dense_dims[0] + e - 1) / e, (c.dense_dims[1] + e - 1) / e,
                  (c.dense_dims[2] + e - 1) / e);
  } else {
    s.dense = false;
  }
}

namespace {

#ifdef PILEKIT_HAS_CUDA
cuda::OccCudaGrid cuda_grid(const cpu::OccupancyStore& s) {
  cuda::OccCudaGrid g;
  for (int a = 0; a < 3; ++a) {
    g.nb[a] = s.nb[a];
    g.origin[a] = s.origin[a];
  }
  g.voxel = s.voxel;
  g.inv_voxel = s.inv_voxel;
  g.model = s.model;
  return g;
}

OccupancyUpdateStats from_cuda(const cuda::OccCudaStats& c) {
  OccupancyUpdateStats s;
  s.rays = c.rays;
  s.hit_voxels = c.hit_voxels;
  s.miss_voxels = c.miss_voxels;
  s.skipped_blocks = c.skipped_blocks;
  return s;
}
#endif

void check_cuda_storage(const OccupancyMapConfig& config, Device device) {
  // Before the availability check, so that the refusal does not depend on the machine.
  if (device.is_cuda() && built_with_cuda() && config.storage != OccupancyStorage::kDense)
    fail(ErrorCode::kUnsupported,
         "config.storage: block-sparse occupancy maps have no CUDA backend; use "
         "OccupancyStorage::kDense on device = " +
             device.str());
}

}  // namespace

OccupancyMap::OccupancyMap(const OccupancyMapConfig& config, Device device) {
  detail::check_occupancy_config(config);
  check_cuda_storage(config, device);
  detail::check_device_usable(Op::kOccupancyUpdate, device, "device");
  if (config.storage == OccupancyStorage::kDense) {
    const std::uint64_t bytes = detail::dense_bytes(config.dense_dims);
    if (bytes > config.memory_cap_bytes)
      fail(ErrorCode::kResourceLimit,
           "config.dense_dims " + str(config.dense_dims.transpose()) + " need " + str(bytes) +
               " bytes, more than config.memory_cap_bytes = " + str(config.memory_cap_bytes));
    if (bytes / kOccBytesPerBlock * kernels::kOccBlockVoxels > (std::uint64_t{1} << 31))
      fail(ErrorCode::kResourceLimit, "config.dense_dims: more than 2^31 voxels");
  }
  auto impl = std::make_unique<Impl>();
  detail::out_of_memory_as_error("OccupancyMap", [&] { impl->init(config, device); });
#ifdef PILEKIT_HAS_CUDA
  if (device.is_cuda())
    impl->gpu.reset(new cuda::OccupancyCuda(cuda_grid(impl->store), device.index()));
#endif
  impl_ = std::move(impl);
}

OccupancyMap::Impl::Impl(const Impl& o) : cfg(o.cfg), device(o.device) {
  // Under the source's mirror lock: a concurrent const query of `o` may be refreshing its mirror.
  const std::lock_guard<std::mutex> lock(o.mirror_mutex);
  store = o.store;
#ifdef PILEKIT_HAS_CUDA
  if (o.gpu) gpu.reset(o.gpu->clone().release());
#endif
  mirror_stale.store(o.mirror_stale.load());
}

const cpu::OccupancyStore& OccupancyMap::Impl::host() const {
#ifdef PILEKIT_HAS_CUDA
  if (gpu && mirror_stale.load(std::memory_order_acquire)) {
    const std::lock_guard<std::mutex> lock(mirror_mutex);
    if (mirror_stale.load(std::memory_order_relaxed)) {
      gpu->download(store.log_odds.data());
      mirror_stale.store(false, std::memory_order_release);
    }
  }
#endif
  return store;
}

namespace detail {

OccupancyMap occupancy_map_cuda_emulated(const OccupancyMapConfig& config, bool reverse) {
#ifndef PILEKIT_HAS_CUDA
  (void)config;
  (void)reverse;
  fail(ErrorCode::kUnsupported, "occupancy_map_cuda_emulated: pilekit was built without CUDA");
#else
  check_cuda_storage(config, Device::cuda(0));
  OccupancyMap m(config);
  m.impl().gpu.reset(
      new cuda::OccupancyCuda(cuda_grid(m.impl().store), 0, /*emulate=*/true, reverse));
  return m;
#endif
}

}  // namespace detail

OccupancyMap::~OccupancyMap() = default;
OccupancyMap::OccupancyMap(OccupancyMap&&) noexcept = default;
OccupancyMap& OccupancyMap::operator=(OccupancyMap&&) noexcept = default;
OccupancyMap::OccupancyMap(const OccupancyMap& o) : impl_(std::make_unique<Impl>(*o.impl_)) {}
OccupancyMap& OccupancyMap::operator=(const OccupancyMap& o) {
  if (this != &o) impl_ = std::make_unique<Impl>(*o.impl_);
  return *this;
}

namespace detail {

void check_update_options(const OccupancyUpdateOptions& o, const char* name) {
  const std::string n(name);
  // (an unknown mode carved rays in insert_points but ran projective in insert_depth; found by a
  // review)
  if (o.mode != OccupancyUpdateMode::kRayCarving && o.mode != OccupancyUpdateMode::kProjective)
    fail(ErrorCode::kInvalidArgument,
         n + ".mode is not an OccupancyUpdateMode (value " + str(static_cast<int>(o.mode)) + ")");
  // (bounded: the kernels take it in float, where 1e-46 became 0, "no limit", and 1e300 inf)
  if (!(o.max_range <= 0 || (o.max_range >= 1e-6 && o.max_range <= kMaxPositionMetres)))
    fail(ErrorCode::kInvalidArgument, n + ".max_range = " + str(o.max_range) +
                                          " (must be <= 0 for no limit, or in [1e-6, 1e9] m)");
  if (o.pixel_stride < 1 || o.pixel_stride > 65536)  // (the pixel loops add it in int)
    fail(ErrorCode::kInvalidArgument,
         n + ".pixel_stride = " + str(o.pixel_stride) + " (must be in [1, 65536])");
  if (!(std::isfinite(o.projective_band) && o.projective_band <= kMaxPositionMetres))
    fail(ErrorCode::kInvalidArgument, n + ".projective_band = " + str(o.projective_band) +
                                          " (must be <= 1e9 m; <= 0 for the default)");
}

void check_sensor_in_key_range(const cpu::OccupancyStore& s, const Eigen::Vector3d& p,
                               const std::string& name) {
  const float pf[3] = {static_cast<float>(p[0]), static_cast<float>(p[1]),
                       static_cast<float>(p[2])};
  float q[3];
  if (!kernels::occ_grid_point(pf, s.origin, s.inv_voxel, q))
    fail(ErrorCode::kInvalidArgument,
         name + " lies outside the map's key range (2^20 voxels, " +
             str(double(kernels::kOccMaxKey) * s.voxel) +
             " m, from config.origin along each axis): its rays cannot be traced");
}

void check_cuda_options(const OccupancyUpdateOptions& o) {
  if (o.early_exit)
    fail(ErrorCode::kUnsupported,
         "options.early_exit (approximate carving) has no CUDA backend; CUDA maps carve exactly "
         "(set options.early_exit = false)");
}

void check_depth_image(const DepthImage& depth, Device device, const std::string& name) {
  const bool has16 = !depth.u16.empty(), has32 = !depth.f32.empty();
  if (has16 == has32)
    fail(ErrorCode::kInvalidArgument, name + " must set exactly one of u16 and f32");
  if (has16) {
    check_view(depth.u16, name + ".u16");
    check_device(depth.u16, device, name + ".u16");
    check_positive(depth.depth_scale, (name + ".depth_scale").c_str());
    if (!(depth.depth_scale >= 1e-9 && depth.depth_scale <= 1e3))  // (as the TSDF's)
      fail(ErrorCode::kInvalidArgument,
           name + ".depth_scale must be in [1e-9, 1e3], got " + str(depth.depth_scale));
  } else {
    check_view(depth.f32, name + ".f32");
    check_device(depth.f32, device, name + ".f32");
  }
}

}  // namespace detail

OccupancyUpdateStats OccupancyMap::Impl::insert_points(const float* pts, std::int64_t n,
                                                       std::int64_t stride,
                                                       const Eigen::Vector3d& origin,
                                                       const OccupancyUpdateOptions& o) {
  const float org[3] = {static_cast<float>(origin[0]), static_cast<float>(origin[1]),
                        static_cast<float>(origin[2])};
  return cpu::occupancy_insert_points(store, pts, n, stride, org, static_cast<float>(o.max_range),
                                      o.discretize, nullptr, false, o.early_exit);
}

OccupancyUpdateStats OccupancyMap::insert_points(PointsView<const float> points_W,
                                                 const Eigen::Vector3d& sensor_origin_W,
                                                 const OccupancyUpdateOptions& options) {
  detail::check_view(points_W, "points_W");
  detail::check_device(points_W, impl_->device, "points_W");
  if (points_W.shape[1] != 3)
    fail(ErrorCode::kShapeMismatch,
         "points_W has " + str(points_W.shape[1]) + " columns, expected 3 (x, y, z)");
  detail::check_position(sensor_origin_W, "sensor_origin_W");
  detail::check_sensor_in_key_range(impl_->store, sensor_origin_W, "sensor_origin_W");
  detail::check_update_options(options, "options");
  if (options.mode == OccupancyUpdateMode::kProjective)
    fail(ErrorCode::kInvalidArgument,
         "options.mode = kProjective needs a depth image: use insert_depth");
  if (impl_->gpu) {
    detail::check_cuda_options(options);
#ifdef PILEKIT_HAS_CUDA
    const float org[3] = {static_cast<float>(sensor_origin_W[0]),
                          static_cast<float>(sensor_origin_W[1]),
                          static_cast<float>(sensor_origin_W[2])};
    impl_->mirror_stale.store(true);
    return from_cuda(impl_->gpu->insert_points(
        points_W.data, points_W.shape[0], points_W.strides[0], points_W.strides[1], org,
        static_cast<float>(options.max_range), options.discretize));
#endif
  }
  if (points_W.strides[1] == 1)
    return impl_->insert_points(points_W.data, points_W.shape[0], points_W.strides[0],
                                sensor_origin_W, options);
  std::vector<float> packed;
  try {
    packed.resize(3 * static_cast<std::size_t>(points_W.shape[0]));
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory,
         "occupancy update ran out of memory packing points_W's strided columns; map unchanged");
  }
  for (std::int64_t i = 0; i < points_W.shape[0]; ++i)
    for (int a = 0; a < 3; ++a)
      packed[3 * i + a] = points_W.data[i * points_W.strides[0] + a * points_W.strides[1]];
  return impl_->insert_points(packed.data(), points_W.shape[0], 3, sensor_origin_W, options);
}

OccupancyUpdateStats OccupancyMap::Impl::insert_depth(const DepthImage& depth,
                                                      const CameraIntrinsics& K,
                                                      const Transform& T_W_C,
                                                      const OccupancyUpdateOptions& o) {
#ifdef PILEKIT_HAS_CUDA
  if (gpu) {
    float r[9], t[3];
    for (int a = 0; a < 3; ++a) {
      for (int b = 0; b < 3; ++b) r[3 * a + b] = static_cast<float>(T_W_C.linear()(a, b));
      t[a] = static_cast<float>(T_W_C.translation()(a));
    }
    const float fx = static_cast<float>(K.fx), fy = static_cast<float>(K.fy),
                cx = static_cast<float>(K.cx), cy = static_cast<float>(K.cy);
    cuda::OccCudaDepth d;
    d.rows = depth.rows();
    d.cols = depth.cols();
    if (!depth.u16.empty()) {
      d.u16 = depth.u16.data;
      d.s0 = depth.u16.strides[0];
      d.s1 = depth.u16.strides[1];
      d.scale = static_cast<float>(depth.depth_scale);
    } else {
      d.f32 = depth.f32.data;
      d.s0 = depth.f32.strides[0];
      d.s1 = depth.f32.strides[1];
    }
    mirror_stale.store(true);
    if (o.mode == OccupancyUpdateMode::kRayCarving)
      return from_cuda(gpu->insert_depth(d, fx, fy, cx, cy, r, t, o.pixel_stride,
                                         static_cast<float>(o.max_range), o.discretize));
    const float band =
        o.projective_band > 0 ? static_cast<float>(o.projective_band) : 0.8660254f * store.voxel;
    return from_cuda(
        gpu->projective(d, fx, fy, cx, cy, r, t, band, static_cast<float>(o.max_range)));
  }
#endif
  // the image's points or metres: out of memory there is kOutOfMemory, the map unchanged
  const auto converted = [](auto&& convert) {
    try {
      return convert();
    } catch (const std::bad_alloc&) {
      fail(ErrorCode::kOutOfMemory,
           "occupancy update ran out of memory converting the depth image; map unchanged");
    } catch (const std::length_error&) {  // (a vector larger than the address space allows)
      fail(ErrorCode::kOutOfMemory,
           "occupancy update: the depth image's points do not fit in memory; map unchanged");
    }
  };
  if (o.mode == OccupancyUpdateMode::kRayCarving) {
    const std::vector<float> pts =
        converted([&] { return cpu::depth_to_points(depth, K, T_W_C, o.pixel_stride); });
    return insert_points(pts.data(), static_cast<std::int64_t>(pts.size() / 3), 3,
                         T_W_C.translation(), o);
  }
  const std::vector<float> d = converted([&] { return cpu::depth_to_metres(depth); });
  float r[9], t[3];
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) r[3 * a + b] = static_cast<float>(T_W_C.linear()(a, b));
    t[a] = static_cast<float>(T_W_C.translation()(a));
  }
  const float band =
      o.projective_band > 0 ? static_cast<float>(o.projective_band) : 0.8660254f * store.voxel;
  return cpu::occupancy_projective(
      store, d.data(), static_cast<int>(depth.rows()), static_cast<int>(depth.cols()),
      static_cast<float>(K.fx), static_cast<float>(K.fy), static_cast<float>(K.cx),
      static_cast<float>(K.cy), r, t, band, static_cast<float>(o.max_range), o.pixel_stride);
}

OccupancyUpdateStats OccupancyMap::insert_depth(const DepthImage& depth,
                                                const CameraIntrinsics& intrinsics,
                                                const Transform& T_W_C,
                                                const OccupancyUpdateOptions& options) {
  detail::check_depth_image(depth, impl_->device, "depth");
  detail::check_intrinsics(intrinsics, "intrinsics");
  detail::check_rigid(T_W_C, "T_W_C");
  detail::check_sensor_in_key_range(impl_->store, T_W_C.translation(), "T_W_C's translation");
  detail::check_update_options(options, "options");
  if (impl_->gpu && options.mode == OccupancyUpdateMode::kRayCarving)
    detail::check_cuda_options(options);
  return impl_->insert_depth(depth, intrinsics, T_W_C, options);
}

Eigen::Vector3i OccupancyMap::key_of(const Eigen::Vector3d& p) const {
  const cpu::OccupancyStore& s = impl_->store;
  Eigen::Vector3i k;
  for (int a = 0; a < 3; ++a) {
    const float q = kernels::occ_to_grid(static_cast<float>(p[a]), s.origin[a], s.inv_voxel);
    if (!kernels::occ_in_key_range(q))  // also NaN: the float -> int conversion would be UB
      fail(ErrorCode::kInvalidArgument, "key_of: p_W[" + str(a) + "] = " + str(p[a]) +
                                            " is not finite or outside the key range |i| < " +
                                            str(kernels::kOccMaxKey));
    k[a] = kernels::occ_floor(q);
  }
  return k;
}

Eigen::Vector3d OccupancyMap::center_of(const Eigen::Vector3i& k) const {
  const OccupancyMapConfig& c = impl_->cfg;
  return c.origin + (k.cast<double>() + Eigen::Vector3d::Constant(0.5)) * c.voxel_size;
}

float OccupancyMap::Impl::log_odds_at(const Eigen::Vector3i& key) const {
  for (int a = 0; a < 3; ++a)
    if (key[a] <= -kernels::kOccMaxKey || key[a] >= kernels::kOccMaxKey)
      return std::numeric_limits<float>::quiet_NaN();
  const int k[3] = {key[0], key[1], key[2]};
  const cpu::OccupancyStore& s = host();
  const std::int64_t v = s.voxel_index(k);
  return v < 0 ? std::numeric_limits<float>::quiet_NaN() : s.log_odds[v];
}

float OccupancyMap::log_odds_at(const Eigen::Vector3i& key) const {
  return impl_->log_odds_at(key);
}

float OccupancyMap::probability_at(const Eigen::Vector3i& key) const {
  const float l = log_odds_at(key);
  return std::isnan(l) ? l : static_cast<float>(1.0 / (1.0 + std::exp(-static_cast<double>(l))));
}

VoxelState OccupancyMap::state_at(const Eigen::Vector3i& key) const {
  return impl_->state_of(log_odds_at(key));
}

namespace {
// Every observed voxel of a store in key order (observed_voxels, save_octomap_bt).
std::vector<OccupancyVoxel> observed_voxels_of(const cpu::OccupancyStore& s) {
  const std::int64_t nb = s.block_count();
  // Emitted in key order without sorting the voxels: the blocks are sorted by their coordinates,
  // then within one slab of blocks with the same bx the keys run x, then the rows of blocks with
  // the same by, then y, then the row's blocks in bz order, then z.
  std::vector<std::array<int, 3>> bc(static_cast<std::size_t>(nb));
  std::vector<std::int64_t> order(static_cast<std::size_t>(nb));
  for (std::int64_t b = 0; b < nb; ++b) {
    s.block_of(b, bc[b].data());
    order[b] = b;
  }
  std::sort(order.begin(), order.end(),
            [&](std::int64_t a, std::int64_t b) { return bc[a] < bc[b]; });
  constexpr int E = kernels::kOccBlockEdge;
  std::vector<OccupancyVoxel> out;
  const std::size_t n = order.size();
  for (std::size_t i = 0; i < n;) {
    std::size_t j = i;  // slab [i, j): the same bx
    while (j < n && bc[order[j]][0] == bc[order[i]][0]) ++j;
    for (int x = 0; x < E; ++x)
      for (std::size_t r = i; r < j;) {
        std::size_t e = r;  // row [r, e): the same by
        while (e < j && bc[order[e]][1] == bc[order[r]][1]) ++e;
        for (int y = 0; y < E; ++y)
          for (std::size_t t = r; t < e; ++t) {
            const std::int64_t b = order[t];
            const float* l =
                &s.log_odds[b * kernels::kOccBlockVoxels + kernels::occ_voxel_offset(x, y, 0)];
            for (int z = 0; z < E; ++z) {
              if (std::isnan(l[z])) continue;
              out.push_back(
                  {Eigen::Vector3i(bc[b][0] * E + x, bc[b][1] * E + y, bc[b][2] * E + z), l[z]});
            }
          }
        r = e;
      }
    i = j;
  }
  return out;
}
}  // namespace

std::vector<OccupancyVoxel> OccupancyMap::observed_voxels() const {
  const cpu::OccupancyStore& s = impl_->host();
  return detail::out_of_memory_as_error("observed_voxels", [&] { return observed_voxels_of(s); });
}

std::int64_t OccupancyMap::count(VoxelState st) const {
  std::int64_t n = 0;
  for (float l : impl_->host().log_odds) n += impl_->state_of(l) == st;
  return n;
}

std::uint64_t OccupancyMap::memory_bytes() const {
  const cpu::OccupancyStore& s = impl_->store;
  return s.log_odds.capacity() * sizeof(float) + s.bits.capacity() * sizeof(std::uint64_t) +
         (s.dense ? 0
                  : s.table.bytes() + s.block_keys.capacity() * 8 + s.block_coords.capacity() * 4);
}

std::int64_t OccupancyMap::block_count() const { return impl_->store.block_count(); }
void OccupancyMap::clear() {
#ifdef PILEKIT_HAS_CUDA
  if (impl_->gpu) {
    impl_->gpu->clear();
    impl_->mirror_stale.store(false);
  }
#endif
  impl_->store.clear();
}
const OccupancyMapConfig& OccupancyMap::config() const { return impl_->cfg; }
Device OccupancyMap::device() const { return impl_->device; }
float OccupancyMap::log_odds_hit() const { return impl_->store.model.hit; }
float OccupancyMap::log_odds_miss() const { return impl_->store.model.miss; }
float OccupancyMap::log_odds_min() const { return impl_->store.model.lmin; }
float OccupancyMap::log_odds_max() const { return impl_->store.model.lmax; }
float OccupancyMap::log_odds_occupied() const { return impl_->store.occupied_log_odds; }

bool OccupancyMap::octomap_export_available() noexcept {
#ifdef PILEKIT_WITH_OCTOMAP
  return true;
#else
  return false;
#endif
}

void OccupancyMap::save_octomap_bt(const std::string& path) const {
#ifndef PILEKIT_WITH_OCTOMAP
  (void)path;
  fail(ErrorCode::kUnsupported,
       "save_octomap_bt: pilekit was built without liboctomap (install liboctomap-dev and "
       "re-configure)");
#else
  const OccupancyMapConfig& c = impl_->cfg;
  for (int a = 0; a < 3; ++a) {
    const double r = c.origin[a] / c.voxel_size;
    if (std::abs(r - std::round(r)) > 1e-6)
      fail(ErrorCode::kInvalidArgument,
           "save_octomap_bt: config.origin must be a multiple of config.voxel_size on every axis "
           "so that voxels coincide with OctoMap cells");
  }
  if (path.empty()) fail(ErrorCode::kInvalidArgument, "save_octomap_bt: path is empty");
  // (OctoMap's nodes and the serialised tree: bad_alloc is kOutOfMemory naming this call)
  detail::out_of_memory_as_error("save_octomap_bt", [&] {
    const std::vector<OccupancyVoxel> vox = observed_voxels_of(impl_->host());
    octomap::OcTree tree(c.voxel_size);
    tree.setOccupancyThres(c.model.occupied_threshold);
    tree.setProbHit(c.model.prob_hit);
    tree.setProbMiss(c.model.prob_miss);
    tree.setClampingThresMin(c.model.clamp_min);
    tree.setClampingThresMax(c.model.clamp_max);
    for (const OccupancyVoxel& v : vox) {
      const Eigen::Vector3d p = center_of(v.key);
      octomap::OcTreeKey key;
      if (!tree.coordToKeyChecked(
              octomap::point3d(static_cast<float>(p[0]), static_cast<float>(p[1]),
                               static_cast<float>(p[2])),
              key))
        fail(ErrorCode::kInvalidArgument,
             "save_octomap_bt: voxel " + str(v.key.transpose()) + " lies outside OctoMap's range");
      tree.setNodeValue(key, v.log_odds, true);
    }
    tree.updateInnerOccupancy();
    std::ostringstream bt;
    if (!tree.writeBinary(bt))
      fail(ErrorCode::kIoError, "save_octomap_bt: OctoMap could not write the tree");
    const std::string bytes = bt.str();
    detail::write_file_atomically(path, bytes.data(), bytes.size(), "save_octomap_bt");
  });
#endif
}

}  // namespace pilekit
