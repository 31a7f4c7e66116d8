#include "pilekit/instance_map.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <new>
#include <string>
#include <vector>

#include "api/src/file_io.hpp"
#include "api/src/occupancy_impl.hpp"
#include "api/src/validate.hpp"
#include "backends/cpu/instance_cpu.hpp"
#include "backends/cpu/parallel_for.hpp"

namespace pilekit {

using detail::fail;
using detail::str;

namespace {
/// The configuration of every instance grid: the background's origin and model, block-sparse,
/// at instance_voxel_size when set, under instance_memory_cap_bytes.
OccupancyMapConfig instance_grid_config(const InstanceMapConfig& c) {
  OccupancyMapConfig g = c.background;
  g.storage = OccupancyStorage::kBlockSparse;
  if (c.instance_voxel_size > 0) g.voxel_size = c.instance_voxel_size;
  g.memory_cap_bytes = c.instance_memory_cap_bytes;
  return g;
}
}  // namespace

struct InstanceMap::Impl {
  InstanceMapConfig cfg;
  Device device;
  OccupancyMap background;
  std::vector<OccupancyMap> instances;
  std::vector<int> classes;
  OccupancyMapConfig instance_cfg;

  Impl(const InstanceMapConfig& c, Device d)
      : cfg(c), device(d), background(c.background, d), instance_cfg(instance_grid_config(c)) {}
  /// With a background grid made already (InstanceMap::load).
  Impl(const InstanceMapConfig& c, Device d, OccupancyMap&& bg)
      : cfg(c), device(d), background(std::move(bg)), instance_cfg(instance_grid_config(c)) {}
};

namespace {

constexpr int kMaxLabels = 65535;
constexpr std::int64_t kMaxLabelInstancePairs = std::int64_t{1} << 26;

void check_instance_config(const InstanceMapConfig& c) {
  detail::check_occupancy_config(c.background);
  if (!std::isfinite(c.instance_voxel_size))
    fail(ErrorCode::kInvalidArgument, "config.instance_voxel_size must be finite");
  if (c.instance_voxel_size > 0 && !(c.instance_voxel_size >= 1e-5 && c.instance_voxel_size <= 100))
    fail(ErrorCode::kInvalidArgument,
         "config.instance_voxel_size must be <= 0 (the background's) "
         "or in [1e-5, 100] m, got " +
             str(c.instance_voxel_size));
  // Below one block every frame with a mask would be refused whole, the background's update too.
  if (c.instance_memory_cap_bytes < kOccMinSparseCapBytes)
    fail(ErrorCode::kInvalidArgument,
         "config.instance_memory_cap_bytes = " + str(c.instance_memory_cap_bytes) +
             " holds no block of an instance grid (" + str(kOccMinSparseCapBytes) +
             " bytes at least)");
  // The instance grids' own configuration too (their finer voxels put the same origin farther
  // out in voxels), here rather than when the first instance appears in an integrate.
  try {
    detail::check_occupancy_config(instance_grid_config(c));
  } catch (const Error& e) {
    fail(e.code(),
         "the instance grids (config.background at config.instance_voxel_size): " + e.message());
  }
  if (!(c.iou_threshold >= 0 && c.iou_threshold <= 1))
    fail(ErrorCode::kInvalidArgument, "config.iou_threshold must be in [0, 1]");
  if (!(c.coverage_threshold >= 0 && c.coverage_threshold <= 1))
    fail(ErrorCode::kInvalidArgument, "config.coverage_threshold must be in [0, 1]");
  if (c.pixel_stride < 1 || c.pixel_stride > 65536)  // (the pixel loops add it in int)
    fail(ErrorCode::kInvalidArgument,
         "config.pixel_stride = " + str(c.pixel_stride) + " (must be in [1, 65536])");
  // (bounded as the occupancy update's: the kernels take them in float)
  if (!(c.max_range <= 0 || (c.max_range >= 1e-6 && c.max_range <= 1e9)))
    fail(ErrorCode::kInvalidArgument, "config.max_range = " + str(c.max_range) +
                                          " (must be <= 0 for none, or in [1e-6, 1e9] m)");
  detail::check_positive(c.render_depth_factor, "config.render_depth_factor");
  detail::check_positive(c.render_invalid_range, "config.render_invalid_range");
  if (!(c.render_depth_factor <= 1e6 && c.render_invalid_range <= 1e9))
    fail(ErrorCode::kInvalidArgument,
         "config.render_depth_factor must be <= 1e6 and config.render_invalid_range <= 1e9 m");
  if (c.uncertain_label == 0)
    fail(ErrorCode::kInvalidArgument, "config.uncertain_label must not be 0 (0 = no instance)");
}

cpu::FrameCamera frame_camera(const CameraIntrinsics& K, const Transform& T, int rows, int cols) {
  cpu::FrameCamera cam;
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) cam.r_wc[3 * a + b] = static_cast<float>(T.linear()(a, b));
    cam.t_wc[a] = static_cast<float>(T.translation()(a));
  }
  cam.fx = static_cast<float>(K.fx);
  cam.fy = static_cast<float>(K.fy);
  cam.cx = static_cast<float>(K.cx);
  cam.cy = static_cast<float>(K.cy);
  cam.rows = rows;
  cam.cols = cols;
  return cam;
}

}  // namespace

InstanceMap::InstanceMap(const InstanceMapConfig& config, Device device) {
  check_instance_config(config);
  detail::check_device_usable(Op::kInstanceFusion, device, "device");
  impl_ = detail::out_of_memory_as_error("InstanceMap",
                                         [&] { return std::make_unique<Impl>(config, device); });
}
InstanceMap::~InstanceMap() = default;
InstanceMap::InstanceMap(InstanceMap&&) noexcept = default;
InstanceMap& InstanceMap::operator=(InstanceMap&&) noexcept = default;

int InstanceMap::instance_count() const { return static_cast<int>(impl_->instances.size()); }
const OccupancyMap& InstanceMap::background() const { return impl_->background; }
const InstanceMapConfig& InstanceMap::config() const { return impl_->cfg; }

int InstanceMap::class_of(int id) const {
  if (id < 0 || id >= instance_count())
    fail(ErrorCode::kInvalidArgument, "class_of: id " + str(id) + " is not an instance (0 .. " +
                                          str(instance_count() - 1) + ")");
  return impl_->classes[id];
}

const OccupancyMap& InstanceMap::instance(int id) const {
  if (id < 0 || id >= instance_count())
    fail(ErrorCode::kInvalidArgument, "instance: id " + str(id) + " is not an instance (0 .. " +
                                          str(instance_count() - 1) + ")");
  return impl_->instances[id];
}

std::vector<std::uint8_t> InstanceMap::render_mask(int id, const DepthImage& depth,
                                                   const CameraIntrinsics& K,
                                                   const Transform& T_W_C) const {
  const OccupancyMap& inst = instance(id);
  detail::check_depth_image(depth, impl_->device, "depth");
  detail::check_intrinsics(K, "intrinsics");
  detail::check_rigid(T_W_C, "T_W_C");
  const int rows = static_cast<int>(depth.rows()), cols = static_cast<int>(depth.cols());
  return detail::out_of_memory_as_error("render_mask", [&] {
    const std::vector<float> d = cpu::depth_to_metres(depth);
    std::vector<std::uint8_t> out(static_cast<std::size_t>(rows) * cols, 0);
    cpu::render_instance_mask(inst.impl().store, d.data(), frame_camera(K, T_W_C, rows, cols),
                              impl_->cfg.pixel_stride,
                              static_cast<float>(impl_->cfg.render_depth_factor),
                              static_cast<float>(impl_->cfg.render_invalid_range), out.data());
    return out;
  });
}

InstanceFusionResult InstanceMap::integrate(const InstanceFrame& f) {
  // Out of host memory anywhere (the map is unchanged then: below) is kOutOfMemory.
  try {
    return integrate_frame(f);
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory, "InstanceMap::integrate ran out of memory; map unchanged");
  }
}

InstanceFusionResult InstanceMap::integrate_frame(const InstanceFrame& f) {
  Impl& m = *impl_;
  const InstanceMapConfig& cfg = m.cfg;
  // ---- validation: everything before any change -----------------------------------------------
  detail::check_depth_image(f.depth, m.device, "frame.depth");
  detail::check_view(f.labels, "frame.labels");
  detail::check_device(f.labels, m.device, "frame.labels");
  detail::check_shape(f.labels, f.depth.rows(), f.depth.cols(), "frame.labels");
  detail::check_intrinsics(f.intrinsics, "frame.intrinsics");
  detail::check_rigid(f.T_W_C, "frame.T_W_C");
  detail::check_sensor_in_key_range(m.background.impl().store, f.T_W_C.translation(),
                                    "frame.T_W_C's translation");
  if (f.class_ids.size() > static_cast<std::size_t>(kMaxLabels))
    fail(ErrorCode::kResourceLimit, "frame.class_ids has " + str(f.class_ids.size()) +
                                        " labels, more than the limit of " + str(kMaxLabels));
  const int n_labels = static_cast<int>(f.class_ids.size());
  // Tracking keeps one intersection count per (label, instance) pair.
  if ((static_cast<std::int64_t>(n_labels) + 1) * std::max<std::int64_t>(instance_count(), 1) >
      kMaxLabelInstancePairs)
    fail(ErrorCode::kResourceLimit, "frame.class_ids has " + str(n_labels) + " labels for " +
                                        str(instance_count()) +
                                        " instances: more than 2^26 label-instance pairs to track");
  if (cfg.uncertain_label >= 0 && cfg.uncertain_label <= n_labels)
    fail(ErrorCode::kInvalidArgument,
         "config.uncertain_label = " + str(cfg.uncertain_label) +
             " collides with a label in [0, frame.class_ids.size() = " + str(n_labels) + "]");
  const int rows = static_cast<int>(f.depth.rows()), cols = static_cast<int>(f.depth.cols());
  {
    // Rows in parallel (the first bad column of each), then the first bad pixel is reported.
    std::vector<int> bad_u(rows, -1);
    cpu::parallel_for(
        rows,
        [&](std::int64_t v) {
          for (int u = 0; u < cols; ++u) {
            const std::int32_t l =
                f.labels.data[v * f.labels.strides[0] + u * f.labels.strides[1]];
            if ((l < 0 || l > n_labels) && l != cfg.uncertain_label) {
              bad_u[v] = u;
              return;
            }
          }
        },
        16);
    for (int v = 0; v < rows; ++v) {
      if (bad_u[v] < 0) continue;
      const int u = bad_u[v];
      const std::int32_t l = f.labels.data[v * f.labels.strides[0] + u * f.labels.strides[1]];
      fail(ErrorCode::kInvalidArgument,
           "frame.labels: pixel (" + str(v) + ", " + str(u) + ") has label " + str(l) +
               ", beyond the declared count (frame.class_ids.size() = " + str(n_labels) +
               ") and not config.uncertain_label");
    }
  }
  auto label_at = [&](int v, int u) {
    return f.labels.data[v * f.labels.strides[0] + u * f.labels.strides[1]];
  };

  // ---- tracking -------------------------------------------------------------------------------
  const int stride = cfg.pixel_stride;
  const std::vector<float> depth = cpu::depth_to_metres(f.depth);
  const cpu::FrameCamera cam = frame_camera(f.intrinsics, f.T_W_C, rows, cols);
  const int n_inst = static_cast<int>(m.instances.size());
  // Which instances take part (their mask is rendered below, once the masks' areas are known).
  std::vector<std::uint8_t> rendered(n_inst, 0);
  for (int i = 0; i < n_inst; ++i) {
    bool wanted = true;
    if (cfg.match_class) {
      wanted = false;
      for (int c : f.class_ids) wanted = wanted || c == m.classes[i];
    }
    rendered[i] = wanted;
  }
  // The used pixels' points (before the tracking, which needs to know which masks have any).
  float r[9], t[3];
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) r[3 * a + b] = cam.r_wc[3 * a + b];
    t[a] = cam.t_wc[a];
  }
  // Back-projection of the used pixels in parallel (code per pixel: -1 skipped, 0 background
  // only, l > 0 mask l), then a serial pass that keeps image order in every list.
  const int prow = (rows + stride - 1) / stride, pcol = (cols + stride - 1) / stride;
  const std::size_t n_px = static_cast<std::size_t>(prow) * pcol;
  std::vector<float> px_p(3 * n_px);
  std::vector<std::int32_t> px_code(n_px);
  cpu::parallel_for(
      prow,
      [&](std::int64_t pv) {
        const int v = static_cast<int>(pv) * stride;
        for (int pu = 0; pu < pcol; ++pu) {
          const int u = pu * stride;
          const std::size_t k = static_cast<std::size_t>(pv) * pcol + pu;
          const std::int32_t l = label_at(v, u);
          const float z = depth[static_cast<std::size_t>(v) * cols + u];
          if (l == cfg.uncertain_label || !(z > 0.0f)) {
            px_code[k] = -1;
            continue;
          }
          kernels::occ_backproject(float(u), float(v), z, cam.fx, cam.fy, cam.cx, cam.cy, r, t,
                                   &px_p[3 * k]);
          px_code[k] = l > 0 ? l : 0;
        }
      },
      8);
  // Beyond max range an end point is no hit in the background; nor in its instance. Nor is one
  // whose voxel key lies outside the instance grids' key range (2^20 voxels from the origin:
  // 10 m at 1e-5 m voxels), which their update skips: counted, such points made instances
  // without a voxel (found by a review).
  // The range test is the background's own (kernels::occ_ray_end in its voxel units, the same
  // float operations), so a point at max_range to within rounding is an end point in both grids
  // or in neither (a world-metre test here disagreed at some depths; found by a review).
  float inst_origin[3];
  for (int a = 0; a < 3; ++a) inst_origin[a] = static_cast<float>(m.instance_cfg.origin[a]);
  const float inst_inv = static_cast<float>(1.0 / m.instance_cfg.voxel_size);
  const cpu::OccupancyStore& bg = m.background.impl().store;
  const float max_range_f = static_cast<float>(cfg.max_range);
  const float max_vox = max_range_f > 0 ? max_range_f * bg.inv_voxel : -1.0f;
  float bg_cam[3];
  const bool bg_cam_ok = kernels::occ_grid_point(t, bg.origin, bg.inv_voxel, bg_cam);
  auto in_range = [&](const float* p) {
    float q[3];
    if (!kernels::occ_grid_point(p, inst_origin, inst_inv, q)) return false;
    if (!(cfg.max_range > 0)) return true;
    float qb[3], q1[3];
    if (bg_cam_ok && kernels::occ_grid_point(p, bg.origin, bg.inv_voxel, qb))
      return kernels::occ_ray_end(bg_cam, qb, max_vox, q1);
    // (a point the background cannot hold: by distance in metres)
    const float dx = p[0] - t[0], dy = p[1] - t[1], dz = p[2] - t[2];
    return dx * dx + dy * dy + dz * dz <= max_range_f * max_range_f;
  };
  std::vector<std::int64_t> mask_area(n_labels + 1, 0), rend_area(n_inst, 0);
  // pixels of each mask with a point to fuse: a depth (> 0), within max_range, and not the
  // uncertain label. A mask without any gets -1: given an instance, it would add an empty grid
  // that no later frame can match (found by a review: objects seen only beyond max_range made a
  // new, empty instance every frame).
  std::vector<std::int64_t> with_depth(n_labels + 1, 0);
  std::vector<std::int64_t> inter(static_cast<std::size_t>(n_labels + 1) * std::max(n_inst, 1), 0);
  for (int v = 0; v < rows; v += stride)
    for (int u = 0; u < cols; u += stride) {
      const std::int32_t l = label_at(v, u);
      if (l > 0 && l <= n_labels) ++mask_area[l];
    }
  for (std::size_t k = 0; k < n_px; ++k) {
    const std::int32_t l = px_code[k];
    if (l > 0 && l <= n_labels && in_range(&px_p[3 * k])) ++with_depth[l];
  }
  // Each instance's mask is rendered into one image-sized buffer, counted, and cleared: one
  // buffer for all instances (one each took rows x cols bytes per instance: 3 GB for 10,000
  // instances of a 640 x 480 frame). A rendered mask is 0 outside its pixel box (whose corner
  // lies on the stride lattice): only the box is counted. Uncertain pixels are in neither mask.
  std::vector<std::uint8_t> mask(n_inst > 0 ? static_cast<std::size_t>(rows) * cols : 0, 0);
  for (int i = 0; i < n_inst; ++i) {
    if (!rendered[i]) continue;
    const cpu::PixelBox b =
        cpu::render_instance_mask(m.instances[i].impl().store, depth.data(), cam, stride,
                                  static_cast<float>(cfg.render_depth_factor),
                                  static_cast<float>(cfg.render_invalid_range), mask.data());
    if (b.empty()) continue;
    for (int v = b.v0; v <= b.v1; v += stride) {
      std::uint8_t* row = &mask[static_cast<std::size_t>(v) * cols];
      for (int u = b.u0; u <= b.u1; u += stride) {
        if (!row[u]) continue;
        const std::int32_t l = label_at(v, u);
        if (l == cfg.uncertain_label) continue;
        ++rend_area[i];
        if (l > 0 && l <= n_labels) ++inter[static_cast<std::size_t>(l) * n_inst + i];
      }
      std::fill(row + b.u0, row + b.u1 + 1, std::uint8_t{0});
    }
  }
  InstanceFusionResult res;
  res.instance_of_label.assign(n_labels, -1);
  res.iou.assign(n_labels, 0.0);
  res.coverage.assign(n_labels, 0.0);
  res.created.assign(n_labels, 0);
  std::vector<int> new_classes;
  for (int l = 1; l <= n_labels; ++l) {
    if (mask_area[l] == 0 || with_depth[l] == 0) continue;
    int best = -1;
    double best_iou = -1, best_cov = 0;
    for (int i = 0; i < n_inst; ++i) {
      if (!rendered[i] || (cfg.match_class && m.classes[i] != f.class_ids[l - 1])) continue;
      const double in = static_cast<double>(inter[static_cast<std::size_t>(l) * n_inst + i]);
      const double uni = static_cast<double>(mask_area[l] + rend_area[i]) - in;
      const double iou = uni > 0 ? in / uni : 0.0;
      if (iou > best_iou) {
        best_iou = iou;
        best = i;
        best_cov = rend_area[i] > 0 ? in / static_cast<double>(rend_area[i]) : 0.0;
      }
    }
    if (best >= 0) {
      res.iou[l - 1] = best_iou;
      res.coverage[l - 1] = best_cov;
    }
    if (best < 0 || (best_iou < cfg.iou_threshold && best_cov < cfg.coverage_threshold)) {
      res.instance_of_label[l - 1] = n_inst + static_cast<int>(new_classes.size());
      res.created[l - 1] = 1;
      new_classes.push_back(f.class_ids[l - 1]);
    } else {
      res.instance_of_label[l - 1] = best;
    }
  }

  // ---- points: background rays (end free for instance pixels), instance end points ------------
  const int n_total = n_inst + static_cast<int>(new_classes.size());
  std::size_t n_pts = 0;
  std::vector<std::size_t> n_inst_pts(n_total, 0);
  for (std::size_t k = 0; k < n_px; ++k) {
    const std::int32_t l = px_code[k];
    if (l < 0) continue;
    ++n_pts;
    if (l > 0 && in_range(&px_p[3 * k])) ++n_inst_pts[res.instance_of_label[l - 1]];
  }
  std::vector<float> pts(3 * n_pts);
  std::vector<std::uint8_t> end_free(n_pts);
  std::vector<std::vector<float>> inst_pts(n_total);
  for (int i = 0; i < n_total; ++i) inst_pts[i].resize(3 * n_inst_pts[i]);
  std::fill(n_inst_pts.begin(), n_inst_pts.end(), 0);
  std::size_t j = 0;
  for (std::size_t k = 0; k < n_px; ++k) {
    const std::int32_t l = px_code[k];
    if (l < 0) continue;
    const float* p = &px_p[3 * k];
    for (int a = 0; a < 3; ++a) pts[3 * j + a] = p[a];
    end_free[j++] = l > 0 ? 1 : 0;
    if (l > 0 && in_range(p)) {
      const int i = res.instance_of_label[l - 1];
      float* q = &inst_pts[i][3 * n_inst_pts[i]++];
      for (int a = 0; a < 3; ++a) q[a] = p[a];
    }
  }
  // Memory caps of the instance grids, checked before anything changes.
  std::vector<OccupancyMap> fresh;
  for (std::size_t k = 0; k < new_classes.size(); ++k) fresh.emplace_back(m.instance_cfg, m.device);
  for (int i = 0; i < n_total; ++i) {
    const OccupancyMap& g = i < n_inst ? m.instances[i] : fresh[i - n_inst];
    const cpu::OccupancyStore& s = g.impl().store;
    const std::int64_t need = cpu::new_blocks_for_points(
        s, inst_pts[i].data(), static_cast<std::int64_t>(inst_pts[i].size() / 3));
    if (static_cast<std::uint64_t>(s.block_count() + need) > s.cap_blocks)
      fail(ErrorCode::kResourceLimit, "instance " + str(i) + "'s grid would need " +
                                          str(s.block_count() + need) +
                                          " blocks, more than config.instance_memory_cap_bytes "
                                          "allows; map unchanged");
  }
  // All or nothing: the instance grids first, the background last. Each update leaves its own
  // grid unchanged when it fails (the background's cap, or running out of memory); the mapped
  // instances it updated before are then put back from snapshots of their voxels taken here, and
  // new instances are dropped. The lists that take the new instances are grown here, so that
  // adding them cannot fail (running out of memory before the first update: kOutOfMemory from
  // integrate, the map unchanged).
  m.instances.reserve(m.instances.size() + new_classes.size());
  m.classes.reserve(m.classes.size() + new_classes.size());
  std::vector<cpu::OccupancySnapshot> snaps(n_inst);
  for (int i = 0; i < n_inst; ++i)
    if (!inst_pts[i].empty()) snaps[i] = cpu::occupancy_snapshot(m.instances[i].impl().store);
  int updated = 0;  // mapped instances [0, updated) may have changed
  // The grid that failed is unchanged; the ones before it go back. After a refusal (the
  // background's cap: "map unchanged") their arrays' capacities too; out of memory, without
  // allocating (capacity gained may stay, as for a single map).
  const auto restore = [&](bool exact) {
    for (int i = 0; i < updated; ++i)
      if (!inst_pts[i].empty())
        cpu::occupancy_restore(m.instances[i].impl().store, snaps[i], exact);
  };
  try {
    for (int i = 0; i < n_total; ++i) {
      OccupancyMap& g = i < n_inst ? m.instances[i] : fresh[i - n_inst];
      if (i < n_inst) updated = i + 1;
      if (inst_pts[i].empty()) continue;
      cpu::occupancy_insert_points(g.impl().store, inst_pts[i].data(),
                                   static_cast<std::int64_t>(inst_pts[i].size() / 3), 3, t, -1.0f,
                                   false, nullptr, true);
    }
    res.background = cpu::occupancy_insert_points(
        m.background.impl().store, pts.data(), static_cast<std::int64_t>(pts.size() / 3), 3, t,
        static_cast<float>(cfg.max_range), false, end_free.data(), false);
  } catch (const Error& e) {
    restore(e.code() != ErrorCode::kOutOfMemory);
    throw;
  } catch (...) {  // (std::bad_alloc: integrate reports kOutOfMemory)
    restore(false);
    throw;
  }
  for (std::size_t k = 0; k < new_classes.size(); ++k) {
    m.instances.push_back(std::move(fresh[k]));
    m.classes.push_back(new_classes[k]);
  }
  return res;
}

SurroundingGrids surrounding_grids(const InstanceMap& map, int target,
                                   const Eigen::Vector3d& center_W, double object_diagonal,
                                   const SurroundingGridOptions& o) {
  if (target < 0 || target >= map.instance_count())
    fail(ErrorCode::kInvalidArgument, "surrounding_grids: target " + str(target) +
                                          " is not an instance (0 .. " +
                                          str(map.instance_count() - 1) + ")");
  for (int a = 0; a < 3; ++a) detail::check_finite(center_W[a], "center_W");
  detail::check_positive(object_diagonal, "object_diagonal");
  if (o.grid_size < 1 || o.grid_size > 256)
    fail(ErrorCode::kInvalidArgument,
         "options.grid_size = " + str(o.grid_size) + " (must be in 1 .. 256)");
  if (!(o.other_threshold > 0 && o.other_threshold < 1))
    fail(ErrorCode::kInvalidArgument, "options.other_threshold must be in (0, 1)");
  detail::check_finite(o.ground_z, "options.ground_z");
  return detail::out_of_memory_as_error("surrounding_grids", [&] {
    SurroundingGrids g;
    g.grid_size = o.grid_size;
    g.pitch = object_diagonal / o.grid_size;
    g.origin = center_W - Eigen::Vector3d::Constant(0.5 * o.grid_size * g.pitch);
    const std::size_t n = static_cast<std::size_t>(o.grid_size) * o.grid_size * o.grid_size;
    g.self.assign(n, 0);
    g.other.assign(n, 0);
    g.free.assign(n, 0);
    g.unknown.assign(n, 0);
    std::vector<cpu::SurroundingSource> src;
    src.push_back(cpu::surrounding_source(map.background().impl().store, 2));
    const double org[3] = {g.origin[0], g.origin[1], g.origin[2]};
    const double end[3] = {org[0] + o.grid_size * g.pitch, org[1] + o.grid_size * g.pitch,
                           org[2] + o.grid_size * g.pitch};
    // Other instances whose blocks' box misses the grid's box contribute nothing: left out (in a
    // pile most of them), so each cell looks up only the grids near it. (Each store's blocks are
    // walked once, for the box both tests use.)
    for (int i = 0; i < map.instance_count(); ++i) {
      const cpu::SurroundingSource s =
          cpu::surrounding_source(map.instance(i).impl().store, i == target ? 0 : 1);
      if (i == target || cpu::source_overlaps_box(s, org, end)) src.push_back(s);
    }
    cpu::sample_surrounding(src, org, g.pitch, o.grid_size, occupancy_log_odds(o.other_threshold),
                            o.ground_no_entry, o.ground_z, g.self.data(), g.other.data(),
                            g.free.data(), g.unknown.data());
    return g;
  });
}

// ---- save / load ----------------------------------------------------------------------------
// File layout (little-endian), version 1:
//   magic "PKINSM\r\n" (8 bytes), u32 version, u32 header bytes (from the start, = 128),
//   f64 instance_voxel_size, iou_threshold, coverage_threshold, max_range, render_depth_factor,
//   render_invalid_range, i32 uncertain_label, u32 match_class (0 / 1), i32 pixel_stride, u32 0,
//   u64 instance count, zero padding to 128 bytes;
//   u64 n, then n bytes: the background grid as OccupancyMap::save writes it;
//   per instance in id order: i32 class id, u32 0, u64 n, then n bytes: its grid, as above;
//   u32 CRC-32 (IEEE) of every byte before it.

namespace {

constexpr char kInstanceMagic[8] = {'P', 'K', 'I', 'N', 'S', 'M', '\r', '\n'};
constexpr std::uint32_t kInstanceVersion = 1;
constexpr std::size_t kInstanceHeader = 128;

[[noreturn]] void instance_parse_fail(const std::string& msg) {
  fail(ErrorCode::kParseError, "instance map file: " + msg);
}

std::vector<unsigned char> instance_file_bytes(const InstanceMap::Impl& m) {
  std::vector<std::vector<unsigned char>> grids;
  grids.push_back(detail::occupancy_file_bytes(m.background));
  for (const OccupancyMap& g : m.instances) grids.push_back(detail::occupancy_file_bytes(g));
  std::size_t total = kInstanceHeader + 4 + 8;
  for (std::size_t i = 0; i < grids.size(); ++i) total += grids[i].size() + (i > 0 ? 16 : 0);
  std::vector<unsigned char> out(total, 0);
  const InstanceMapConfig& c = m.cfg;
  std::memcpy(out.data(), kInstanceMagic, 8);
  detail::put_bytes<std::uint32_t>(out, 8, kInstanceVersion);
  detail::put_bytes<std::uint32_t>(out, 12, kInstanceHeader);
  const double d[6] = {c.instance_voxel_size, c.iou_threshold,       c.coverage_threshold,
                       c.max_range,           c.render_depth_factor, c.render_invalid_range};
  for (int i = 0; i < 6; ++i) detail::put_bytes<double>(out, 16 + 8 * i, d[i]);
  detail::put_bytes<std::int32_t>(out, 64, c.uncertain_label);
  detail::put_bytes<std::uint32_t>(out, 68, c.match_class ? 1 : 0);
  detail::put_bytes<std::int32_t>(out, 72, c.pixel_stride);
  detail::put_bytes<std::uint64_t>(out, 80, m.instances.size());
  std::size_t at = kInstanceHeader;
  for (std::size_t i = 0; i < grids.size(); ++i) {
    if (i > 0) {
      detail::put_bytes<std::int32_t>(out, at, m.classes[i - 1]);
      at += 8;
    }
    detail::put_bytes<std::uint64_t>(out, at, grids[i].size());
    at += 8;
    std::memcpy(out.data() + at, grids[i].data(), grids[i].size());
    at += grids[i].size();
  }
  detail::put_bytes<std::uint32_t>(out, at, detail::crc32(out.data(), at));
  return out;
}

bool same_grid_geometry(const OccupancyMapConfig& a, const OccupancyMapConfig& b) {
  return a.storage == b.storage && a.voxel_size == b.voxel_size && a.origin == b.origin &&
         (a.storage == OccupancyStorage::kBlockSparse || a.dense_dims == b.dense_dims) &&
         a.model.prob_hit == b.model.prob_hit && a.model.prob_miss == b.model.prob_miss &&
         a.model.clamp_min == b.model.clamp_min && a.model.clamp_max == b.model.clamp_max &&
         a.model.occupied_threshold == b.model.occupied_threshold;
}

}  // namespace

void InstanceMap::save(const std::string& path) const {
  if (path.empty()) fail(ErrorCode::kInvalidArgument, "save: path is empty");
  const std::vector<unsigned char> bytes = detail::out_of_memory_as_error(
      "InstanceMap::save (nothing was written)", [&] { return instance_file_bytes(*impl_); });
  detail::write_file_atomically(path, bytes.data(), bytes.size(), "InstanceMap::save");
}

/// Where a load reads an instance map file from: bytes in memory (the whole file, its checksum
/// checked before anything is parsed) or a file read piece by piece (a grid's bytes only after
/// its length was checked against its cap, so a file of any size costs no more memory than the
/// map it holds; the checksum accumulated and checked at the end).
class InstanceMap::Source {
 public:
  virtual ~Source() = default;
  /// The next n bytes (valid until the next call); kParseError naming `what` when the file ends
  /// (before its checksum) first.
  virtual const unsigned char* take(std::uint64_t n, const std::string& what) = 0;
  /// Bytes left before the checksum.
  virtual std::uint64_t left() const = 0;
  /// After the last part: kParseError unless the checksum matches.
  virtual void finish() = 0;
};

namespace {

class MemorySource final : public InstanceMap::Source {
 public:
  MemorySource(const unsigned char* b, std::size_t size) : b_(b), end_(size - 4) {}
  const unsigned char* take(std::uint64_t n, const std::string& what) override {
    if (n > end_ - at_) instance_parse_fail("truncated in " + what);
    const unsigned char* p = b_ + at_;
    at_ += n;
    return p;
  }
  std::uint64_t left() const override { return end_ - at_; }
  void finish() override {}  // (checked before parsing)

 private:
  const unsigned char* b_;
  std::uint64_t at_ = 0, end_;
};

class FileSource final : public InstanceMap::Source {
 public:
  explicit FileSource(const std::string& path) : file_(path, "InstanceMap::load") {
    if (file_.size() < kInstanceHeader + 4)
      instance_parse_fail("too short (" + str(file_.size()) + " bytes) to hold a header");
    left_ = file_.size() - 4;
  }
  const unsigned char* take(std::uint64_t n, const std::string& what) override {
    if (n > left_) instance_parse_fail("truncated in " + what);
    // (a large grid's buffer is given back before the small reads that follow it)
    if (buf_.capacity() > 2 * n + 4096) std::vector<unsigned char>().swap(buf_);
    buf_.resize(static_cast<std::size_t>(n));
    file_.read(buf_.data(), buf_.size());
    crc_ = detail::crc32(buf_.data(), buf_.size(), crc_);
    left_ -= n;
    return buf_.data();
  }
  std::uint64_t left() const override { return left_; }
  void finish() override {
    unsigned char c[4];
    file_.read(c, 4);
    if (detail::get_bytes<std::uint32_t>(c, 0) != crc_)
      instance_parse_fail("checksum mismatch (corrupt or truncated)");
  }

 private:
  detail::ReadableFile file_;  // (its size from the open file: see ReadableFile)
  std::uint64_t left_ = 0;
  std::uint32_t crc_ = 0;
  std::vector<unsigned char> buf_;
};

/// Magic, version and header size of the first kInstanceHeader bytes.
void check_instance_magic(const unsigned char* h) {
  if (std::memcmp(h, kInstanceMagic, 8) != 0)
    instance_parse_fail("not a pilekit instance map file (bad magic)");
  const std::uint32_t version = detail::get_bytes<std::uint32_t>(h, 8);
  if (version != kInstanceVersion) instance_parse_fail("unsupported version " + str(version));
  if (detail::get_bytes<std::uint32_t>(h, 12) != kInstanceHeader)
    instance_parse_fail("bad header size");
}

/// One embedded grid (its u64 length, then its file), loaded under `cap` (the loader's argument
/// `cap_name`): a length beyond any grid within the cap is refused before its bytes are read;
/// the grid's parse errors become the instance map file's, naming the grid.
OccupancyMap load_grid(InstanceMap::Source& src, std::uint64_t cap, const std::string& name,
                       const char* cap_name) {
  const std::uint64_t n = detail::get_bytes<std::uint64_t>(src.take(8, name), 0);
  if (n > src.left()) instance_parse_fail(name + " runs past the end of the file");
  if (n > detail::occupancy_file_bound(cap))
    fail(ErrorCode::kResourceLimit, name + " has " + str(n) + " bytes: more than any grid within " +
                                        cap_name + " = " + str(cap) + " can need");
  const unsigned char* p = src.take(n, name);
  try {
    return OccupancyMap::load_from_memory(p, static_cast<std::size_t>(n), Device::cpu(), cap);
  } catch (const Error& e) {
    if (e.code() == ErrorCode::kParseError) instance_parse_fail(name + ": " + e.message());
    fail(e.code(), name + " (" + cap_name + " = " + str(cap) + "): " + e.message());
  }
}

}  // namespace

InstanceMap::InstanceMap(std::unique_ptr<Impl> impl, FromParts) : impl_(std::move(impl)) {}

InstanceMap InstanceMap::load_parts(Source& src, Device device, std::uint64_t background_cap,
                                    std::uint64_t instance_cap) {
  if (instance_cap < kOccMinSparseCapBytes)
    fail(ErrorCode::kInvalidArgument, "load: instance_memory_cap_bytes = " + str(instance_cap) +
                                          " holds no block of an instance grid (it needs at "
                                          "least " +
                                          str(kOccMinSparseCapBytes) + " bytes)");
  detail::check_device_usable(Op::kInstanceFusion, device, "device");
  return detail::out_of_memory_as_error("InstanceMap::load", [&] {
    const unsigned char* h = src.take(kInstanceHeader, "the header");
    check_instance_magic(h);
    InstanceMapConfig c;
    c.instance_voxel_size = detail::get_bytes<double>(h, 16);
    c.iou_threshold = detail::get_bytes<double>(h, 24);
    c.coverage_threshold = detail::get_bytes<double>(h, 32);
    c.max_range = detail::get_bytes<double>(h, 40);
    c.render_depth_factor = detail::get_bytes<double>(h, 48);
    c.render_invalid_range = detail::get_bytes<double>(h, 56);
    c.uncertain_label = detail::get_bytes<std::int32_t>(h, 64);
    const std::uint32_t match = detail::get_bytes<std::uint32_t>(h, 68);
    if (match > 1) instance_parse_fail("bad match_class");
    c.match_class = match == 1;
    c.pixel_stride = detail::get_bytes<std::int32_t>(h, 72);
    const std::uint64_t count = detail::get_bytes<std::uint64_t>(h, 80);
    for (std::size_t i = 76; i < kInstanceHeader; ++i)
      if ((i < 80 || i >= 88) && h[i] != 0) instance_parse_fail("non-zero header padding");
    c.instance_memory_cap_bytes = instance_cap;
    // The header's own fields first (with the default background), before the background is
    // read: a bad threshold costs no allocation.
    try {
      check_instance_config(c);
    } catch (const Error& e) {
      instance_parse_fail("inconsistent header: " + e.message());
    }
    // (each instance takes at least 148 bytes: class, padding, length and an empty grid)
    if (count > src.left() / 148)
      instance_parse_fail("instance count " + str(count) + " is more than the file can hold");
    OccupancyMap background =
        load_grid(src, background_cap, "the background grid", "background_memory_cap_bytes");
    c.background = background.config();
    try {
      check_instance_config(c);
    } catch (const Error& e) {
      instance_parse_fail("inconsistent header: " + e.message());
    }
    const OccupancyMapConfig grid_cfg = instance_grid_config(c);
    auto impl = std::make_unique<Impl>(c, device, std::move(background));
    for (std::uint64_t i = 0; i < count; ++i) {
      const std::string name = "instance " + str(i);
      const unsigned char* r = src.take(8, name);
      const std::int32_t class_id = detail::get_bytes<std::int32_t>(r, 0);
      if (detail::get_bytes<std::uint32_t>(r, 4) != 0)
        instance_parse_fail(name + ": non-zero padding");
      OccupancyMap g = load_grid(src, instance_cap, name, "instance_memory_cap_bytes");
      if (!same_grid_geometry(g.config(), grid_cfg))
        instance_parse_fail(name +
                            "'s grid is not the configuration's (block-sparse, the "
                            "background's origin and sensor model, instance_voxel_size)");
      impl->instances.push_back(std::move(g));
      impl->classes.push_back(class_id);
    }
    if (src.left() != 0) instance_parse_fail("bytes after the last instance");
    src.finish();
    return InstanceMap(std::move(impl), FromParts{});
  });
}

InstanceMap InstanceMap::load(const std::string& path, Device device, std::uint64_t background_cap,
                              std::uint64_t instance_cap) {
  FileSource src(path);
  return load_parts(src, device, background_cap, instance_cap);
}

InstanceMap InstanceMap::load_from_memory(const void* data, std::size_t size, Device device,
                                          std::uint64_t background_cap,
                                          std::uint64_t instance_cap) {
  if (data == nullptr && size > 0) fail(ErrorCode::kNullPointer, "load_from_memory: data is null");
  const unsigned char* b = static_cast<const unsigned char*>(data);
  if (size < kInstanceHeader + 4)
    instance_parse_fail("too short (" + str(size) + " bytes) to hold a header");
  check_instance_magic(b);
  if (detail::crc32(b, size - 4) != detail::get_bytes<std::uint32_t>(b, size - 4))
    instance_parse_fail("checksum mismatch (corrupt or truncated)");
  MemorySource src(b, size);
  return load_parts(src, device, background_cap, instance_cap);
}

}  // namespace pilekit
