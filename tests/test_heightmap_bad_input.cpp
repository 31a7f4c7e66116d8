// Bad-input matrix for every public heightmap operation: each case must throw pilekit::Error with
// the expected code, a message naming the offending argument, and leave every output untouched.
// Outputs are filled with sentinels (-7.0f for heights, 0xAB for masks) before the call and
// compared element by element afterwards. Valid-input controls show that the same calls,
// unmodified, do write the outputs (so the "untouched" checks can fail).

#include <gtest/gtest.h>

#include <algorithm>
#include <cfenv>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <iostream>
#include <limits>
#include <string>
#include <vector>

#include "support/data.hpp"
#include "support/expect_error.hpp"

using namespace pilekit;

namespace {

constexpr float kSentinelF = -7.0f;
constexpr std::uint8_t kSentinelB = 0xAB;
const double kNaN = std::numeric_limits<double>::quiet_NaN();
const double kInf = std::numeric_limits<double>::infinity();

using pilekit::testdata::ThrowsError;

::testing::AssertionResult AllFloatsAre(const std::vector<float>& v, float expect,
                                        const char* what) {
  std::size_t bad = 0, first = 0;
  for (std::size_t i = 0; i < v.size(); ++i)
    if (std::memcmp(&v[i], &expect, sizeof(float)) != 0 && bad++ == 0) first = i;
  if (bad == 0) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure()
         << what << ": " << bad << " of " << v.size() << " elements changed (first at " << first
         << ": " << v[first] << ")";
}

::testing::AssertionResult AllBytesAre(const std::vector<std::uint8_t>& v, std::uint8_t expect,
                                       const char* what) {
  std::size_t bad = 0, first = 0;
  for (std::size_t i = 0; i < v.size(); ++i)
    if (v[i] != expect && bad++ == 0) first = i;
  if (bad == 0) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure()
         << what << ": " << bad << " of " << v.size() << " elements changed (first at " << first
         << ": " << int(v[first]) << ")";
}

// A small synthetic scene shared by every case (read only).
const testdata::SyntheticScene& scene() {
  static const testdata::SyntheticScene s = testdata::make_synthetic_scene(1, 60, 80);
  return s;
}

// A mask one row and one column larger than the scene, for mis-sized mask views that stay in
// bounds.
const std::vector<std::uint8_t>& big_mask() {
  static const std::vector<std::uint8_t> m(
      static_cast<std::size_t>(scene().rows + 1) * (scene().cols + 1), 1);
  return m;
}

constexpr std::int64_t kPoints = 500;

// World points on a grid inside the heightmap, plus one spare padded row (4 floats per point
// available, so n x 4 views stay in bounds).
const std::vector<float>& points_xyz() {
  static const std::vector<float> p = [] {
    std::vector<float> v(static_cast<std::size_t>(4 * kPoints), 0.0f);
    for (std::int64_t i = 0; i < kPoints; ++i) {
      v[3 * i + 0] = -0.2f + 0.4f * static_cast<float>(i % 25) / 25.0f;
      v[3 * i + 1] = -0.2f + 0.4f * static_cast<float>(i / 25) / 20.0f;
      v[3 * i + 2] = 0.01f * static_cast<float>(i % 7);
    }
    return v;
  }();
  return p;
}

const std::vector<std::uint8_t>& points_mask() {
  static const std::vector<std::uint8_t> m = [] {
    std::vector<std::uint8_t> v(static_cast<std::size_t>(kPoints + 1), 0);
    for (std::size_t i = 0; i < v.size(); i += 3) v[i] = 1;
    return v;
  }();
  return m;
}

// Everything one heightmap call needs, valid as constructed; a case mutates it into bad input.
// Output buffers are twice the spec's cell count so that mis-shaped views stay in bounds.
struct HmSetup {
  std::vector<DepthFrame> frames;
  PointsView<const float> points;
  ArrayView<const std::uint8_t> point_mask;
  HeightmapSpec spec;
  std::vector<float> height_buf;
  std::vector<std::uint8_t> mask_buf, observed_buf;
  HeightmapOutput out;

  HmSetup() {
    const auto& s = scene();
    frames.push_back(DepthFrame{DepthImage(s.depth_u16()), s.mask_view(), s.K, s.T_W_C});
    points = points_view<const float>(points_xyz().data(), kPoints);
    point_mask = array_view<const std::uint8_t>(points_mask().data(), kPoints);
    spec = HeightmapSpec::safepicking(0.0, 0.0);
    spec.rows = 32;
    spec.cols = 32;
    spec.cell_size = 0.016;  // the same 0.512 m square as SafePicking's 128 x 128 x 4 mm
    const std::size_t n = 2 * static_cast<std::size_t>(spec.rows) * spec.cols;
    height_buf.assign(n, kSentinelF);
    mask_buf.assign(n, kSentinelB);
    observed_buf.assign(n, kSentinelB);
    out.height = image_view(height_buf.data(), spec.rows, spec.cols);
    out.mask = image_view(mask_buf.data(), spec.rows, spec.cols);
    out.observed = image_view(observed_buf.data(), spec.rows, spec.cols);
  }
  HmSetup(const HmSetup&) = delete;
  HmSetup& operator=(const HmSetup&) = delete;

  ::testing::AssertionResult outputs_untouched() const {
    auto r = AllFloatsAre(height_buf, kSentinelF, "out.height buffer");
    if (!r) return r;
    r = AllBytesAre(mask_buf, kSentinelB, "out.mask buffer");
    if (!r) return r;
    return AllBytesAre(observed_buf, kSentinelB, "out.observed buffer");
  }
  std::int64_t cells() const { return static_cast<std::int64_t>(spec.rows) * spec.cols; }
};

// Which public entry points a case applies to.
enum Target : unsigned {
  kFromDepth = 1u,
  kFromPoints = 2u,
  kMakeFromDepth = 4u,
  kMakeFromPoints = 8u,
};
constexpr unsigned kAllTargets = kFromDepth | kFromPoints | kMakeFromDepth | kMakeFromPoints;
constexpr unsigned kOutputTargets = kFromDepth | kFromPoints;      // cases about caller outputs
constexpr unsigned kDepthTargets = kFromDepth | kMakeFromDepth;    // cases about frames
constexpr unsigned kPointTargets = kFromPoints | kMakeFromPoints;  // cases about points_W

const char* target_name(Target t) {
  switch (t) {
    case kFromDepth:
      return "FromDepth";
    case kFromPoints:
      return "FromPoints";
    case kMakeFromDepth:
      return "MakeFromDepth";
    case kMakeFromPoints:
      return "MakeFromPoints";
  }
  return "?";
}

void run(Target t, const HmSetup& s) {
  switch (t) {
    case kFromDepth:
      heightmap_from_depth(s.frames, s.spec, s.out);
      break;
    case kFromPoints:
      heightmap_from_points(s.points, s.point_mask, s.spec, s.out);
      break;
    case kMakeFromDepth:
      (void)make_heightmap(s.frames, s.spec);
      break;
    case kMakeFromPoints:
      (void)make_heightmap(s.points, s.point_mask, s.spec);
      break;
  }
}

struct Case {
  std::string name;
  unsigned targets;
  std::function<void(HmSetup&)> mutate;
  ErrorCode code;
  std::vector<std::string> needles;
  bool needs_no_gpu = false;  // the case tags views Device::cuda(0) and expects it to be absent
};

struct Param {
  Case c;
  Target target;
  std::string name;
};
void PrintTo(const Param& p, std::ostream* os) { *os << p.name; }

// Puts every view (inputs and outputs) on `dev`.
void move_all_to(HmSetup& s, Device dev) {
  for (auto& f : s.frames) {
    f.depth.u16.device = dev;
    f.depth.f32.device = dev;
    f.mask.device = dev;
  }
  s.points.device = dev;
  s.point_mask.device = dev;
  s.out.height.device = dev;
  s.out.mask.device = dev;
  s.out.observed.device = dev;
}

// Scales the rotation of frame 0's pose by `k`.
void scale_pose(HmSetup& s, double k) { s.frames[0].T_W_C.matrix().topLeftCorner<3, 3>() *= k; }

std::vector<Case> heightmap_cases() {
  const ErrorCode IA = ErrorCode::kInvalidArgument, NP = ErrorCode::kNullPointer,
                  BS = ErrorCode::kBadStride, SM = ErrorCode::kShapeMismatch,
                  DM = ErrorCode::kDeviceMismatch, RL = ErrorCode::kResourceLimit;
  const std::int64_t R = scene().rows, C = scene().cols;
  std::vector<Case> v = {
      // ---- spec (every entry point) ----
      {"cell_size_zero",
       kAllTargets,
       [](HmSetup& s) { s.spec.cell_size = 0.0; },
       IA,
       {"spec.cell_size"}},
      {"cell_size_negative",
       kAllTargets,
       [](HmSetup& s) { s.spec.cell_size = -0.004; },
       IA,
       {"spec.cell_size"}},
      {"cell_size_nan",
       kAllTargets,
       [](HmSetup& s) { s.spec.cell_size = kNaN; },
       IA,
       {"spec.cell_size"}},
      {"cell_size_inf",
       kAllTargets,
       [](HmSetup& s) { s.spec.cell_size = kInf; },
       IA,
       {"spec.cell_size"}},
      {"value_mode_not_a_mode",
       kAllTargets,
       [](HmSetup& s) { s.spec.value_mode = static_cast<ValueMode>(7); },
       IA,
       {"spec.value_mode"}},
      {"rows_zero", kAllTargets, [](HmSetup& s) { s.spec.rows = 0; }, IA, {"spec.rows"}},
      {"cols_zero", kAllTargets, [](HmSetup& s) { s.spec.cols = 0; }, IA, {"spec.cols"}},
      {"rows_negative", kAllTargets, [](HmSetup& s) { s.spec.rows = -5; }, IA, {"spec.rows"}},
      {"rows_20000", kAllTargets, [](HmSetup& s) { s.spec.rows = 20000; }, RL, {"spec.rows"}},
      {"cols_20000", kAllTargets, [](HmSetup& s) { s.spec.cols = 20000; }, RL, {"spec.cols"}},
      {"cells_over_2_pow_24",
       kAllTargets,
       [](HmSetup& s) { s.spec.rows = s.spec.cols = 8192; },
       RL,
       {"spec.rows", "spec.cols"}},
      {"z_max_equals_z_min",
       kAllTargets,
       [](HmSetup& s) { s.spec.z_max = s.spec.z_min; },
       IA,
       {"spec.z_max"}},
      {"z_max_below_z_min",
       kAllTargets,
       [](HmSetup& s) { s.spec.z_max = s.spec.z_min - 0.1; },
       IA,
       {"spec.z_max"}},
      {"z_min_nan", kAllTargets, [](HmSetup& s) { s.spec.z_min = kNaN; }, IA, {"spec.z_min"}},
      {"z_max_inf", kAllTargets, [](HmSetup& s) { s.spec.z_max = kInf; }, IA, {"spec.z_max"}},
      {"center_x_nan",
       kAllTargets,
       [](HmSetup& s) { s.spec.center_x = kNaN; },
       IA,
       {"spec.center_x"}},
      {"center_y_inf",
       kAllTargets,
       [](HmSetup& s) { s.spec.center_y = -kInf; },
       IA,
       {"spec.center_y"}},
      {"extent_beyond_float32",
       kAllTargets,
       [](HmSetup& s) { s.spec.center_x = 1e31; },
       IA,
       {"spec"}},

      // ---- caller outputs (heightmap_from_depth / heightmap_from_points) ----
      {"out_height_null",
       kOutputTargets,
       [](HmSetup& s) { s.out.height.data = nullptr; },
       NP,
       {"out.height"}},
      {"out_height_rows_mismatch",
       kOutputTargets,
       [](HmSetup& s) { s.out.height.shape[0] += 1; },
       SM,
       {"out.height"}},
      {"out_height_cols_mismatch",
       kOutputTargets,
       [](HmSetup& s) { s.out.height.shape[1] -= 1; },
       SM,
       {"out.height"}},
      {"out_height_row_stride_zero",
       kOutputTargets,
       [](HmSetup& s) { s.out.height.strides[0] = 0; },
       BS,
       {"out.height"}},
      {"out_height_row_stride_negative",
       kOutputTargets,
       [](HmSetup& s) {  // a vertically flipped view, entirely inside the buffer
         s.out.height.data = s.height_buf.data() + (s.spec.rows - 1) * s.spec.cols;
         s.out.height.strides[0] = -s.spec.cols;
       },
       BS,
       {"out.height"}},
      {"out_height_rows_overlap",
       kOutputTargets,
       [](HmSetup& s) { s.out.height.strides[0] = s.spec.cols - 1; },
       BS,
       {"out.height"}},
      {"out_height_col_stride_zero",
       kOutputTargets,
       [](HmSetup& s) { s.out.height.strides[1] = 0; },
       BS,
       {"out.height"}},
      {"out_mask_shape_mismatch",
       kOutputTargets,
       [](HmSetup& s) { s.out.mask.shape[0] -= 1; },
       SM,
       {"out.mask"}},
      {"out_mask_rows_overlap",
       kOutputTargets,
       [](HmSetup& s) { s.out.mask.strides[0] = 1; },
       BS,
       {"out.mask"}},
      {"out_observed_shape_mismatch",
       kOutputTargets,
       [](HmSetup& s) { s.out.observed.shape[1] += 1, s.out.observed.strides[0] += 1; },
       SM,
       {"out.observed"}},
      {"out_observed_col_stride_negative",
       kOutputTargets,
       [](HmSetup& s) {  // a horizontally flipped view, entirely inside the buffer
         s.out.observed.data = s.observed_buf.data() + (s.spec.cols - 1);
         s.out.observed.strides[1] = -1;
       },
       BS,
       {"out.observed"}},
      {"out_mask_on_other_device",
       kOutputTargets,
       [](HmSetup& s) { s.out.mask.device = Device::cuda(0); },
       DM,
       {"out.mask"}},
      {"out_observed_on_other_device",
       kOutputTargets,
       [](HmSetup& s) { s.out.observed.device = Device::cuda(0); },
       DM,
       {"out.observed"}},
      {"everything_on_unavailable_cuda",
       kOutputTargets,
       [](HmSetup& s) { move_all_to(s, Device::cuda(0)); },
       ErrorCode::kDeviceUnavailable,
       {"out.height", "cuda:0"},
       true},
      {"fill_holes_with_bad_output",
       kOutputTargets,
       [](HmSetup& s) {
         s.spec.fill_holes = true;
         s.out.observed.shape[0] += 1;
       },
       SM,
       {"out.observed"}},

      // ---- frames (heightmap_from_depth / make_heightmap(frames, ...)) ----
      {"frames_empty", kDepthTargets, [](HmSetup& s) { s.frames.clear(); }, IA, {"frames"}},
      {"depth_null",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].depth = DepthImage(); },
       NP,
       {"frames[0].depth"}},
      {"depth_both_u16_and_f32",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].depth.f32 = scene().depth_f32(); },
       IA,
       {"frames[0].depth"}},
      {"mask_rows_mismatch",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].mask.shape[0] -= 1; },
       SM,
       {"frames[0].mask"}},
      {"mask_cols_mismatch",
       kDepthTargets,
       [C, R](HmSetup& s) {
         s.frames[0].mask = image_view<const std::uint8_t>(big_mask().data(), R, C + 1);
       },
       SM,
       {"frames[0].mask"}},
      {"mask_larger_than_f32_depth",
       kDepthTargets,
       [C, R](HmSetup& s) {
         s.frames[0].depth = DepthImage(scene().depth_f32());
         s.frames[0].mask = image_view<const std::uint8_t>(big_mask().data(), R + 1, C + 1);
       },
       SM,
       {"frames[0].mask"}},
      {"mask_row_stride_zero",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].mask.strides[0] = 0; },
       BS,
       {"frames[0].mask"}},
      {"mask_on_other_device",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].mask.device = Device::cuda(0); },
       DM,
       {"frames[0].mask"}},
      {"depth_rows_zero",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].depth.u16.shape[0] = 0; },
       IA,
       {"frames[0].depth"}},
      {"depth_row_stride_zero",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].depth.u16.strides[0] = 0; },
       BS,
       {"frames[0].depth"}},
      {"depth_row_stride_negative",
       kDepthTargets,
       [C, R](HmSetup& s) {  // a flipped view of the scene's depth, inside its buffer
         s.frames[0].depth.u16.data = scene().depth_mm.data() + (R - 1) * C;
         s.frames[0].depth.u16.strides[0] = -C;
       },
       BS,
       {"frames[0].depth"}},
      {"depth_rows_overlap",
       kDepthTargets,
       [C](HmSetup& s) { s.frames[0].depth.u16.strides[0] = C - 1; },
       BS,
       {"frames[0].depth"}},
      {"depth_f32_col_stride_zero",
       kDepthTargets,
       [](HmSetup& s) {
         s.frames[0].depth = DepthImage(scene().depth_f32());
         s.frames[0].depth.f32.strides[1] = 0;
       },
       BS,
       {"frames[0].depth"}},
      {"depth_view_over_2_pow_31",
       kDepthTargets,
       [](HmSetup& s) {
         const std::int64_t big = std::int64_t{1} << 31;
         s.frames[0].depth.u16 =
             ImageView<const std::uint16_t>(scene().depth_mm.data(), {1, big}, {big, 1});
         s.frames[0].mask = {};
       },
       RL,
       {"frames[0].depth"}},
      {"depth_on_cuda_outputs_on_cpu",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].depth.u16.device = Device::cuda(0); },
       DM,
       {"frames[0].depth"}},
      {"second_frame_on_cuda",
       kDepthTargets,
       [](HmSetup& s) {
         s.frames.push_back(s.frames[0]);
         s.frames[1].depth.u16.device = Device::cuda(0);
       },
       DM,
       {"frames[1].depth"}},
      {"depth_scale_zero",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].depth.depth_scale = 0.0; },
       IA,
       {"frames[0].depth.depth_scale"}},
      {"depth_scale_negative",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].depth.depth_scale = -0.001; },
       IA,
       {"frames[0].depth.depth_scale"}},
      {"depth_scale_nan",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].depth.depth_scale = kNaN; },
       IA,
       {"frames[0].depth.depth_scale"}},
      {"fx_nan",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.fx = kNaN; },
       IA,
       {"frames[0].intrinsics.fx"}},
      {"fx_inf",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.fx = kInf; },
       IA,
       {"frames[0].intrinsics.fx"}},
      {"fx_zero",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.fx = 0.0; },
       IA,
       {"frames[0].intrinsics.fx"}},
      {"fx_negative",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.fx = -585.0; },
       IA,
       {"frames[0].intrinsics.fx"}},
      {"fy_nan",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.fy = kNaN; },
       IA,
       {"frames[0].intrinsics.fy"}},
      {"fy_inf",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.fy = -kInf; },
       IA,
       {"frames[0].intrinsics.fy"}},
      {"fy_zero",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.fy = 0.0; },
       IA,
       {"frames[0].intrinsics.fy"}},
      {"fy_negative",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.fy = -1.0; },
       IA,
       {"frames[0].intrinsics.fy"}},
      {"cx_nan",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.cx = kNaN; },
       IA,
       {"frames[0].intrinsics.cx"}},
      {"cx_inf",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.cx = kInf; },
       IA,
       {"frames[0].intrinsics.cx"}},
      {"cy_nan",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.cy = kNaN; },
       IA,
       {"frames[0].intrinsics.cy"}},
      {"cy_neg_inf",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].intrinsics.cy = -kInf; },
       IA,
       {"frames[0].intrinsics.cy"}},
      {"second_frame_fx_zero",
       kDepthTargets,
       [](HmSetup& s) {
         s.frames.push_back(s.frames[0]);
         s.frames[1].intrinsics.fx = 0.0;
       },
       IA,
       {"frames[1].intrinsics.fx"}},
      {"pose_rotation_scaled_1_01",
       kDepthTargets,
       [](HmSetup& s) { scale_pose(s, 1.01); },
       IA,
       {"frames[0].T_W_C"}},
      {"pose_rotation_scaled_1_0006",
       kDepthTargets,
       [](HmSetup& s) { scale_pose(s, 1.0006); },
       IA,
       {"frames[0].T_W_C"}},  // |R R^T - I| = 1.2e-3, just over the tolerance
      {"pose_shear",
       kDepthTargets,
       [](HmSetup& s) {
         Eigen::Matrix3d shear = Eigen::Matrix3d::Identity();
         shear(0, 1) = 0.01;
         s.frames[0].T_W_C.matrix().topLeftCorner<3, 3>() = s.frames[0].T_W_C.linear() * shear;
       },
       IA,
       {"frames[0].T_W_C"}},
      {"pose_reflection",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].T_W_C.matrix().col(0).head<3>() *= -1.0; },
       IA,
       {"frames[0].T_W_C"}},
      {"pose_rotation_nan",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].T_W_C.matrix()(1, 2) = kNaN; },
       IA,
       {"frames[0].T_W_C"}},
      {"pose_translation_inf",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].T_W_C.matrix()(2, 3) = kInf; },
       IA,
       {"frames[0].T_W_C"}},
      {"pose_last_row_not_0001",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].T_W_C.matrix()(3, 0) = 0.01; },
       IA,
       {"frames[0].T_W_C"}},
      {"pose_last_row_w_2",
       kDepthTargets,
       [](HmSetup& s) { s.frames[0].T_W_C.matrix()(3, 3) = 2.0; },
       IA,
       {"frames[0].T_W_C"}},
      {"second_frame_pose_not_rigid",
       kDepthTargets,
       [](HmSetup& s) {
         s.frames.push_back(s.frames[0]);
         s.frames[1].T_W_C.matrix().topLeftCorner<3, 3>() *= 1.01;
       },
       IA,
       {"frames[1].T_W_C"}},

      // ---- points (heightmap_from_points / make_heightmap(points, ...)) ----
      {"points_null", kPointTargets, [](HmSetup& s) { s.points.data = nullptr; }, NP, {"points_W"}},
      {"points_zero_rows",
       kPointTargets,
       [](HmSetup& s) { s.points.shape[0] = 0; },
       IA,
       {"points_W"}},
      {"points_four_columns",
       kPointTargets,
       [](HmSetup& s) {
         s.points = PointsView<const float>(points_xyz().data(), {kPoints, 4}, {4, 1});
       },
       SM,
       {"points_W"}},
      {"points_two_columns",
       kPointTargets,
       [](HmSetup& s) { s.points.shape[1] = 2; },
       SM,
       {"points_W"}},
      {"points_row_stride_zero",
       kPointTargets,
       [](HmSetup& s) { s.points.strides[0] = 0; },
       BS,
       {"points_W"}},
      {"points_row_stride_negative",
       kPointTargets,
       [](HmSetup& s) {
         s.points.data = points_xyz().data() + 3 * (kPoints - 1);
         s.points.strides[0] = -3;
       },
       BS,
       {"points_W"}},
      {"points_rows_overlap",
       kPointTargets,
       [](HmSetup& s) { s.points.strides[0] = 2; },
       BS,
       {"points_W"}},
      {"points_col_stride_zero",
       kPointTargets,
       [](HmSetup& s) { s.points.strides[1] = 0; },
       BS,
       {"points_W"}},
      {"points_over_2_pow_31",
       kPointTargets,
       [](HmSetup& s) {
         s.points.shape[0] = std::int64_t{1} << 31;
         s.point_mask = {};
       },
       RL,
       {"points_W"}},
      {"points_on_cuda_outputs_on_cpu",
       kPointTargets,
       [](HmSetup& s) { s.points.device = Device::cuda(0); },
       DM,
       {"points_W"}},
      {"point_mask_short",
       kPointTargets,
       [](HmSetup& s) { s.point_mask.shape[0] = kPoints - 1; },
       SM,
       {"point_mask"}},
      {"point_mask_long",
       kPointTargets,
       [](HmSetup& s) { s.point_mask.shape[0] = kPoints + 1; },
       SM,
       {"point_mask"}},
      {"point_mask_stride_zero",
       kPointTargets,
       [](HmSetup& s) { s.point_mask.strides[0] = 0; },
       BS,
       {"point_mask"}},
      {"point_mask_stride_negative",
       kPointTargets,
       [](HmSetup& s) {
         s.point_mask.data = points_mask().data() + (kPoints - 1);
         s.point_mask.strides[0] = -1;
       },
       BS,
       {"point_mask"}},
      {"point_mask_zero_length",
       kPointTargets,
       [](HmSetup& s) { s.point_mask.shape[0] = 0; },
       IA,
       {"point_mask"}},
      {"point_mask_on_other_device",
       kPointTargets,
       [](HmSetup& s) { s.point_mask.device = Device::cuda(0); },
       DM,
       {"point_mask"}},
  };
  return v;
}

std::vector<Param> heightmap_params() {
  std::vector<Param> out;
  for (const Case& c : heightmap_cases())
    for (Target t : {kFromDepth, kFromPoints, kMakeFromDepth, kMakeFromPoints})
      if (c.targets & t) out.push_back({c, t, std::string(target_name(t)) + "_" + c.name});
  return out;
}

class BadInputHeightmap : public ::testing::TestWithParam<Param> {};

TEST_P(BadInputHeightmap, ThrowsNamesArgumentAndWritesNothing) {
  const Param& p = GetParam();
  if (p.c.needs_no_gpu && Device::cuda(0).is_available())
    GTEST_SKIP() << "a CUDA device is present; this case needs Device::cuda(0) to be unavailable";
  HmSetup s;
  p.c.mutate(s);
  EXPECT_TRUE(ThrowsError([&] { run(p.target, s); }, p.c.code, p.c.needles));
  EXPECT_TRUE(s.outputs_untouched());
}

INSTANTIATE_TEST_SUITE_P(BadInput, BadInputHeightmap, ::testing::ValuesIn(heightmap_params()),
                         [](const ::testing::TestParamInfo<Param>& info) {
                           return info.param.name;
                         });

// ---- controls and inputs that must be accepted -------------------------------------------------

std::int64_t count_nonzero(const std::vector<std::uint8_t>& v, std::int64_t n) {
  std::int64_t k = 0;
  for (std::int64_t i = 0; i < n; ++i) k += v[i] != 0;
  return k;
}

// Asserts that a successful call wrote every cell of the spec's grid (no sentinel left in it), left
// the slack after the grid alone, and observed something.
void expect_written(const HmSetup& s, std::int64_t min_observed) {
  const std::int64_t n = s.cells();
  for (std::int64_t i = 0; i < n; ++i) {
    ASSERT_NE(s.height_buf[i], kSentinelF) << "cell " << i;
    ASSERT_TRUE(s.mask_buf[i] == 0 || s.mask_buf[i] == 1) << "cell " << i;
    ASSERT_TRUE(s.observed_buf[i] == 0 || s.observed_buf[i] == 1) << "cell " << i;
  }
  for (std::size_t i = static_cast<std::size_t>(n); i < s.height_buf.size(); ++i) {
    ASSERT_EQ(s.height_buf[i], kSentinelF) << "slack " << i;
    ASSERT_EQ(s.mask_buf[i], kSentinelB) << "slack " << i;
    ASSERT_EQ(s.observed_buf[i], kSentinelB) << "slack " << i;
  }
  EXPECT_GE(count_nonzero(s.observed_buf, n), min_observed);
}

TEST(BadInputControl, ValidDepthCallWritesEveryOutput) {
  HmSetup s;
  ASSERT_NO_THROW(heightmap_from_depth(s.frames, s.spec, s.out));
  EXPECT_FALSE(s.outputs_untouched());
  expect_written(s, 100);
  EXPECT_GT(count_nonzero(s.mask_buf, s.cells()), 0);  // the target box is seen
}

TEST(BadInputControl, ValidPointsCallWritesEveryOutput) {
  HmSetup s;
  ASSERT_NO_THROW(heightmap_from_points(s.points, s.point_mask, s.spec, s.out));
  EXPECT_FALSE(s.outputs_untouched());
  expect_written(s, 100);
  EXPECT_GT(count_nonzero(s.mask_buf, s.cells()), 0);
}

TEST(BadInputControl, ValidMakeHeightmapCallsSucceed) {
  HmSetup s;
  Heightmap a, b;
  ASSERT_NO_THROW(a = make_heightmap(s.frames, s.spec));
  ASSERT_NO_THROW(b = make_heightmap(s.points, s.point_mask, s.spec));
  EXPECT_GT(count_nonzero(a.observed, s.cells()), 100);
  EXPECT_GT(count_nonzero(b.observed, s.cells()), 100);
}

// The 7-Scenes / KinectFusion poses are orthonormal only to about 1.6e-4: they must be accepted.
TEST(BadInputAccepted, SlightlyNonOrthonormalPose) {
  HmSetup s;
  Eigen::Matrix3d E;
  E << 8.0e-5, 2.0e-5, -1.0e-5, 2.0e-5, -6.0e-5, 3.0e-5, -1.0e-5, 3.0e-5, 4.0e-5;
  const Eigen::Matrix3d R = (Eigen::Matrix3d::Identity() + E) * s.frames[0].T_W_C.linear();
  s.frames[0].T_W_C.matrix().topLeftCorner<3, 3>() = R;
  const double err = (R * R.transpose() - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
  ASSERT_GT(err, 1.5e-4);
  ASSERT_LT(err, 1.7e-4);
  EXPECT_TRUE(is_rigid(s.frames[0].T_W_C));
  ASSERT_NO_THROW(heightmap_from_depth(s.frames, s.spec, s.out));
  expect_written(s, 100);
}

// The real 7-Scenes poses (camera-to-world, from KinectFusion) are all accepted.
TEST(BadInputAccepted, SevenScenesPoses) {
  const std::string dir = testdata::sevenscenes_dir();
  if (dir.empty())
    GTEST_SKIP() << "7-Scenes frames not found under PILEKIT_DATA=" << testdata::data_dir();
  const auto frames = testdata::load_rgbd_folder(dir, 8);
  ASSERT_FALSE(frames.empty());
  const CameraIntrinsics K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
  double worst = 0.0;
  for (const auto& fr : frames) {
    const Eigen::Matrix3d R = fr.T_W_C.linear();
    worst =
        std::max(worst, (R * R.transpose() - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff());
    EXPECT_TRUE(is_rigid(fr.T_W_C)) << fr.stem;
    HeightmapSpec spec;
    spec.center_x = fr.T_W_C.translation().x();
    spec.center_y = fr.T_W_C.translation().y();
    spec.cell_size = 0.02;
    spec.rows = spec.cols = 64;
    spec.z_min = -3.0;
    spec.z_max = 3.0;
    std::vector<float> h(64 * 64, kSentinelF);
    EXPECT_NO_THROW(heightmap_from_depth({DepthFrame{DepthImage(fr.view()), {}, K, fr.T_W_C}}, spec,
                                         {image_view(h.data(), 64, 64), {}, {}}))
        << fr.stem;
    EXPECT_FALSE(AllFloatsAre(h, kSentinelF, "height")) << fr.stem;
  }
  EXPECT_GT(worst, 1e-5) << "the poses are expected to be slightly non-orthonormal";
  std::cout << "worst |R R^T - I| over the first " << frames.size() << " 7-Scenes poses: " << worst
            << "\n";
}

TEST(BadInputAccepted, PoseJustInsideTolerance) {
  HmSetup s;
  scale_pose(s, 1.0004);  // |R R^T - I| = 8e-4 <= 1e-3
  ASSERT_NO_THROW(heightmap_from_depth(s.frames, s.spec, s.out));
  expect_written(s, 100);
}

TEST(BadInputAccepted, OptionalViewsLeftOutAndStridedOutputs) {
  HmSetup s;
  s.frames[0].mask = {};
  s.out.mask = {};
  s.out.observed = {};
  // Height written into every second column of a wider buffer.
  std::vector<float> wide(static_cast<std::size_t>(2 * s.cells()), kSentinelF);
  s.out.height = ImageView<float>(wide.data(), {s.spec.rows, s.spec.cols}, {2 * s.spec.cols, 2});
  ASSERT_NO_THROW(heightmap_from_depth(s.frames, s.spec, s.out));
  for (int r = 0; r < s.spec.rows; ++r)
    for (int c = 0; c < s.spec.cols; ++c) {
      ASSERT_NE(wide[r * 2 * s.spec.cols + 2 * c], kSentinelF);
      ASSERT_EQ(wide[r * 2 * s.spec.cols + 2 * c + 1], kSentinelF);
    }
  EXPECT_TRUE(AllBytesAre(s.mask_buf, kSentinelB, "unused mask buffer"));
  EXPECT_TRUE(AllBytesAre(s.observed_buf, kSentinelB, "unused observed buffer"));
  HmSetup p;
  p.point_mask = {};
  ASSERT_NO_THROW(heightmap_from_points(p.points, p.point_mask, p.spec, p.out));
  expect_written(p, 100);
  EXPECT_EQ(count_nonzero(p.mask_buf, p.cells()), 0);  // no point mask: no target cells
}

// ---- heightmap_difference ---------------------------------------------------------------------

constexpr int kDRows = 12, kDCols = 16;

struct DiffSetup {
  std::vector<float> before, after;
  std::vector<std::uint8_t> ex_before, ex_after, changed_buf;
  ImageView<const float> vb, va;
  ImageView<const std::uint8_t> veb, vea;
  ImageView<std::uint8_t> vchanged;
  double cell_size = 0.004, threshold = 0.01;

  DiffSetup() {
    const std::size_t n = 2 * kDRows * kDCols;  // slack so that mis-shaped views stay in bounds
    before.assign(n, 0.1f);
    after = before;
    for (std::size_t i = 0; i < n; i += 5) after[i] = 0.2f;
    ex_before.assign(n, 0);
    ex_after.assign(n, 0);
    ex_before[3] = 1;
    changed_buf.assign(n, kSentinelB);
    vb = image_view<const float>(before.data(), kDRows, kDCols);
    va = image_view<const float>(after.data(), kDRows, kDCols);
    veb = image_view<const std::uint8_t>(ex_before.data(), kDRows, kDCols);
    vea = image_view<const std::uint8_t>(ex_after.data(), kDRows, kDCols);
    vchanged = image_view(changed_buf.data(), kDRows, kDCols);
  }
  DiffSetup(const DiffSetup&) = delete;
  DiffSetup& operator=(const DiffSetup&) = delete;
  HeightmapDifference run() const {
    return heightmap_difference(vb, va, veb, vea, cell_size, threshold, vchanged);
  }
};

struct DiffCase {
  std::string name;
  std::function<void(DiffSetup&)> mutate;
  ErrorCode code;
  std::vector<std::string> needles;
  bool needs_no_gpu = false;
};
void PrintTo(const DiffCase& c, std::ostream* os) { *os << c.name; }

std::vector<DiffCase> difference_cases() {
  const ErrorCode IA = ErrorCode::kInvalidArgument, NP = ErrorCode::kNullPointer,
                  BS = ErrorCode::kBadStride, SM = ErrorCode::kShapeMismatch,
                  DM = ErrorCode::kDeviceMismatch;
  return {
      {"before_null", [](DiffSetup& s) { s.vb.data = nullptr; }, NP, {"before"}},
      {"after_null", [](DiffSetup& s) { s.va.data = nullptr; }, NP, {"after"}},
      {"before_zero_rows", [](DiffSetup& s) { s.vb.shape[0] = 0; }, IA, {"before"}},
      {"after_rows_mismatch", [](DiffSetup& s) { s.va.shape[0] += 1; }, SM, {"after"}},
      {"after_cols_mismatch", [](DiffSetup& s) { s.va.shape[1] -= 1; }, SM, {"after"}},
      {"before_larger_than_rest",
       [](DiffSetup& s) { s.vb.shape[1] += 1, s.vb.strides[0] += 1; },
       SM,
       {"after"}},
      {"exclude_before_mismatch",
       [](DiffSetup& s) { s.veb.shape[0] -= 1; },
       SM,
       {"exclude_before"}},
      {"exclude_after_mismatch",
       [](DiffSetup& s) { s.vea.shape[1] += 1, s.vea.strides[0] += 1; },
       SM,
       {"exclude_after"}},
      {"changed_mask_mismatch",
       [](DiffSetup& s) { s.vchanged.shape[0] += 1; },
       SM,
       {"changed_mask"}},
      {"before_row_stride_negative",
       [](DiffSetup& s) {
         s.vb.data = s.before.data() + (kDRows - 1) * kDCols;
         s.vb.strides[0] = -kDCols;
       },
       BS,
       {"before"}},
      {"after_rows_overlap", [](DiffSetup& s) { s.va.strides[0] = kDCols - 1; }, BS, {"after"}},
      {"changed_mask_row_stride_zero",
       [](DiffSetup& s) { s.vchanged.strides[0] = 0; },
       BS,
       {"changed_mask"}},
      {"exclude_after_col_stride_zero",
       [](DiffSetup& s) { s.vea.strides[1] = 0; },
       BS,
       {"exclude_after"}},
      {"threshold_negative", [](DiffSetup& s) { s.threshold = -0.01; }, IA, {"threshold"}},
      {"threshold_nan", [](DiffSetup& s) { s.threshold = kNaN; }, IA, {"threshold"}},
      {"threshold_inf", [](DiffSetup& s) { s.threshold = kInf; }, IA, {"threshold"}},
      {"cell_size_zero", [](DiffSetup& s) { s.cell_size = 0.0; }, IA, {"cell_size"}},
      {"cell_size_negative", [](DiffSetup& s) { s.cell_size = -0.004; }, IA, {"cell_size"}},
      {"cell_size_nan", [](DiffSetup& s) { s.cell_size = kNaN; }, IA, {"cell_size"}},
      {"after_on_other_device", [](DiffSetup& s) { s.va.device = Device::cuda(0); }, DM, {"after"}},
      {"exclude_before_on_other_device",
       [](DiffSetup& s) { s.veb.device = Device::cuda(0); },
       DM,
       {"exclude_before"}},
      {"changed_mask_on_other_device",
       [](DiffSetup& s) { s.vchanged.device = Device::cuda(0); },
       DM,
       {"changed_mask"}},
      {"everything_on_unavailable_cuda",
       [](DiffSetup& s) {
         s.vb.device = s.va.device = s.veb.device = s.vea.device = s.vchanged.device =
             Device::cuda(0);
       },
       ErrorCode::kDeviceUnavailable,
       {"before", "cuda:0"},
       true},
  };
}

class BadInputDifference : public ::testing::TestWithParam<DiffCase> {};

TEST_P(BadInputDifference, ThrowsNamesArgumentAndWritesNothing) {
  const DiffCase& c = GetParam();
  if (c.needs_no_gpu && Device::cuda(0).is_available())
    GTEST_SKIP() << "a CUDA device is present; this case needs Device::cuda(0) to be unavailable";
  DiffSetup s;
  c.mutate(s);
  EXPECT_TRUE(ThrowsError([&] { (void)s.run(); }, c.code, c.needles));
  EXPECT_TRUE(AllBytesAre(s.changed_buf, kSentinelB, "changed_mask buffer"));
}

INSTANTIATE_TEST_SUITE_P(BadInput, BadInputDifference, ::testing::ValuesIn(difference_cases()),
                         [](const ::testing::TestParamInfo<DiffCase>& info) {
                           return info.param.name;
                         });

TEST(BadInputControl, ValidDifferenceWritesChangedMask) {
  DiffSetup s;
  HeightmapDifference d;
  ASSERT_NO_THROW(d = s.run());
  EXPECT_FALSE(AllBytesAre(s.changed_buf, kSentinelB, "changed_mask buffer"));
  EXPECT_GT(d.changed_cells, 0);
  EXPECT_EQ(d.compared_cells, kDRows * kDCols - 1);
  for (int i = 0; i < kDRows * kDCols; ++i)
    ASSERT_TRUE(s.changed_buf[i] == 0 || s.changed_buf[i] == 1) << i;
  for (std::size_t i = kDRows * kDCols; i < s.changed_buf.size(); ++i)
    ASSERT_EQ(s.changed_buf[i], kSentinelB);
  // A zero threshold is allowed (every cell that differs at all counts).
  s.threshold = 0.0;
  ASSERT_NO_THROW(d = s.run());
  EXPECT_GT(d.changed_cells, 0);
}

// ---- fill_heightmap_holes ---------------------------------------------------------------------

constexpr int kFRows = 12, kFCols = 16;

struct FillSetup {
  std::vector<float> height;
  std::vector<std::uint8_t> observed;
  ImageView<float> vh;
  ImageView<const std::uint8_t> vo;

  FillSetup() {
    const std::size_t n = 2 * kFRows * kFCols;
    height.assign(n, kSentinelF);
    observed.assign(n, 1);
    for (int r = 0; r < kFRows; ++r)
      for (int c = 0; c < kFCols; ++c) height[r * kFCols + c] = 0.1f + 0.002f * r - 0.001f * c;
    for (int r = 4; r < 8; ++r)
      for (int c = 5; c < 10; ++c)
        height[r * kFCols + c] = 0.0f, observed[r * kFCols + c] = 0;  // enclosed hole
    vh = image_view(height.data(), kFRows, kFCols);
    vo = image_view<const std::uint8_t>(observed.data(), kFRows, kFCols);
  }
  FillSetup(const FillSetup&) = delete;
  FillSetup& operator=(const FillSetup&) = delete;
};

struct FillCase {
  std::string name;
  std::function<void(FillSetup&)> mutate;
  ErrorCode code;
  std::vector<std::string> needles;
};
void PrintTo(const FillCase& c, std::ostream* os) { *os << c.name; }

std::vector<FillCase> fill_cases() {
  const ErrorCode IA = ErrorCode::kInvalidArgument, NP = ErrorCode::kNullPointer,
                  BS = ErrorCode::kBadStride, SM = ErrorCode::kShapeMismatch,
                  DM = ErrorCode::kDeviceMismatch;
  return {
      {"observed_rows_mismatch", [](FillSetup& s) { s.vo.shape[0] += 1; }, SM, {"observed"}},
      {"observed_cols_mismatch", [](FillSetup& s) { s.vo.shape[1] -= 1; }, SM, {"observed"}},
      {"height_null", [](FillSetup& s) { s.vh.data = nullptr; }, NP, {"height"}},
      {"observed_null", [](FillSetup& s) { s.vo.data = nullptr; }, NP, {"observed"}},
      {"height_zero_cols", [](FillSetup& s) { s.vh.shape[1] = 0; }, IA, {"height"}},
      {"height_row_stride_zero", [](FillSetup& s) { s.vh.strides[0] = 0; }, BS, {"height"}},
      {"height_rows_overlap", [](FillSetup& s) { s.vh.strides[0] = kFCols - 1; }, BS, {"height"}},
      {"observed_row_stride_negative",
       [](FillSetup& s) {
         s.vo.data = s.observed.data() + (kFRows - 1) * kFCols;
         s.vo.strides[0] = -kFCols;
       },
       BS,
       {"observed"}},
      {"observed_on_other_device",
       [](FillSetup& s) { s.vo.device = Device::cuda(0); },
       DM,
       {"observed"}},
      // an observed rim cell that is not finite would make the whole hole NaN (a review)
      {"rim_height_nan", [](FillSetup& s) { s.height[4 * kFCols + 4] = NAN; }, IA,
       {"height(4, 4)", "not finite"}},
      {"rim_height_inf", [](FillSetup& s) { s.height[8 * kFCols + 7] = INFINITY; }, IA,
       {"height(8, 7)"}},
      // Host views only (supports(kHeightmapFillHoles, cuda) is false), whether or not a GPU
      // exists.
      {"views_on_cuda",
       [](FillSetup& s) {
         s.vh.device = Device::cuda(0);
         s.vo.device = Device::cuda(0);
       },
       ErrorCode::kUnsupported,
       {"height", "cuda:0"}},
  };
}

class BadInputFillHoles : public ::testing::TestWithParam<FillCase> {};

TEST_P(BadInputFillHoles, ThrowsNamesArgumentAndWritesNothing) {
  const FillCase& c = GetParam();
  FillSetup s;
  c.mutate(s);
  const std::vector<float> height_before = s.height;
  const std::vector<std::uint8_t> observed_before = s.observed;
  EXPECT_TRUE(ThrowsError([&] { (void)fill_heightmap_holes(s.vh, s.vo); }, c.code, c.needles));
  ASSERT_EQ(s.height.size(), height_before.size());
  EXPECT_EQ(std::memcmp(s.height.data(), height_before.data(), s.height.size() * sizeof(float)), 0)
      << "height modified on bad input";
  EXPECT_EQ(s.observed, observed_before);
}

INSTANTIATE_TEST_SUITE_P(BadInput, BadInputFillHoles, ::testing::ValuesIn(fill_cases()),
                         [](const ::testing::TestParamInfo<FillCase>& info) {
                           return info.param.name;
                         });

TEST(BadInputControl, ValidFillHolesModifiesHeight) {
  FillSetup s;
  const std::vector<float> height_before = s.height;
  std::int64_t filled = -1;
  ASSERT_NO_THROW(filled = fill_heightmap_holes(s.vh, s.vo));
  EXPECT_EQ(filled, 4 * 5);
  EXPECT_NE(s.height, height_before);
  EXPECT_NEAR(s.height[5 * kFCols + 7], 0.1f + 0.002f * 5 - 0.001f * 7,
              1e-5);  // the plane, reproduced
}

}  // namespace

// z_min / z_max are float32 in the kernels: out of its range, or equal once rounded, is refused
// (found by a review: -1e39 gave +inf heights, z_min + 1e-10 an empty heightmap); a float32 depth
// image does not use depth_scale, so its value does not matter.
TEST(BadInputFloat32Range, HeightRangeAndUnusedDepthScale) {
  const auto s = pilekit::testdata::make_synthetic_scene(1, 60, 80);
  std::vector<float> h(128 * 128, -7.0f);
  const pilekit::HeightmapOutput out{pilekit::image_view(h.data(), 128, 128), {}, {}};
  const pilekit::DepthFrame frame{pilekit::DepthImage(s.depth_u16()), {}, s.K, s.T_W_C};
  for (const auto& zz : {std::pair<double, double>{-1e39, 0.3}, {0.1, 0.1 + 1e-10}}) {
    pilekit::HeightmapSpec spec = pilekit::HeightmapSpec::safepicking(0, 0);
    spec.z_min = zz.first;
    spec.z_max = zz.second;
    EXPECT_TRUE(
        pilekit::testdata::ThrowsError([&] { pilekit::heightmap_from_depth({frame}, spec, out); },
                                       pilekit::ErrorCode::kInvalidArgument, "spec.z_m"))
        << zz.first << " " << zz.second;
    for (float v : h) ASSERT_EQ(v, -7.0f);
  }
  pilekit::DepthImage f32(pilekit::image_view<const float>(s.depth_m.data(), s.rows, s.cols));
  f32.depth_scale = 0;
  EXPECT_NO_THROW(pilekit::heightmap_from_depth({pilekit::DepthFrame{f32, {}, s.K, s.T_W_C}},
                                                pilekit::HeightmapSpec::safepicking(0, 0), out));
}

// Values that are valid doubles but under- or overflow the float32 kernels are refused too.
TEST(BadInputFloat32Range, RefusedWithNamedArgumentAndNoWrite) {
  const auto s = pilekit::testdata::make_synthetic_scene(1, 60, 80);
  const pilekit::HeightmapSpec good = pilekit::HeightmapSpec::safepicking(0, 0);
  struct Case {
    const char* what;
    double fx, cx, scale, tx, cell;
  } cases[] = {
      {"fx tiny", 1e-300, 40, 0.001, 0, 0.004},           {"cx huge", 500, 1e300, 0.001, 0, 0.004},
      {"scale tiny", 500, 40, 1e-300, 0, 0.004},          {"scale huge", 500, 40, 1e300, 0, 0.004},
      {"translation huge", 500, 40, 0.001, 1e300, 0.004}, {"cell tiny", 500, 40, 0.001, 0, 1e-40}};
  for (const Case& c : cases) {
    pilekit::CameraIntrinsics K{c.fx, c.fx, c.cx, 30};
    pilekit::Transform T = s.T_W_C;
    T.translation().x() = c.tx;
    pilekit::HeightmapSpec spec = good;
    spec.cell_size = c.cell;
    std::vector<float> h(128 * 128, -7.0f);
    try {
      pilekit::heightmap_from_depth(
          {pilekit::DepthFrame{pilekit::DepthImage(s.depth_u16(), c.scale), {}, K, T}}, spec,
          {pilekit::image_view(h.data(), 128, 128), {}, {}});
      ADD_FAILURE() << c.what << ": accepted";
    } catch (const pilekit::Error& e) {
      EXPECT_EQ(e.code(), pilekit::ErrorCode::kInvalidArgument) << c.what;
      const std::string msg = e.what();
      EXPECT_TRUE(msg.find("frames[0]") != std::string::npos ||
                  msg.find("spec.cell_size") != std::string::npos)
          << c.what << ": " << msg;
    }
    for (float v : h) ASSERT_EQ(v, -7.0f) << c.what;
  }
}

// An empty cloud is the documented kInvalidArgument, also from an empty std::vector (whose
// data() is null: it came back as kNullPointer; found by a review).
TEST(HeightmapBadInput, EmptyCloudFromAnEmptyVectorIsInvalidArgument) {
  const HeightmapSpec spec = HeightmapSpec::reorientbot(0, 0);
  const std::vector<float> none;
  EXPECT_TRUE(
      ThrowsError([&] { make_heightmap(points_view<const float>(none.data(), 0), {}, spec); },
                  ErrorCode::kInvalidArgument, "points_W is empty"));
}

// Heights -0 and +0 are equal: a masked point at z = -0 beside an unmasked one at +0 sets the
// cell's mask bit (masked points win ties), and the stored height is +0. ordered_bits ranked -0
// below +0 before (found by a review). Pairs at the start (vector lanes) and at the end (the
// scalar tail) of a 33-point cloud.
TEST(HeightmapBadInput, NegativeZeroHeightTiesWithPositiveZero) {
  const HeightmapSpec spec = HeightmapSpec::reorientbot(0, 0);
  std::vector<float> xyz(33 * 3, 0.0f);
  std::vector<std::uint8_t> mask(33, 0);
  for (int i = 0; i < 33; ++i) xyz[3 * i + 2] = 0.25f;  // filler: one cell, z = 0.25, unmasked
  for (int i = 0; i < 33; ++i) xyz[3 * i] = 0.1f, xyz[3 * i + 1] = 0.002f;
  // cell A (x = -0.102): masked -0 first, unmasked +0 second; cell B (x = 0.202): the other order
  xyz[0] = -0.102f, xyz[2] = -0.0f, mask[0] = 1;
  xyz[3] = -0.102f, xyz[5] = 0.0f;
  xyz[31 * 3] = 0.202f, xyz[31 * 3 + 2] = 0.0f;
  xyz[32 * 3] = 0.202f, xyz[32 * 3 + 2] = -0.0f, mask[32] = 1;
  // in every rounding mode (v + 0 stays -0 when rounding down; found by the diff review)
  const int before = std::fegetround();
  for (int mode : {FE_TONEAREST, FE_DOWNWARD, FE_UPWARD, FE_TOWARDZERO}) {
    ASSERT_EQ(std::fesetround(mode), 0);
    const Heightmap h = make_heightmap(points_view<const float>(xyz.data(), 33),
                                       array_view<const std::uint8_t>(mask.data(), 33), spec);
    std::fesetround(before);
    // cell of (x, 0.002): mid-cell coordinates, so float rounding cannot move them
    const auto cell = [&](float x) {
      const double x_min = spec.center_x - spec.cols * spec.cell_size / 2;
      const double y_min = spec.center_y - spec.rows * spec.cell_size / 2;
      return static_cast<int>(std::floor((0.002 - y_min) / spec.cell_size)) * spec.cols +
             static_cast<int>(std::floor((x - x_min) / spec.cell_size));
    };
    for (float x : {-0.102f, 0.202f}) {
      const int c = cell(x);
      EXPECT_EQ(h.observed[c], 1) << x << " mode " << mode;
      EXPECT_EQ(h.mask[c], 1) << x << " mode " << mode;
      EXPECT_EQ(h.height[c], 0.0f) << x;
      EXPECT_FALSE(std::signbit(h.height[c])) << x << " mode " << mode;
    }
  }
}
