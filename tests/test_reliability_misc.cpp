// Reliability of the fusion, kinematics and object-model families (issue 8), beyond
// test_reliability_fusion / _kinematics: bad-input matrices for TsdfVolume (config, integrate,
// deintegrate, clear_box, voxel, raycast, save/load), OccupancyMap (config, both update modes,
// key_of, export), InstanceMap (integrate, render_mask, surrounding_grids, ids), KinematicChain
// and IkSolver construction, model points, ICP and the pose metrics; each row with its ErrorCode
// and a digest of every involved object before and after. Then concurrent const queries and
// independent objects on different threads for each type of docs/reliability.md, and one
// oversized request per family refused before allocating.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <fstream>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "pilekit/heightmap.hpp"
#include "pilekit/instance_map.hpp"
#include "pilekit/kinematics.hpp"
#include "pilekit/occupancy.hpp"
#include "pilekit/pose_refinement.hpp"
#include "pilekit/tsdf.hpp"
#include "support/bad_input_matrix.hpp"
#include "support/data.hpp"
#include "support/digest.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;
using testdata::BadInputRow;
using testdata::Digest;
using testdata::expect_bad_input_matrix;

namespace {

const Device kCuda = Device::cuda(0);

// A small synthetic tabletop (six boxes), depth in metres, with an instance mask.
const testdata::SyntheticScene& scene() {
  static const testdata::SyntheticScene s =
      testdata::make_synthetic_scene(5, 120, 160, Eigen::Vector3d(0.05, -0.12, 0.75));
  return s;
}

std::string temp_path(const std::string& name) {
  return testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_reliability_misc_" + name;
}

std::vector<std::uint8_t> read_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::vector<std::uint8_t>(std::istreambuf_iterator<char>(f), {});
}

// The whole content of a volume: what save() writes (header, every allocated voxel with colour
// and label, CRC). Cheaper than querying every voxel after every row of a matrix.
std::vector<std::uint8_t> saved_bytes(const pilekit::TsdfVolume& v, const std::string& name) {
  const std::string p = temp_path(name);
  v.save(p);
  std::vector<std::uint8_t> b = read_bytes(p);
  std::remove(p.c_str());
  return b;
}

// ---- TSDF ---------------------------------------------------------------------------------------

TsdfConfig small_tsdf(TsdfStorage storage) {
  TsdfConfig c;
  c.storage = storage;
  c.voxel_size = 0.02;
  c.truncation = 0.06;
  c.origin = Eigen::Vector3d(-0.32, -0.32, -0.08);
  c.dims = {32, 32, 16};
  return c;
}

// Every voxel of the small box, all fields, through the public voxel() query; with
// `observed_only`, voxels of weight 0 count as absent (save() keeps only the blocks with an
// observed voxel, so a loaded copy may hold fewer blocks of unobserved voxels).
std::uint64_t tsdf_digest(const TsdfVolume& v, bool observed_only = true) {
  Digest d;
  d.pod(observed_only ? std::int64_t{0} : v.block_count());
  for (int x = 0; x < 32; ++x)
    for (int y = 0; y < 32; ++y)
      for (int z = 0; z < 16; ++z) {
        TsdfVoxelValue val;
        const bool has =
            v.voxel(Eigen::Vector3i(x, y, z), &val) && (!observed_only || val.weight > 0);
        d.pod(has);
        if (has)
          d.pod(val.tsdf)
              .pod(val.weight)
              .pod(val.r)
              .pod(val.g)
              .pod(val.b)
              .pod(val.label)
              .pod(val.confidence);
      }
  return d.value();
}

struct TsdfInputs {
  std::vector<std::uint8_t> color;
  std::vector<std::uint16_t> labels, depth_mm;
  TsdfFrame frame() const {
    const auto& s = scene();
    TsdfFrame f;
    f.depth = DepthImage(s.depth_f32());
    f.color =
        TensorView<const std::uint8_t, 3>(color.data(), {s.rows, s.cols, 3}, {s.cols * 3, 3, 1});
    f.labels = image_view(labels.data(), s.rows, s.cols);
    f.intrinsics = s.K;
    f.T_W_C = s.T_W_C;
    return f;
  }
};

TsdfInputs tsdf_inputs() {
  const auto& s = scene();
  TsdfInputs in;
  in.color.resize(static_cast<std::size_t>(s.rows) * s.cols * 3);
  for (std::size_t i = 0; i < in.color.size(); ++i) in.color[i] = static_cast<std::uint8_t>(i * 7);
  in.labels.resize(static_cast<std::size_t>(s.rows) * s.cols);
  for (std::size_t i = 0; i < in.labels.size(); ++i) in.labels[i] = s.mask[i] ? 2 : 1;
  in.depth_mm = s.depth_mm;
  return in;
}

// ---- occupancy and instances
// ---------------------------------------------------------------------

std::uint64_t occupancy_digest(const OccupancyMap& m) {
  Digest d;
  d.pod(m.block_count());
  for (const OccupancyVoxel& v : m.observed_voxels()) d.pod(v.key).pod(v.log_odds);
  return d.value();
}

std::uint64_t instance_digest(const InstanceMap& m) {
  Digest d;
  d.pod(occupancy_digest(m.background())).pod(m.instance_count());
  for (int i = 0; i < m.instance_count(); ++i)
    d.pod(m.class_of(i)).pod(occupancy_digest(m.instance(i)));
  return d.value();
}

struct InstanceInputs {
  std::vector<std::int32_t> labels;
  InstanceFrame frame() const { return testdata::instance_frame(scene(), labels); }
};

InstanceInputs instance_inputs() {
  InstanceInputs in;
  for (std::uint8_t m : scene().mask) in.labels.push_back(m ? 1 : 0);
  return in;
}

// 2 cm voxels: coarse, so that the digests taken after every matrix row stay cheap under ASan.
InstanceMapConfig instance_config() {
  InstanceMapConfig c;
  c.background.voxel_size = 0.02;
  return c;
}

// ---- kinematics ---------------------------------------------------------------------------------

Digest chain_digest(const KinematicChain& c) {
  Digest d;
  d.str(c.base_link()).str(c.tip_link()).pod(c.dof());
  for (int j = 0; j < c.dof(); ++j) d.pod(c.lower()[j]).pod(c.upper()[j]);
  d.bytes(c.tool().matrix().data(), sizeof(double) * 16);
  return d;
}

// ---- model points ---------------------------------------------------------------------------

// A closed 10 cm cube: 8 vertices, 12 triangles, outward winding.
void cube(std::vector<float>& v, std::vector<std::int32_t>& f) {
  v.clear();
  for (int i = 0; i < 8; ++i)
    for (int a = 0; a < 3; ++a) v.push_back(((i >> a) & 1) ? 0.05f : -0.05f);
  f = {0, 2, 1, 1, 2, 3, 4, 5, 6, 5, 7, 6, 0, 1, 4, 1, 5, 4,
       2, 6, 3, 3, 6, 7, 0, 4, 2, 2, 4, 6, 1, 3, 5, 3, 7, 5};
}

}  // namespace

// =============================================================================================
// Bad-input matrices
// =============================================================================================

TEST(ReliabilityTsdf, BadInputMatrixLeavesEveryVoxelAndFileUnchanged) {
  const auto& s = scene();
  const TsdfInputs in = tsdf_inputs();
  TsdfConfig cfg = small_tsdf(TsdfStorage::kDense);
  cfg.with_color = true;
  cfg.with_labels = true;
  cfg.num_labels = 3;
  TsdfVolume v(cfg);
  v.integrate(in.frame());
  TsdfVolume plain(small_tsdf(TsdfStorage::kDense));  // no colour, no labels
  TsdfFrame pf = in.frame();
  pf.color = {};
  pf.labels = {};
  plain.integrate(pf);
  ASSERT_GT(plain.block_count(), 0);
  const std::string path = temp_path("volume.pktsdf");
  v.save(path);
  const std::vector<std::uint8_t> file = read_bytes(path);
  std::vector<std::uint16_t> bad_labels = in.labels;
  bad_labels[500] = 3;  // == num_labels
  std::vector<std::uint8_t> corrupt = file;
  corrupt[corrupt.size() / 2] ^= 0x5A;
  auto frame_with = [&](std::function<void(TsdfFrame&)> edit) {
    TsdfFrame f = in.frame();
    edit(f);
    return f;
  };
  auto integrate_row = [&](std::string what, ErrorCode code, std::string needle,
                           std::function<void(TsdfFrame&)> edit) {
    const TsdfFrame f = frame_with(edit);
    return BadInputRow{std::move(what), code, std::move(needle), [&v, f] { v.integrate(f); }};
  };
  Transform nan_pose = s.T_W_C, far_pose = s.T_W_C, scaled = s.T_W_C;
  nan_pose(0, 3) = NAN;
  far_pose.translation().x() = 2e6;
  scaled.linear() *= 1.1;
  std::vector<BadInputRow> rows = {
      integrate_row("no depth", ErrorCode::kNullPointer, "frame.depth",
                    [](TsdfFrame& f) { f.depth = DepthImage(); }),
      integrate_row(
          "two depth images", ErrorCode::kInvalidArgument, "frame.depth",
          [&](TsdfFrame& f) { f.depth.u16 = image_view(in.depth_mm.data(), s.rows, s.cols); }),
      integrate_row("depth_scale 0", ErrorCode::kInvalidArgument, "depth_scale",
                    [&](TsdfFrame& f) {
                      f.depth = DepthImage(image_view(in.depth_mm.data(), s.rows, s.cols), 0.0);
                    }),
      integrate_row("depth columns strided", ErrorCode::kBadStride, "frame.depth",
                    [&](TsdfFrame& f) {
                      f.depth = DepthImage(ImageView<const float>(
                          s.depth_m.data(), {s.rows, s.cols / 2}, {s.cols, 2}));
                      f.color = {};
                      f.labels = {};
                    }),
      integrate_row("depth on another device", ErrorCode::kDeviceMismatch, "frame.depth",
                    [](TsdfFrame& f) { f.depth.f32.device = Device::cuda(0); }),
      integrate_row("colour of another size", ErrorCode::kShapeMismatch, "frame.color",
                    [&](TsdfFrame& f) { f.color.shape[1] -= 1; }),
      integrate_row("labels of another size", ErrorCode::kShapeMismatch, "frame.labels",
                    [&](TsdfFrame& f) { f.labels.shape[0] -= 1; }),
      integrate_row(
          "label == num_labels", ErrorCode::kInvalidArgument, "frame.labels",
          [&](TsdfFrame& f) { f.labels = image_view(bad_labels.data(), s.rows, s.cols); }),
      integrate_row("fx 0", ErrorCode::kInvalidArgument, "frame.intrinsics.fx",
                    [](TsdfFrame& f) { f.intrinsics.fx = 0; }),
      integrate_row("fy 1e9", ErrorCode::kInvalidArgument, "frame.intrinsics.fx/fy",
                    [](TsdfFrame& f) { f.intrinsics.fy = 1e9; }),
      integrate_row("cx NaN", ErrorCode::kInvalidArgument, "frame.intrinsics.cx",
                    [](TsdfFrame& f) { f.intrinsics.cx = NAN; }),
      integrate_row("NaN pose", ErrorCode::kInvalidArgument, "frame.T_W_C",
                    [&](TsdfFrame& f) { f.T_W_C = nan_pose; }),
      integrate_row("pose 2e6 m away", ErrorCode::kInvalidArgument, "frame.T_W_C",
                    [&](TsdfFrame& f) { f.T_W_C = far_pose; }),
      integrate_row("scaled pose", ErrorCode::kInvalidArgument, "frame.T_W_C",
                    [&](TsdfFrame& f) { f.T_W_C = scaled; }),
      {"deintegrate NaN pose", ErrorCode::kInvalidArgument, "frame.T_W_C",
       [&] { v.deintegrate(frame_with([&](TsdfFrame& f) { f.T_W_C = nan_pose; })); }},
      {"colour to a volume without colour", ErrorCode::kInvalidArgument, "with_color",
       [&] {
         TsdfFrame f = pf;
         f.color = in.frame().color;
         plain.integrate(f);
       }},
      {"labels to a volume without labels", ErrorCode::kInvalidArgument, "with_labels",
       [&] {
         TsdfFrame f = pf;
         f.labels = in.frame().labels;
         plain.deintegrate(f);
       }},
      {"clear_box lo > hi", ErrorCode::kInvalidArgument, "lo <= hi",
       [&] { v.clear_box(Eigen::Vector3d(0, 0.1, 0), Eigen::Vector3d(0.1, 0, 0.1)); }},
      {"clear_box inf", ErrorCode::kInvalidArgument, "finite",
       [&] { plain.clear_box(Eigen::Vector3d(-INFINITY, 0, 0), Eigen::Vector3d(1, 1, 1)); }},
      {"voxel into null", ErrorCode::kNullPointer, "out",
       [&] { v.voxel(Eigen::Vector3i(1, 2, 3), nullptr); }},
      {"raycast 0 rows", ErrorCode::kInvalidArgument, "rows",
       [&] { v.raycast(s.K, s.T_W_C, 0, 10); }},
      {"raycast 70000 cols", ErrorCode::kInvalidArgument, "cols",
       [&] { v.raycast(s.K, s.T_W_C, 10, 70000); }},
      {"raycast min >= max depth", ErrorCode::kInvalidArgument, "min_depth",
       [&] { v.raycast(s.K, s.T_W_C, 10, 10, 2.0, 1.0); }},
      {"raycast NaN pose", ErrorCode::kInvalidArgument, "T_W_C",
       [&] { v.raycast(s.K, nan_pose, 10, 10); }},
      {"raycast fy -1", ErrorCode::kInvalidArgument, "intrinsics.fy",
       [&] {
         v.raycast({500, -1, 80, 60}, s.T_W_C, 10, 10);
       }},
      {"raycast 65535 x 65535", ErrorCode::kResourceLimit, "2^26",
       [&] { plain.raycast(s.K, s.T_W_C, 65535, 65535); }},
      {"save into a missing folder", ErrorCode::kIoError, "/nonexistent/",
       [&] { v.save("/nonexistent/dir/volume.pktsdf"); }},
      {"load a missing file", ErrorCode::kIoError, "no_such",
       [&] { TsdfVolume::load("/no_such"); }},
      {"load corrupt bytes", ErrorCode::kParseError, "checksum",
       [&] { TsdfVolume::load_from_memory(corrupt.data(), corrupt.size()); }},
      {"load truncated bytes", ErrorCode::kParseError, "TSDF volume file",
       [&] { TsdfVolume::load_from_memory(file.data(), file.size() - 9); }},
      {"load null bytes", ErrorCode::kNullPointer, "null",
       [&] { TsdfVolume::load_from_memory(nullptr, 100); }},
      {"load above the memory cap", ErrorCode::kResourceLimit, "memory_cap_bytes",
       [&] { TsdfVolume::load_from_memory(file.data(), file.size(), Device::cpu(), 4096); }},
  };
  // Configurations.
  auto config_row = [](std::string what, ErrorCode code, std::string needle,
                       std::function<void(TsdfConfig&)> edit) {
    TsdfConfig c = small_tsdf(TsdfStorage::kDense);
    edit(c);
    return BadInputRow{std::move(what), code, std::move(needle), [c] { TsdfVolume t(c); }};
  };
  for (BadInputRow r : {
           config_row("voxel_size 0", ErrorCode::kInvalidArgument, "config.voxel_size",
                      [](TsdfConfig& c) { c.voxel_size = 0; }),
           config_row("truncation NaN", ErrorCode::kInvalidArgument, "config.truncation",
                      [](TsdfConfig& c) { c.truncation = NAN; }),
           config_row("truncation of 1025 voxels", ErrorCode::kInvalidArgument,
                      "config.truncation must be at most 1024 voxel sizes",
                      [](TsdfConfig& c) { c.truncation = 1025 * c.voxel_size; }),
           config_row("max_weight 0.5", ErrorCode::kInvalidArgument, "config.max_weight",
                      [](TsdfConfig& c) { c.max_weight = 0.5; }),
           config_row("origin inf", ErrorCode::kInvalidArgument, "config.origin",
                      [](TsdfConfig& c) { c.origin.z() = INFINITY; }),
           config_row("labels without a count", ErrorCode::kInvalidArgument, "config.num_labels",
                      [](TsdfConfig& c) { c.with_labels = true; }),
           config_row("dims[1] 0", ErrorCode::kInvalidArgument, "config.dims[1]",
                      [](TsdfConfig& c) { c.dims[1] = 0; }),
           config_row("dense above the cap", ErrorCode::kResourceLimit, "memory_cap_bytes",
                      [](TsdfConfig& c) { c.memory_cap_bytes = 1000; }),
           config_row("cap 0", ErrorCode::kInvalidArgument, "config.memory_cap_bytes",
                      [](TsdfConfig& c) { c.memory_cap_bytes = 0; }),
           config_row("min_depth -1", ErrorCode::kInvalidArgument, "config.min_depth",
                      [](TsdfConfig& c) { c.min_depth = -1; }),
           config_row("max_depth <= min_depth", ErrorCode::kInvalidArgument, "config.max_depth",
                      [](TsdfConfig& c) {
                        c.min_depth = 2;
                        c.max_depth = 1;
                      }),
           config_row("storage out of range", ErrorCode::kInvalidArgument, "config.storage",
                      [](TsdfConfig& c) { c.storage = static_cast<TsdfStorage>(5); }),
           config_row("sdf_mode out of range", ErrorCode::kInvalidArgument, "config.sdf_mode",
                      [](TsdfConfig& c) { c.sdf_mode = static_cast<SdfMode>(9); }),
       })
    rows.push_back(r);
  if (cuda_device_count() == 0)
    rows.push_back(config_row("on an absent GPU", ErrorCode::kDeviceUnavailable, "config.device",
                              [](TsdfConfig& c) { c.device = Device::cuda(0); }));
  auto state = [&] {
    // Both volumes are dense boxes: the digest of every voxel covers all their state.
    return Digest()
        .pod(v.memory_bytes())
        .pod(plain.memory_bytes())
        .pod(tsdf_digest(v, false))
        .pod(tsdf_digest(plain, false))
        .vec(read_bytes(path))
        .value();
  };
  EXPECT_GE(expect_bad_input_matrix(rows, state), 44);
  EXPECT_EQ(saved_bytes(v, "after.pktsdf"), file);  // what save() writes is unchanged too
  const std::uint64_t before = state();
  v.integrate(in.frame());  // control: an accepted call changes the digest
  EXPECT_NE(state(), before);
  std::remove(path.c_str());
}

TEST(ReliabilityOccupancy, BadInputMatrixLeavesEveryVoxelUnchanged) {
  const auto& s = scene();
  OccupancyMapConfig cfg;
  cfg.voxel_size = 0.04;
  OccupancyMap map(cfg);
  map.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C);
  OccupancyMapConfig dcfg = cfg;
  dcfg.storage = OccupancyStorage::kDense;
  dcfg.voxel_size = 0.04;
  dcfg.origin = Eigen::Vector3d(-0.64, -0.64, -0.16);
  dcfg.dense_dims = Eigen::Vector3i(32, 32, 16);
  OccupancyMap dense(dcfg);
  OccupancyUpdateOptions proj;
  proj.mode = OccupancyUpdateMode::kProjective;
  dense.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C, proj);
  ASSERT_GT(map.observed_voxels().size(), 100u);
  ASSERT_GT(dense.observed_voxels().size(), 100u);
  const std::vector<float> pts = {0.1f, 0.0f, 0.05f, 0.0f, 0.1f, 0.05f, -0.1f, 0.0f, 0.02f};
  Transform nan_pose = s.T_W_C, scaled = s.T_W_C;
  nan_pose(2, 3) = NAN;
  scaled.linear() *= 0.5;
  const DepthImage depth(s.depth_f32());
  DepthImage both = depth;
  both.u16 = s.depth_u16();
  const DepthImage zero_scale(s.depth_u16(), 0.0);
  OccupancyUpdateOptions stride0, range_nan, band_inf;
  stride0.pixel_stride = 0;
  range_nan.max_range = NAN;
  band_inf.projective_band = INFINITY;
  OccupancyMapConfig off_grid = cfg;
  off_grid.origin = Eigen::Vector3d(0.001, 0, 0);
  OccupancyMap off(off_grid);
  const std::string bt = temp_path("map.bt");
  auto config_row = [&](std::string what, ErrorCode code, std::string needle,
                        std::function<void(OccupancyMapConfig&)> edit, Device d = Device::cpu()) {
    OccupancyMapConfig c = dcfg;
    edit(c);
    return BadInputRow{std::move(what), code, std::move(needle), [c, d] { OccupancyMap m(c, d); }};
  };
  std::vector<BadInputRow> rows = {
      {"points n x 2", ErrorCode::kShapeMismatch, "points_W",
       [&] {
         map.insert_points(PointsView<const float>(pts.data(), {3, 2}, {3, 1}),
                           Eigen::Vector3d::Zero());
       }},
      {"points missing", ErrorCode::kNullPointer, "points_W",
       [&] { map.insert_points({}, Eigen::Vector3d::Zero()); }},
      {"points rows overlap", ErrorCode::kBadStride, "points_W",
       [&] {
         map.insert_points(PointsView<const float>(pts.data(), {2, 3}, {2, 1}),
                           Eigen::Vector3d::Zero());
       }},
      {"points on another device", ErrorCode::kDeviceMismatch, "points_W",
       [&] {
         dense.insert_points(PointsView<const float>(pts.data(), {3, 3}, {3, 1}, kCuda),
                             Eigen::Vector3d::Zero());
       }},
      {"sensor origin NaN", ErrorCode::kInvalidArgument, "sensor_origin_W",
       [&] { map.insert_points(points_view(pts.data(), 3), Eigen::Vector3d(0, NAN, 0)); }},
      {"projective from points", ErrorCode::kInvalidArgument, "kProjective",
       [&] { dense.insert_points(points_view(pts.data(), 3), Eigen::Vector3d::Zero(), proj); }},
      {"pixel_stride 0", ErrorCode::kInvalidArgument, "options.pixel_stride",
       [&] { map.insert_depth(depth, s.K, s.T_W_C, stride0); }},
      {"max_range NaN", ErrorCode::kInvalidArgument, "options.max_range",
       [&] { map.insert_points(points_view(pts.data(), 3), Eigen::Vector3d::Zero(), range_nan); }},
      {"projective_band inf", ErrorCode::kInvalidArgument, "options.projective_band",
       [&] { dense.insert_depth(depth, s.K, s.T_W_C, band_inf); }},
      {"two depth images", ErrorCode::kInvalidArgument, "depth",
       [&] { map.insert_depth(both, s.K, s.T_W_C); }},
      {"no depth image", ErrorCode::kInvalidArgument, "depth",
       [&] { dense.insert_depth(DepthImage(), s.K, s.T_W_C, proj); }},
      {"depth_scale 0", ErrorCode::kInvalidArgument, "depth.depth_scale",
       [&] { map.insert_depth(zero_scale, s.K, s.T_W_C); }},
      {"intrinsics fx NaN", ErrorCode::kInvalidArgument, "intrinsics.fx",
       [&] {
         dense.insert_depth(depth, {NAN, 500, 80, 60}, s.T_W_C, proj);
       }},
      {"NaN pose", ErrorCode::kInvalidArgument, "T_W_C",
       [&] { map.insert_depth(depth, s.K, nan_pose); }},
      {"scaled pose", ErrorCode::kInvalidArgument, "T_W_C",
       [&] { dense.insert_depth(depth, s.K, scaled, proj); }},
      {"key_of NaN", ErrorCode::kInvalidArgument, "key_of",
       [&] { map.key_of(Eigen::Vector3d(NAN, 0, 0)); }},
      {"key_of 1e30", ErrorCode::kInvalidArgument, "key_of",
       [&] { dense.state(Eigen::Vector3d(0, 1e30, 0)); }},
      {"key_of beyond the key range", ErrorCode::kInvalidArgument, "key range",
       [&] { map.key_of(Eigen::Vector3d(0, 0, -1e5)); }},
      {"export with an empty path",
       OccupancyMap::octomap_export_available() ? ErrorCode::kInvalidArgument
                                                : ErrorCode::kUnsupported,
       OccupancyMap::octomap_export_available() ? "path" : "liboctomap",
       [&] { map.save_octomap_bt(""); }},
      {"export off OctoMap's grid",
       OccupancyMap::octomap_export_available() ? ErrorCode::kInvalidArgument
                                                : ErrorCode::kUnsupported,
       OccupancyMap::octomap_export_available() ? "origin" : "liboctomap",
       [&] { off.save_octomap_bt(bt); }},
      config_row("voxel_size -1", ErrorCode::kInvalidArgument, "config.voxel_size",
                 [](OccupancyMapConfig& c) { c.voxel_size = -1; }),
      config_row("prob_hit 1", ErrorCode::kInvalidArgument, "config.model.prob_hit",
                 [](OccupancyMapConfig& c) { c.model.prob_hit = 1.0; }),
      config_row("clamps crossed", ErrorCode::kInvalidArgument, "config.model.clamp_min",
                 [](OccupancyMapConfig& c) {
                   c.model.clamp_min = 0.9;
                   c.model.clamp_max = 0.8;
                 }),
      config_row("dense_dims 0", ErrorCode::kInvalidArgument, "config.dense_dims[2]",
                 [](OccupancyMapConfig& c) { c.dense_dims.z() = 0; }),
      config_row("dense beyond the key range", ErrorCode::kInvalidArgument, "key",
                 [](OccupancyMapConfig& c) { c.origin.x() = 1e5; }),
      config_row("dense above the cap", ErrorCode::kResourceLimit, "memory_cap_bytes",
                 [](OccupancyMapConfig& c) { c.memory_cap_bytes = 1000; }),
  };
  if (cuda_device_count() == 0)
    rows.push_back(config_row(
        "on an absent GPU", ErrorCode::kDeviceUnavailable, "device", [](OccupancyMapConfig&) {},
        kCuda));
  auto state = [&] {
    return Digest()
        .pod(occupancy_digest(map))
        .pod(occupancy_digest(dense))
        .pod(occupancy_digest(off))
        .pod(std::ifstream(bt).good())
        .value();
  };
  EXPECT_GE(expect_bad_input_matrix(rows, state), 26);
  const std::uint64_t before = state();
  dense.insert_points(points_view(pts.data(), 3), Eigen::Vector3d(0, 0, 0.5));  // control
  EXPECT_NE(state(), before);
}

TEST(ReliabilityInstanceMap, BadInputMatrixLeavesEveryGridUnchanged) {
  const auto& s = scene();
  const InstanceInputs in = instance_inputs();
  InstanceMap map(instance_config());
  map.integrate(in.frame());
  ASSERT_EQ(map.instance_count(), 1);
  std::vector<std::int32_t> beyond = in.labels, negative = in.labels;
  beyond[321] = 2;
  negative[321] = -5;
  auto frame_row = [&](std::string what, ErrorCode code, std::string needle,
                       std::function<void(InstanceFrame&)> edit) {
    InstanceFrame f = in.frame();
    edit(f);
    return BadInputRow{std::move(what), code, std::move(needle), [&map, f] { map.integrate(f); }};
  };
  InstanceMapConfig uncertain = instance_config();
  uncertain.uncertain_label = 1;  // collides with mask 1 of a frame with one label
  InstanceMap collide(uncertain);
  const DepthImage depth(s.depth_f32());
  SurroundingGridOptions g0, g257, thr1, ground_nan;
  g0.grid_size = 0;
  g257.grid_size = 257;
  thr1.other_threshold = 1.0;
  ground_nan.ground_z = NAN;
  auto config_row = [](std::string what, ErrorCode code, std::string needle,
                       std::function<void(InstanceMapConfig&)> edit) {
    InstanceMapConfig c = instance_config();
    edit(c);
    return BadInputRow{std::move(what), code, std::move(needle), [c] { InstanceMap m(c); }};
  };
  std::vector<BadInputRow> rows = {
      frame_row("labels missing", ErrorCode::kNullPointer, "frame.labels",
                [](InstanceFrame& f) { f.labels = {}; }),
      frame_row("labels of another size", ErrorCode::kShapeMismatch, "frame.labels",
                [](InstanceFrame& f) { f.labels.shape[1] -= 1; }),
      frame_row("labels on another device", ErrorCode::kDeviceMismatch, "frame.labels",
                [](InstanceFrame& f) { f.labels.device = Device::cuda(0); }),
      frame_row("label beyond class_ids", ErrorCode::kInvalidArgument, "beyond the declared count",
                [&](InstanceFrame& f) { f.labels = image_view(beyond.data(), s.rows, s.cols); }),
      frame_row("negative label", ErrorCode::kInvalidArgument, "frame.labels",
                [&](InstanceFrame& f) { f.labels = image_view(negative.data(), s.rows, s.cols); }),
      frame_row("no depth", ErrorCode::kInvalidArgument, "frame.depth",
                [](InstanceFrame& f) { f.depth = DepthImage(); }),
      frame_row("fx 0", ErrorCode::kInvalidArgument, "frame.intrinsics.fx",
                [](InstanceFrame& f) { f.intrinsics.fx = 0; }),
      frame_row("NaN pose", ErrorCode::kInvalidArgument, "frame.T_W_C",
                [](InstanceFrame& f) { f.T_W_C(1, 1) = NAN; }),
      frame_row("70000 labels", ErrorCode::kResourceLimit, "frame.class_ids",
                [](InstanceFrame& f) { f.class_ids.assign(70000, 1); }),
      {"uncertain label collides", ErrorCode::kInvalidArgument, "uncertain_label",
       [&] { collide.integrate(in.frame()); }},
      {"render unknown id", ErrorCode::kInvalidArgument, "id 1",
       [&] { map.render_mask(1, depth, s.K, s.T_W_C); }},
      {"render no depth", ErrorCode::kInvalidArgument, "depth",
       [&] { map.render_mask(0, DepthImage(), s.K, s.T_W_C); }},
      {"render scaled pose", ErrorCode::kInvalidArgument, "T_W_C",
       [&] {
         Transform T = s.T_W_C;
         T.linear() *= 3;
         map.render_mask(0, depth, s.K, T);
       }},
      {"class_of -1", ErrorCode::kInvalidArgument, "class_of", [&] { map.class_of(-1); }},
      {"instance 1", ErrorCode::kInvalidArgument, "instance", [&] { map.instance(1); }},
      {"grids target -1", ErrorCode::kInvalidArgument, "target",
       [&] { surrounding_grids(map, -1, Eigen::Vector3d::Zero(), 0.2); }},
      {"grids centre NaN", ErrorCode::kInvalidArgument, "center_W",
       [&] { surrounding_grids(map, 0, Eigen::Vector3d(0, NAN, 0), 0.2); }},
      {"grids diagonal inf", ErrorCode::kInvalidArgument, "object_diagonal",
       [&] { surrounding_grids(map, 0, Eigen::Vector3d::Zero(), INFINITY); }},
      {"grids G 0", ErrorCode::kInvalidArgument, "options.grid_size",
       [&] { surrounding_grids(map, 0, Eigen::Vector3d::Zero(), 0.2, g0); }},
      {"grids G 257", ErrorCode::kInvalidArgument, "options.grid_size",
       [&] { surrounding_grids(map, 0, Eigen::Vector3d::Zero(), 0.2, g257); }},
      {"grids other_threshold 1", ErrorCode::kInvalidArgument, "options.other_threshold",
       [&] { surrounding_grids(map, 0, Eigen::Vector3d::Zero(), 0.2, thr1); }},
      {"grids ground_z NaN", ErrorCode::kInvalidArgument, "options.ground_z",
       [&] { surrounding_grids(map, 0, Eigen::Vector3d::Zero(), 0.2, ground_nan); }},
      config_row("pixel_stride 0", ErrorCode::kInvalidArgument, "config.pixel_stride",
                 [](InstanceMapConfig& c) { c.pixel_stride = 0; }),
      config_row("iou_threshold 2", ErrorCode::kInvalidArgument, "config.iou_threshold",
                 [](InstanceMapConfig& c) { c.iou_threshold = 2; }),
      config_row("instance_voxel_size NaN", ErrorCode::kInvalidArgument,
                 "config.instance_voxel_size",
                 [](InstanceMapConfig& c) { c.instance_voxel_size = NAN; }),
      config_row("render_depth_factor 0", ErrorCode::kInvalidArgument, "config.render_depth_factor",
                 [](InstanceMapConfig& c) { c.render_depth_factor = 0; }),
      config_row("background prob_miss 0", ErrorCode::kInvalidArgument, "prob_miss",
                 [](InstanceMapConfig& c) { c.background.model.prob_miss = 0; }),
  };
  auto state = [&] {
    return Digest().pod(instance_digest(map)).pod(instance_digest(collide)).value();
  };
  EXPECT_EQ(expect_bad_input_matrix(rows, state), 27);
  {
    const std::uint64_t before = state();
    InstanceFrame f = in.frame();
    f.T_W_C.translation().x() += 0.05;  // control: an accepted frame changes the digest
    map.integrate(f);
    EXPECT_NE(state(), before);
  }
  // Absurd but finite centres and diagonals are not refused: their cells lie outside every grid
  // and come back unknown (the key computation used to overflow an int there).
  const std::vector<std::pair<Eigen::Vector3d, double>> absurd = {
      {Eigen::Vector3d(1e30, 0, 0), 0.2}, {Eigen::Vector3d::Zero(), 1e300}};
  for (const auto& [c, diag] : absurd) {
    SurroundingGridOptions o;
    o.grid_size = 4;
    const SurroundingGrids g = surrounding_grids(map, 0, c, diag, o);
    for (float u : g.unknown) EXPECT_EQ(u, 1.0f);
    for (float f : g.self) EXPECT_EQ(f, 0.0f);
  }
}

TEST(ReliabilityKinematics, ChainAndSolverConstructionMatrixLeavesTheChainUnchanged) {
  const KinematicChain chain = KinematicChain::panda();
  const std::uint64_t before = chain_digest(chain).value();
  Transform sheared = Transform::Identity();
  sheared.linear()(1, 0) = 0.2;
  const Eigen::VectorXd lo = chain.lower(), hi = chain.upper();
  Eigen::VectorXd lo_crossed = lo, hi_nan = hi, q_nan = KinematicChain::panda_home();
  lo_crossed[2] = hi[2] + 0.1;
  hi_nan[4] = NAN;
  q_nan[6] = INFINITY;
  const std::string urdf =
      R"(<robot name="r"><link name="a"/><link name="b"/><joint name="j" type="revolute">)"
      R"(<parent link="a"/><child link="b"/><axis xyz="0 0 1"/>)"
      R"(<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>)";
  const std::string loop_urdf =
      R"(<robot name="r"><link name="a"/><link name="b"/><joint name="j" type="revolute">)"
      R"(<parent link="b"/><child link="b"/><axis xyz="0 0 1"/>)"
      R"(<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>)";
  auto solver_row = [&](std::string what, ErrorCode code, std::string needle,
                        std::function<void(IkOptions&)> edit) {
    IkOptions o;
    edit(o);
    return BadInputRow{std::move(what), code, std::move(needle),
                       [&chain, o] { IkSolver s(chain, o); }};
  };
  std::vector<BadInputRow> rows = {
      {"URDF that does not parse", ErrorCode::kParseError, "URDF",
       [&] { KinematicChain::from_urdf_string("<robot", "a", "b"); }},
      {"unknown base link", ErrorCode::kInvalidArgument, "base_link",
       [&] { KinematicChain::from_urdf_string(urdf, "x", "b"); }},
      {"unknown tip link", ErrorCode::kInvalidArgument, "tip_link",
       [&] { KinematicChain::from_urdf_string(urdf, "a", "y"); }},
      {"tip above base", ErrorCode::kInvalidArgument, "serial path",
       [&] { KinematicChain::from_urdf_string(urdf, "b", "a"); }},
      // Link b is its own parent: urdfdom accepts it (a is the one root), so the parent walk
      // must stop, and the parsed model (a shared_ptr loop) must still be freed: the ASan build
      // runs this with leak detection.
      {"joint loop", ErrorCode::kInvalidArgument, "loop",
       [&] { KinematicChain::from_urdf_string(loop_urdf, "a", "b"); }},
      {"sheared tool", ErrorCode::kInvalidArgument, "tool",
       [&] { KinematicChain::from_urdf_string(urdf, "a", "b", sheared); }},
      {"URDF file missing", ErrorCode::kIoError, "no_such.urdf",
       [&] { KinematicChain::from_urdf_file("/nonexistent/no_such.urdf", "a", "b"); }},
      {"panda with a sheared tool", ErrorCode::kInvalidArgument, "tool",
       [&] { KinematicChain::panda(sheared); }},
      {"limits of 6 joints", ErrorCode::kShapeMismatch, "limits",
       [&] { chain.with_limits(lo.head(6), hi); }},
      {"limits crossed", ErrorCode::kInvalidArgument, "limits of joint 2",
       [&] { chain.with_limits(lo_crossed, hi); }},
      {"limit NaN", ErrorCode::kInvalidArgument, "limits of joint 4",
       [&] { chain.with_limits(lo, hi_nan); }},
      {"with_tool sheared", ErrorCode::kInvalidArgument, "tool", [&] { chain.with_tool(sheared); }},
      {"fk 6 joints", ErrorCode::kShapeMismatch, "q", [&] { chain.fk(Eigen::VectorXd::Zero(6)); }},
      {"jacobian inf joint", ErrorCode::kInvalidArgument, "q", [&] { chain.jacobian(q_nan); }},
      {"link_poses 8 joints", ErrorCode::kShapeMismatch, "q",
       [&] { chain.link_poses(Eigen::VectorXd::Zero(8)); }},
      solver_row("position_tolerance 0", ErrorCode::kInvalidArgument, "options.position_tolerance",
                 [](IkOptions& o) { o.position_tolerance = 0; }),
      solver_row("rotation_tolerance NaN", ErrorCode::kInvalidArgument,
                 "options.rotation_tolerance", [](IkOptions& o) { o.rotation_tolerance = NAN; }),
      solver_row("max_iterations 0", ErrorCode::kInvalidArgument, "options.max_iterations",
                 [](IkOptions& o) { o.max_iterations = 0; }),
      solver_row("max_seeds -2", ErrorCode::kInvalidArgument, "options.max_seeds",
                 [](IkOptions& o) { o.max_seeds = -2; }),
      solver_row("budget 1e5 x 1e5", ErrorCode::kResourceLimit, "exceeds the limit",
                 [](IkOptions& o) {
                   o.max_iterations = 100000;
                   o.max_seeds = 100000;
                 }),
      solver_row("limit_shrink 0", ErrorCode::kInvalidArgument, "options.limit_shrink",
                 [](IkOptions& o) { o.limit_shrink = 0; }),
      solver_row("limit_shrink 1.5", ErrorCode::kInvalidArgument, "options.limit_shrink",
                 [](IkOptions& o) { o.limit_shrink = 1.5; }),
      solver_row("manipulability_limit -1", ErrorCode::kInvalidArgument,
                 "options.manipulability_limit", [](IkOptions& o) { o.manipulability_limit = -1; }),
      solver_row("damping_gain -1", ErrorCode::kInvalidArgument, "options.damping_gain",
                 [](IkOptions& o) { o.damping_gain = -1; }),
      solver_row("null_space_gain NaN", ErrorCode::kInvalidArgument, "options.null_space_gain",
                 [](IkOptions& o) { o.null_space_gain = NAN; }),
      solver_row("max_rotation_step 0", ErrorCode::kInvalidArgument, "options.max_rotation_step",
                 [](IkOptions& o) { o.max_rotation_step = 0; }),
      solver_row("max_position_step inf", ErrorCode::kInvalidArgument, "options.max_position_step",
                 [](IkOptions& o) { o.max_position_step = INFINITY; }),
      solver_row("given seeds 6 x 2", ErrorCode::kShapeMismatch, "options.given_seeds",
                 [](IkOptions& o) {
                   o.seeding = IkSeeding::kGiven;
                   o.given_seeds = Eigen::MatrixXd::Zero(6, 2);
                 }),
      solver_row("given seed outside the limits", ErrorCode::kInvalidArgument,
                 "options.given_seeds",
                 [](IkOptions& o) {
                   o.seeding = IkSeeding::kGiven;
                   o.given_seeds = Eigen::MatrixXd::Constant(7, 1, 10.0);
                 }),
      solver_row("reference of 3", ErrorCode::kShapeMismatch, "options.reference",
                 [](IkOptions& o) {
                   o.keep = IkKeep::kClosestToReference;
                   o.reference = Eigen::VectorXd::Zero(3);
                 }),
      solver_row("reference NaN", ErrorCode::kInvalidArgument, "options.reference",
                 [](IkOptions& o) {
                   o.keep = IkKeep::kClosestToReference;
                   o.reference = Eigen::VectorXd::Constant(7, NAN);
                 }),
  };
  EXPECT_EQ(expect_bad_input_matrix(rows, [&] { return chain_digest(chain).value(); }), 31);
  EXPECT_EQ(chain_digest(chain).value(), before);
}

TEST(ReliabilityObjectModel, BadInputMatrixLeavesInputsUnchanged) {
  std::vector<float> v;
  std::vector<std::int32_t> f;
  cube(v, f);
  const ModelPoints mp = model_points_from_triangles(v, f, 0.01);
  ASSERT_GT(mp.size(), 100);
  const auto model = points_view(mp.points.data(), mp.size());
  std::vector<float> obs = mp.points;
  for (std::size_t i = 0; i < obs.size(); i += 3) obs[i] += 0.003f;
  std::vector<float> obs_nan = obs;
  obs_nan[7] = NAN;
  const auto observed = points_view(obs.data(), mp.size());
  const Eigen::Vector4d q(0, 0, 0, 1), q0 = Eigen::Vector4d::Zero(), qn(NAN, 0, 0, 1);
  const Eigen::Vector3d t = Eigen::Vector3d::Zero(), t_inf(0, INFINITY, 0);
  std::vector<float> v_nan = v, v_odd = v;
  v_nan[5] = NAN;
  v_odd.push_back(0.0f);
  std::vector<std::int32_t> f_out = f;
  f_out[4] = 8;
  const std::string garbage = temp_path("garbage.obj");
  std::ofstream(garbage) << "this is not a mesh\n";
  auto icp_with = [&](std::function<void(IcpOptions&)> edit) {
    IcpOptions o;
    edit(o);
    return [&, o] { icp(model, observed, q, t, o); };
  };
  const std::vector<BadInputRow> rows = {
      {"pitch 0", ErrorCode::kInvalidArgument, "pitch",
       [&] { model_points_from_triangles(v, f, 0.0); }},
      {"vertices not x 3", ErrorCode::kInvalidArgument, "vertices",
       [&] { model_points_from_triangles(v_odd, f, 0.01); }},
      {"vertex NaN", ErrorCode::kInvalidArgument, "vertices",
       [&] { model_points_from_triangles(v_nan, f, 0.01); }},
      {"index out of range", ErrorCode::kInvalidArgument, "triangles",
       [&] { model_points_from_triangles(v, f_out, 0.01); }},
      {"no triangles", ErrorCode::kInvalidArgument, "triangles",
       [&] { model_points_from_triangles(v, {}, 0.01); }},
      {"mesh file missing", ErrorCode::kIoError, "no_such.obj",
       [&] { model_points_from_mesh("/nonexistent/no_such.obj", 0.01); }},
      {"mesh file garbage", ErrorCode::kParseError, "garbage.obj",
       [&] { model_points_from_mesh(garbage, 0.01); }},
      {"mesh pitch NaN", ErrorCode::kInvalidArgument, "pitch",
       [&] { model_points_from_mesh(garbage, NAN); }},
      {"icp zero quaternion", ErrorCode::kInvalidArgument, "initial pose",
       [&] { icp(model, observed, q0, t); }},
      {"icp inf translation", ErrorCode::kInvalidArgument, "initial pose",
       [&] { icp(model, observed, q, t_inf); }},
      {"icp max_iterations -1", ErrorCode::kInvalidArgument, "options.max_iterations",
       icp_with([](IcpOptions& o) { o.max_iterations = -1; })},
      {"icp max distance 0", ErrorCode::kInvalidArgument, "options.max_correspondence_distance",
       icp_with([](IcpOptions& o) { o.max_correspondence_distance = 0; })},
      {"icp 2 neighbours", ErrorCode::kInvalidArgument, "options.normal_neighbours",
       icp_with([](IcpOptions& o) { o.normal_neighbours = 2; })},
      {"icp model n x 2", ErrorCode::kShapeMismatch, "model_points",
       [&] {
         icp(PointsView<const float>(mp.points.data(), {mp.size(), 2}, {3, 1}), observed, q, t);
       }},
      {"icp observed missing", ErrorCode::kNullPointer, "observed", [&] { icp(model, {}, q, t); }},
      {"icp observed 2^26 + 1 points", ErrorCode::kResourceLimit, "observed",
       [&] {  // refused before the view is read: no big buffer needed
         icp(model,
             PointsView<const float>(mp.points.data(), {(std::int64_t(1) << 26) + 1, 3}, {3, 1}),
             q, t);
       }},
      {"icp observed NaN", ErrorCode::kInvalidArgument, "observed",
       [&] { icp(model, points_view(obs_nan.data(), mp.size()), q, t); }},
      {"icp model on another device", ErrorCode::kDeviceMismatch, "model_points",
       [&] {
         icp(PointsView<const float>(mp.points.data(), {mp.size(), 3}, {3, 1}, kCuda), observed, q,
             t);
       }},
      {"add zero quaternion", ErrorCode::kInvalidArgument, "pose 1",
       [&] { pose_add(model, q0, t, q, t); }},
      {"add inf translation", ErrorCode::kInvalidArgument, "pose 2",
       [&] { pose_add(model, q, t, q, t_inf); }},
      {"add model missing", ErrorCode::kNullPointer, "model_points",
       [&] { pose_add({}, q, t, q, t); }},
      {"add-s NaN quaternion", ErrorCode::kInvalidArgument, "pose 2",
       [&] { pose_add_s(model, q, t, qn, t); }},
      {"auc no errors", ErrorCode::kInvalidArgument, "errors", [&] { pose_auc({}); }},
      {"auc NaN error", ErrorCode::kInvalidArgument, "NaN",
       [&] {
         pose_auc({0.01, NAN});
       }},
      {"auc threshold 0", ErrorCode::kInvalidArgument, "max_threshold",
       [&] { pose_auc({0.01}, 0.0); }},
      {"accuracy threshold -1", ErrorCode::kInvalidArgument, "threshold",
       [&] { pose_accuracy({0.01}, -1.0); }},
      {"accuracy no errors", ErrorCode::kInvalidArgument, "errors", [&] { pose_accuracy({}); }},
  };
  auto state = [&] {
    return Digest().vec(v).vec(f).vec(mp.points).vec(mp.sdf).vec(obs).vec(obs_nan).value();
  };
  EXPECT_EQ(expect_bad_input_matrix(rows, state), 27);
  std::remove(garbage.c_str());
}

// =============================================================================================
// Thread safety: concurrent const queries and independent objects
// =============================================================================================

TEST(ReliabilityOccupancy, ConcurrentQueriesAndIndependentMapsMatchSequential) {
  const auto& s = scene();
  OccupancyMapConfig cfg;
  cfg.voxel_size = 0.02;
  OccupancyMap shared(cfg);
  shared.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C);
  std::vector<Eigen::Vector3d> probes;
  for (int i = 0; i < 200; ++i) probes.emplace_back(-0.3 + 0.003 * i, 0.1 - 0.001 * i, 0.0005 * i);
  auto queries = [&](const OccupancyMap& m) {
    Digest d;
    d.pod(occupancy_digest(m)).pod(m.count(VoxelState::kOccupied)).pod(m.count(VoxelState::kFree));
    for (const auto& p : probes) d.pod(m.state(p)).pod(m.probability_at(m.key_of(p)));
    return d.value();
  };
  auto build = [&] {
    OccupancyMap m(cfg);
    m.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C);
    return queries(m);
  };
  const std::uint64_t ref = queries(shared);
  std::vector<std::uint64_t> out(4);
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t)
    threads.emplace_back([&, t] { out[t] = t < 2 ? queries(shared) : build(); });
  for (auto& th : threads) th.join();
  for (int t = 0; t < 4; ++t) EXPECT_EQ(out[t], ref) << t;
  EXPECT_GT(shared.count(VoxelState::kOccupied), 10);
}

TEST(ReliabilityInstanceMap, ConcurrentRenderAndGridsAndIndependentMapsMatchSequential) {
  const auto& s = scene();
  const InstanceInputs in = instance_inputs();
  InstanceMap shared(instance_config());
  shared.integrate(in.frame());
  ASSERT_EQ(shared.instance_count(), 1);
  const DepthImage depth(s.depth_f32());
  const Eigen::Vector3d centre(0, 0, 0.05);
  SurroundingGridOptions o;
  o.grid_size = 16;
  auto queries = [&](const InstanceMap& m) {
    Digest d;
    d.pod(instance_digest(m));
    d.vec(m.render_mask(0, depth, s.K, s.T_W_C));
    const SurroundingGrids g = surrounding_grids(m, 0, centre, 0.3, o);
    d.vec(g.self).vec(g.other).vec(g.free).vec(g.unknown);
    return d.value();
  };
  auto build = [&] {
    InstanceMap m(instance_config());
    m.integrate(in.frame());
    return queries(m);
  };
  const std::uint64_t ref = queries(shared);
  std::vector<std::uint64_t> out(4);
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t)
    threads.emplace_back([&, t] { out[t] = t < 2 ? queries(shared) : build(); });
  for (auto& th : threads) th.join();
  for (int t = 0; t < 4; ++t) EXPECT_EQ(out[t], ref) << t;
  std::int64_t rendered = 0;
  for (auto px : shared.render_mask(0, depth, s.K, s.T_W_C)) rendered += px;
  EXPECT_GT(rendered, 20);  // the rendered mask is not empty: the comparison is not vacuous
}

TEST(ReliabilityTsdf, ConcurrentSavesAndVoxelQueriesMatchSequential) {
  const auto& s = scene();
  TsdfVolume v(small_tsdf(TsdfStorage::kBlockSparse));
  TsdfFrame f;
  f.depth = DepthImage(s.depth_f32());
  f.intrinsics = s.K;
  f.T_W_C = s.T_W_C;
  v.integrate(f);
  const std::string ref_path = temp_path("ref.pktsdf");
  v.save(ref_path);
  const std::vector<std::uint8_t> ref_file = read_bytes(ref_path);
  const std::uint64_t ref_digest = tsdf_digest(v);
  std::vector<std::vector<std::uint8_t>> files(2);
  std::vector<std::uint64_t> digests(2), loaded(2);
  std::vector<std::thread> threads;
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {  // const use of one volume: save and voxel queries
      const std::string p = temp_path("t" + std::to_string(t) + ".pktsdf");
      v.save(p);
      files[t] = read_bytes(p);
      digests[t] = tsdf_digest(v);
      std::remove(p.c_str());
    });
  for (int t = 0; t < 2; ++t)
    threads.emplace_back([&, t] {  // independent volumes loaded from the same bytes
      const TsdfVolume own = TsdfVolume::load_from_memory(ref_file.data(), ref_file.size());
      loaded[t] = tsdf_digest(own);
    });
  for (auto& th : threads) th.join();
  for (int t = 0; t < 2; ++t) {
    EXPECT_EQ(files[t], ref_file) << t;
    EXPECT_EQ(digests[t], ref_digest) << t;
    EXPECT_EQ(loaded[t], ref_digest) << t;
  }
  EXPECT_GT(ref_file.size(), 1000u);
  std::remove(ref_path.c_str());
}

TEST(ReliabilityObjectModel, ConcurrentIcpAndMetricsMatchSequential) {
  std::vector<float> v;
  std::vector<std::int32_t> f;
  cube(v, f);
  const ModelPoints mp = model_points_from_triangles(v, f, 0.02);
  const auto model = points_view(mp.points.data(), mp.size());
  std::vector<float> obs = mp.points;
  for (std::size_t i = 0; i < obs.size(); i += 3) obs[i] += 0.004f;
  const auto observed = points_view(obs.data(), mp.size());
  const Eigen::Vector4d q(0, 0, 0.05, 1);
  const Eigen::Vector3d t(0.001, 0, 0);
  struct Out {
    IcpResult icp;
    double add = 0, add_s = 0, auc = 0;
    ModelPoints points;
  };
  auto run = [&] {
    Out o;
    o.icp = icp(model, observed, q, t);
    o.add = pose_add(model, q, t, o.icp.quaternion_xyzw, o.icp.translation);
    o.add_s = pose_add_s(model, q, t, o.icp.quaternion_xyzw, o.icp.translation);
    o.auc = pose_auc({o.add, o.add_s, 0.03});
    o.points = model_points_from_triangles(v, f, 0.02);
    return o;
  };
  const Out ref = run();
  EXPECT_GT(ref.add, 0.0);
  std::vector<Out> out(3);
  std::vector<std::thread> threads;
  for (int k = 0; k < 3; ++k) threads.emplace_back([&, k] { out[k] = run(); });
  for (auto& th : threads) th.join();
  for (const Out& o : out) {
    EXPECT_EQ(o.icp.quaternion_xyzw, ref.icp.quaternion_xyzw);
    EXPECT_EQ(o.icp.translation, ref.icp.translation);
    EXPECT_EQ(o.icp.iterations, ref.icp.iterations);
    EXPECT_EQ(o.add, ref.add);
    EXPECT_EQ(o.add_s, ref.add_s);
    EXPECT_EQ(o.auc, ref.auc);
    EXPECT_EQ(o.points.points, ref.points.points);
    EXPECT_EQ(o.points.sdf, ref.points.sdf);
  }
}

TEST(ReliabilityKinematics, ConcurrentChainQueriesAndBatchedFkMatchSequential) {
  const KinematicChain chain = KinematicChain::panda(KinematicChain::panda_suction_tool());
  const int B = 64;
  std::mt19937 rng(8);
  std::vector<double> q(7 * B);
  for (int j = 0; j < 7; ++j)
    for (int b = 0; b < B; ++b)
      q[j * B + b] =
          std::uniform_real_distribution<double>(chain.lower()[j], chain.upper()[j])(rng);
  auto run = [&] {
    Digest d;
    std::vector<double> pos(3 * B), rot(9 * B), jac(42 * B);
    forward_kinematics(chain, image_view<const double>(q.data(), 7, B),
                       image_view(pos.data(), 3, B), image_view(rot.data(), 9, B),
                       image_view(jac.data(), 42, B));
    d.vec(pos).vec(rot).vec(jac);
    for (int b = 0; b < B; b += 8) {
      Eigen::VectorXd qb(7);
      for (int j = 0; j < 7; ++j) qb[j] = q[j * B + b];
      d.bytes(chain.fk(qb).matrix().data(), sizeof(double) * 16);
      const auto J = chain.jacobian(qb);
      d.bytes(J.data(), sizeof(double) * J.size());
      for (const Transform& T : chain.link_poses(qb))
        d.bytes(T.matrix().data(), sizeof(double) * 16);
    }
    return d.value();
  };
  const std::uint64_t ref = run();
  std::vector<std::uint64_t> out(3);
  std::vector<std::thread> threads;
  for (int t = 0; t < 3; ++t) threads.emplace_back([&, t] { out[t] = run(); });
  for (auto& th : threads) th.join();
  for (std::uint64_t d : out) EXPECT_EQ(d, ref);
}

// =============================================================================================
// Resource limits
// =============================================================================================

TEST(ReliabilityLimits, FusionKinematicsAndGeometryRefuseOversizedRequestsBeforeAllocating) {
  const auto& s = scene();
  TsdfVolume small(small_tsdf(TsdfStorage::kDense));  // 128 KB of voxels
  const std::string path = temp_path("limits.pktsdf");
  small.save(path);
  const std::vector<std::uint8_t> file = read_bytes(path);
  std::remove(path.c_str());
  InstanceMap imap(instance_config());
  const InstanceInputs in = instance_inputs();
  std::vector<float> v;
  std::vector<std::int32_t> f;
  cube(v, f);
  const std::vector<float> pts = {0.0f, 0.0f, 0.1f};
  testdata::AddressSpaceCap cap(std::uint64_t{1} << 30);
  // A 2^60-voxel dense TSDF box: refused against the cap before allocating.
  TsdfConfig huge = small_tsdf(TsdfStorage::kDense);
  huge.dims = {1 << 20, 1 << 20, 1 << 20};
  EXPECT_TRUE(testdata::ThrowsError([&] { TsdfVolume t(huge); }, ErrorCode::kResourceLimit,
                                    "memory_cap_bytes"));
  // A 65535 x 65535 ray-cast (68 GB of images).
  EXPECT_TRUE(testdata::ThrowsError([&] { small.raycast(s.K, s.T_W_C, 65535, 65535); },
                                    ErrorCode::kResourceLimit, "2^26"));
  // A file whose volume exceeds the caller's cap.
  EXPECT_TRUE(testdata::ThrowsError(
      [&] { TsdfVolume::load_from_memory(file.data(), file.size(), Device::cpu(), 1); },
      ErrorCode::kResourceLimit, "memory_cap_bytes"));
  // A 2^57-voxel dense occupancy box.
  OccupancyMapConfig oc;
  oc.storage = OccupancyStorage::kDense;
  oc.dense_dims = Eigen::Vector3i(1 << 19, 1 << 19, 1 << 19);
  EXPECT_TRUE(testdata::ThrowsError([&] { OccupancyMap m(oc); }, ErrorCode::kResourceLimit,
                                    "memory_cap_bytes"));
  // A 16384 x 16384 heightmap (2^28 cells, 1.5 GB of outputs).
  HeightmapSpec hs;
  hs.rows = hs.cols = 16384;
  EXPECT_TRUE(testdata::ThrowsError([&] { make_heightmap(points_view(pts.data(), 1), {}, hs); },
                                    ErrorCode::kResourceLimit, "2^22"));
  // An IK budget of 1e10 iterations per target.
  IkOptions io;
  io.max_iterations = 100000;
  io.max_seeds = 100000;
  EXPECT_TRUE(testdata::ThrowsError([&] { IkSolver solver(KinematicChain::panda(), io); },
                                    ErrorCode::kResourceLimit, "options.max_iterations"));
  // 70000 masks in one frame (70000 x instances intersection counts).
  InstanceFrame fr = in.frame();
  fr.class_ids.assign(70000, 1);
  EXPECT_TRUE(testdata::ThrowsError([&] { imap.integrate(fr); }, ErrorCode::kResourceLimit,
                                    "frame.class_ids"));
  EXPECT_EQ(imap.instance_count(), 0);
  // Surrounding grids of 2^60 cells.
  imap.integrate(in.frame());
  SurroundingGridOptions go;
  go.grid_size = 1 << 20;
  EXPECT_TRUE(
      testdata::ThrowsError([&] { surrounding_grids(imap, 0, Eigen::Vector3d::Zero(), 0.2, go); },
                            ErrorCode::kInvalidArgument, "options.grid_size"));
  // Model points of a 10 cm cube at 1 um: 10^15 voxels.
  EXPECT_TRUE(testdata::ThrowsError([&] { model_points_from_triangles(v, f, 1e-6); },
                                    ErrorCode::kResourceLimit, "1024 voxels"));
}
