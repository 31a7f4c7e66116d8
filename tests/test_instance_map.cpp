// InstanceMap (per-object occupancy fusion + mask tracking) and surrounding grids on a synthetic
// pile of boxes rendered with known instance masks from several views; the grids vs the scalar
// references; bad input (error code + map unchanged).

#include <gtest/gtest.h>
#include <hwy/targets.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <set>
#include <string>

#include "backends/cpu/cpu_info.hpp"
#include "reference/occupancy_reference.hpp"
#include "support/data.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"
#include "support/simd_targets.hpp"

using namespace pilekit;
using testdata::ThrowsError;

namespace {

/// A pile of axis-aligned boxes on the table z = 0, seen by one camera: float depth (metres) and
/// labels (box k -> k + 1, table 0, mask borders within `erode` px of another label ->
/// uncertain = -1).
struct LabelledView {
  int rows = 240, cols = 320;
  CameraIntrinsics K{290, 290, 159.5, 119.5};
  Transform T_W_C;
  std::vector<float> depth;
  std::vector<std::int32_t> labels;
};

std::vector<testdata::Box> pile() {
  return {{-0.12, -0.08, 0.05, 0.04, 0.10},
          {0.02, -0.10, 0.04, 0.06, 0.06},
          {0.13, 0.02, 0.05, 0.05, 0.14},
          {-0.05, 0.10, 0.06, 0.035, 0.08},
          {0.08, 0.14, 0.035, 0.035, 0.05}};
}

LabelledView render(const std::vector<testdata::Box>& boxes, const Eigen::Vector3d& eye,
                    int erode = 2) {
  LabelledView v;
  v.T_W_C = testdata::look_at(eye, Eigen::Vector3d(0, 0, 0.04));
  v.depth.assign(v.rows * v.cols, 0.0f);
  std::vector<std::int32_t> raw(v.rows * v.cols, 0);
  const Eigen::Matrix3d R = v.T_W_C.linear();
  const Eigen::Vector3d o = v.T_W_C.translation();
  for (int r = 0; r < v.rows; ++r)
    for (int c = 0; c < v.cols; ++c) {
      const Eigen::Vector3d dc((c - v.K.cx) / v.K.fx, (r - v.K.cy) / v.K.fy, 1.0);
      const Eigen::Vector3d d = R * dc;
      double best = 1e9;
      int label = -2;
      if (d.z() < 0) {
        const double t = -o.z() / d.z();
        if (t < best) best = t, label = 0;
      }
      for (std::size_t k = 0; k < boxes.size(); ++k) {
        const auto& b = boxes[k];
        const double lo[3] = {b.cx - b.hx, b.cy - b.hy, 0.0},
                     hi[3] = {b.cx + b.hx, b.cy + b.hy, b.top};
        double t0 = 0, t1 = 1e9;
        bool ok = true;
        for (int a = 0; a < 3 && ok; ++a) {
          if (std::abs(d[a]) < 1e-12) {
            ok = o[a] >= lo[a] && o[a] <= hi[a];
            continue;
          }
          double ta = (lo[a] - o[a]) / d[a], tb = (hi[a] - o[a]) / d[a];
          if (ta > tb) std::swap(ta, tb);
          t0 = std::max(t0, ta);
          t1 = std::min(t1, tb);
          ok = t0 <= t1;
        }
        if (ok && t0 < best) best = t0, label = static_cast<int>(k) + 1;
      }
      if (label == -2) continue;
      v.depth[r * v.cols + c] = static_cast<float>(best);  // dc.z = 1: t is the depth along z
      raw[r * v.cols + c] = label;
    }
  v.labels = raw;
  for (int r = 0; r < v.rows; ++r)
    for (int c = 0; c < v.cols; ++c) {
      const int l = raw[r * v.cols + c];
      if (l == 0) continue;
      bool border = false;
      for (int dr = -erode; dr <= erode && !border; ++dr)
        for (int dc = -erode; dc <= erode && !border; ++dc) {
          const int rr = r + dr, cc = c + dc;
          if (rr < 0 || cc < 0 || rr >= v.rows || cc >= v.cols) continue;
          border = raw[rr * v.cols + cc] != l;
        }
      if (border) v.labels[r * v.cols + c] = -1;
    }
  return v;
}

InstanceMapConfig pile_config() {
  InstanceMapConfig c;
  c.background.voxel_size = 0.01;
  c.background.origin = Eigen::Vector3d(-0.4, -0.4, -0.1);
  return c;
}

InstanceFrame frame_of(const LabelledView& v, int n_labels, std::vector<int> classes = {}) {
  InstanceFrame f;
  f.depth = DepthImage(image_view(v.depth.data(), v.rows, v.cols));
  f.labels = image_view(v.labels.data(), v.rows, v.cols);
  if (classes.empty())
    for (int l = 0; l < n_labels; ++l) classes.push_back(l % 3);
  f.class_ids = classes;
  f.intrinsics = v.K;
  f.T_W_C = v.T_W_C;
  return f;
}

/// A camera sweeping an arc around the pile (azimuth -120 .. +60 degrees in 30 degree steps, as a
/// hand-held or arm-mounted camera moves between frames), 0.45 m out and 0.5 m up.
std::vector<Eigen::Vector3d> eyes() {
  std::vector<Eigen::Vector3d> e;
  for (int k = 0; k < 7; ++k) {
    const double az = (-120.0 + 30.0 * k) * M_PI / 180.0;
    e.emplace_back(0.45 * std::cos(az), 0.45 * std::sin(az), 0.5);
  }
  return e;
}

bool same_voxels(const std::vector<OccupancyVoxel>& a, const std::vector<OccupancyVoxel>& b) {
  if (a.size() != b.size()) return false;
  for (std::size_t i = 0; i < a.size(); ++i)
    if (a[i].key != b[i].key || std::memcmp(&a[i].log_odds, &b[i].log_odds, 4) != 0) return false;
  return true;
}

}  // namespace

TEST(InstanceMap, EveryObjectGetsExactlyOneIdAcrossViews) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMap map(pile_config());
  std::vector<std::set<int>> ids_of_box(n);
  for (const Eigen::Vector3d& eye : eyes()) {
    const LabelledView v = render(boxes, eye);
    const InstanceFusionResult r = map.integrate(frame_of(v, n));
    ASSERT_EQ(r.instance_of_label.size(), static_cast<std::size_t>(n));
    for (int k = 0; k < n; ++k) {
      if (r.instance_of_label[k] >= 0) ids_of_box[k].insert(r.instance_of_label[k]);
      if (getenv("PK_DEBUG"))
        printf("box %d -> %d iou %.3f cov %.3f created %d\n", k, r.instance_of_label[k], r.iou[k],
               r.coverage[k], r.created[k]);
    }
  }
  std::set<int> all;
  for (int k = 0; k < n; ++k) {
    EXPECT_EQ(ids_of_box[k].size(), 1u) << "box " << k;
    if (!ids_of_box[k].empty()) all.insert(*ids_of_box[k].begin());
  }
  EXPECT_EQ(all.size(), static_cast<std::size_t>(n)) << "boxes share an instance";
  EXPECT_EQ(map.instance_count(), n);
  for (int k = 0; k < n; ++k) EXPECT_EQ(map.class_of(*ids_of_box[k].begin()), k % 3);
  // Each instance grid's occupied voxels lie on or in its box (1 voxel tolerance).
  for (int k = 0; k < n; ++k) {
    const OccupancyMap& g = map.instance(*ids_of_box[k].begin());
    const auto& b = boxes[k];
    std::int64_t occ = 0, outside = 0;
    for (const OccupancyVoxel& v : g.observed_voxels()) {
      if (g.state_at(v.key) != VoxelState::kOccupied) continue;
      ++occ;
      const Eigen::Vector3d c = g.center_of(v.key);
      const double tol = 0.011;
      if (std::abs(c.x() - b.cx) > b.hx + tol || std::abs(c.y() - b.cy) > b.hy + tol ||
          c.z() < -tol || c.z() > b.top + tol)
        ++outside;
    }
    EXPECT_GT(occ, 20) << "box " << k;
    EXPECT_EQ(outside, 0) << "box " << k;
  }
}

// A mask none of whose pixels has a depth fuses nothing: -1, no instance created (the others as
// usual); with its depth back it gets an instance.
TEST(InstanceMap, MaskWithoutDepthGetsNoInstance) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMap map(pile_config());
  LabelledView v = render(boxes, eyes()[0]);
  std::int64_t blanked = 0;
  for (std::size_t k = 0; k < v.labels.size(); ++k)
    if (v.labels[k] == 2) v.depth[k] = 0.0f, ++blanked;
  ASSERT_GT(blanked, 100);
  const InstanceFusionResult r = map.integrate(frame_of(v, n));
  EXPECT_EQ(r.instance_of_label[1], -1);
  EXPECT_EQ(r.created[1], 0);
  for (int k = 0; k < n; ++k)
    if (k != 1) EXPECT_GE(r.instance_of_label[k], 0) << k;
  EXPECT_EQ(map.instance_count(), n - 1);
  const InstanceFusionResult r2 = map.integrate(frame_of(render(boxes, eyes()[0]), n));
  EXPECT_GE(r2.instance_of_label[1], 0);
  EXPECT_EQ(r2.created[1], 1);
  EXPECT_EQ(map.instance_count(), n);
}

// A mask whose depths all lie beyond max_range fuses nothing either: -1 in every frame (it once
// made a new, empty instance each frame, which no later frame could match).
TEST(InstanceMap, MaskBeyondMaxRangeGetsNoInstance) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMapConfig cfg = pile_config();
  cfg.max_range = 1.0;
  InstanceMap map(cfg);
  LabelledView v = render(boxes, eyes()[0]);
  std::int64_t moved = 0;
  for (std::size_t k = 0; k < v.labels.size(); ++k)
    if (v.labels[k] == 2 && v.depth[k] > 0) v.depth[k] += 1.0f, ++moved;
  ASSERT_GT(moved, 100);
  for (int frame = 0; frame < 3; ++frame) {
    const InstanceFusionResult r = map.integrate(frame_of(v, n));
    EXPECT_EQ(r.instance_of_label[1], -1) << "frame " << frame;
    EXPECT_EQ(r.created[1], 0) << "frame " << frame;
    for (int k = 0; k < n; ++k)
      if (k != 1) EXPECT_GE(r.instance_of_label[k], 0) << k;
    EXPECT_EQ(map.instance_count(), n - 1) << "frame " << frame;
  }
}

// Nor does a mask whose points lie outside the instance grids' key range (2^20 voxels from the
// origin: 10.5 m at 1e-5 m voxels): their updates skip such points, so an instance made for them
// had no voxel, and a new one came every frame. The background still takes the rays.
// A point at max_range to within float rounding is an end point in both grids or in neither:
// the instance side used to compare world metres (|p - t|^2 <= max_range^2) and the background
// voxel units (|q - q0|^2 > (max_range / s)^2), rounded differently, so some depths made an
// instance hit whose background voxel stayed unknown, or the other way round (a review
// finding: on the old code 9 of these 25 cameras and ranges disagreed at one to three
// depths, either way). One pixel at the principal point, depths 64 float steps either side of
// max_range.
TEST(InstanceMap, PointsAtMaxRangeAreEndPointsInBothGridsOrNeither) {
  InstanceMapConfig cfg;
  cfg.background.voxel_size = 0.01;
  cfg.pixel_stride = 1;
  CameraIntrinsics K;
  K.fx = K.fy = 500;
  K.cx = K.cy = 0;
  const std::int32_t label = 1;
  int in = 0, out = 0;
  for (int trial = 0; trial < 25; ++trial) {
    Transform T = Transform::Identity();
    T.translation() = Eigen::Vector3d(0.1235, 0.0565, 0.0131 + 0.0377 * trial);
    cfg.max_range = 0.7 + 0.0173 * trial;
    float z = static_cast<float>(cfg.max_range);
    for (int k = 0; k < 64; ++k) z = std::nextafter(z, 0.0f);
    for (int k = 0; k < 128; ++k, z = std::nextafter(z, 2.0f)) {
      InstanceMap map(cfg);
      InstanceFrame f;
      f.depth = DepthImage(image_view<const float>(&z, 1, 1));
      f.labels = image_view<const std::int32_t>(&label, 1, 1);
      f.class_ids = {3};
      f.intrinsics = K;
      f.T_W_C = T;
      const InstanceFusionResult r = map.integrate(f);
      const bool instance_hit = r.instance_of_label[0] >= 0;
      const Eigen::Vector3d p = T.translation() + Eigen::Vector3d(0, 0, z);
      const bool background_end = map.background().state(p) != VoxelState::kUnknown;
      EXPECT_EQ(instance_hit, background_end) << "trial " << trial << ", step " << k;
      (instance_hit ? in : out) += 1;
    }
  }
  EXPECT_GT(in, 100);
  EXPECT_GT(out, 100);
}

TEST(InstanceMap, MaskOutsideTheInstanceKeyRangeGetsNoInstance) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMapConfig cfg = pile_config();
  // Just inside the origin bound (2^20 voxels from the world origin: 10.48576 m at 1e-5 m; a
  // farther origin is refused), 1048570 voxels below the table: the pile's points, at z > 60 um,
  // lie beyond the instance grids' key range.
  cfg.background.origin = Eigen::Vector3d(-0.4, -0.4, -10.4857);
  cfg.instance_voxel_size = 1e-5;
  InstanceMap map(cfg);
  const LabelledView v = render(boxes, eyes()[0]);
  for (int frame = 0; frame < 2; ++frame) {
    const InstanceFusionResult r = map.integrate(frame_of(v, n));
    for (int k = 0; k < n; ++k) {
      EXPECT_EQ(r.instance_of_label[k], -1) << "frame " << frame << ", mask " << k + 1;
      EXPECT_EQ(r.created[k], 0) << "frame " << frame << ", mask " << k + 1;
    }
    EXPECT_EQ(map.instance_count(), 0) << "frame " << frame;
    EXPECT_GT(r.background.rays, 1000) << "frame " << frame;
  }
  // The pile inside the instance key range but the camera beyond it (10.49 m at 1e-5 m voxels):
  // the instance grids take end points only, which need no ray from the camera, so every mask
  // is fused with voxels (the update once returned on the camera's key, leaving instances
  // without a voxel).
  {
    InstanceMapConfig near = pile_config();
    near.background.origin = Eigen::Vector3d(-0.4, -0.4, -10.3);  // camera at z = 10.8 from it
    near.instance_voxel_size = 1e-5;
    InstanceMap nm(near);
    const InstanceFusionResult r = nm.integrate(frame_of(v, n));
    ASSERT_EQ(nm.instance_count(), n);
    for (int k = 0; k < n; ++k) {
      ASSERT_GE(r.instance_of_label[k], 0) << "mask " << k + 1;
      EXPECT_GT(nm.instance(r.instance_of_label[k]).count(VoxelState::kOccupied), 100)
          << "mask " << k + 1;
    }
  }
  // The same scene at the instance grids' default voxel size is fused as usual.
  cfg.instance_voxel_size = -1.0;
  InstanceMap usual(cfg);
  const InstanceFusionResult r = usual.integrate(frame_of(v, n));
  for (int k = 0; k < n; ++k) EXPECT_GE(r.instance_of_label[k], 0) << "mask " << k + 1;
  EXPECT_EQ(usual.instance_count(), n);
}

TEST(InstanceMap, TrackingMatchesByIouAndCreatesAMovedBoxAnew) {
  auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMap map(pile_config());
  const LabelledView v0 = render(boxes, eyes()[0]);
  const InstanceFusionResult r0 = map.integrate(frame_of(v0, n));
  for (int k = 0; k < n; ++k) EXPECT_EQ(r0.created[k], 1);
  // Same view again: every mask matches its instance with a high IoU.
  const InstanceFusionResult r1 = map.integrate(frame_of(v0, n));
  for (int k = 0; k < n; ++k) {
    EXPECT_EQ(r1.instance_of_label[k], r0.instance_of_label[k]);
    EXPECT_EQ(r1.created[k], 0);
    EXPECT_GT(r1.iou[k], 0.6) << k;
  }
  // Labels permuted in the image: tracking follows the geometry, not the label numbers.
  LabelledView perm = v0;
  for (auto& l : perm.labels)
    if (l > 0) l = n + 1 - l;
  std::vector<int> classes(n);
  for (int l = 1; l <= n; ++l) classes[l - 1] = (n - l) % 3;
  const InstanceFusionResult r2 = map.integrate(frame_of(perm, n, classes));
  for (int l = 1; l <= n; ++l) EXPECT_EQ(r2.instance_of_label[l - 1], r0.instance_of_label[n - l]);
  // Box 4 jumps ~30 cm away: its mask no longer overlaps the old render -> a new instance.
  boxes[4].cx += 0.15;
  boxes[4].cy -= 0.25;
  const LabelledView v3 = render(boxes, eyes()[0]);
  const InstanceFusionResult r3 = map.integrate(frame_of(v3, n));
  EXPECT_EQ(r3.created[4], 1);
  EXPECT_EQ(r3.instance_of_label[4], n);
  for (int k = 0; k < 4; ++k) EXPECT_EQ(r3.instance_of_label[k], r0.instance_of_label[k]);
}

// The IoU and coverage tracking reports equal counts over the public rendered masks (every
// stride-th pixel, uncertain pixels in neither mask), best IoU over the instances of the mask's
// class: the counting limited to each mask's pixel box misses nothing.
TEST(InstanceMap, TrackingIouAndCoverageEqualCountsOverRenderedMasks) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMapConfig cfg = pile_config();
  cfg.pixel_stride = 2;
  InstanceMap map(cfg);
  const auto e = eyes();
  for (int k = 0; k < 3; ++k) map.integrate(frame_of(render(boxes, e[k]), n));
  int compared = 0;
  for (int k = 3; k < 6; ++k) {
    const LabelledView v = render(boxes, e[k]);
    const InstanceFrame f = frame_of(v, n);
    const int n_inst = map.instance_count();
    std::vector<std::vector<std::uint8_t>> masks(n_inst);
    for (int i = 0; i < n_inst; ++i) masks[i] = map.render_mask(i, f.depth, v.K, v.T_W_C);
    std::vector<double> want_iou(n, 0.0), want_cov(n, 0.0);
    for (int l = 1; l <= n; ++l) {
      double best = -1;
      for (int i = 0; i < n_inst; ++i) {
        if (map.class_of(i) != f.class_ids[l - 1]) continue;
        std::int64_t area = 0, rend = 0, inter = 0;
        for (int r = 0; r < v.rows; r += 2)
          for (int c = 0; c < v.cols; c += 2) {
            const std::int32_t lab = v.labels[r * v.cols + c];
            if (lab == -1) continue;  // uncertain
            const bool in_mask = lab == l, in_rend = masks[i][r * v.cols + c] != 0;
            area += in_mask;
            rend += in_rend;
            inter += in_mask && in_rend;
          }
        const double uni = double(area + rend) - double(inter);
        const double iou = uni > 0 ? double(inter) / uni : 0.0;
        if (iou > best) {
          best = iou;
          want_iou[l - 1] = iou;
          want_cov[l - 1] = rend > 0 ? double(inter) / double(rend) : 0.0;
        }
      }
    }
    const InstanceFusionResult r = map.integrate(f);
    for (int l = 0; l < n; ++l) {
      if (r.instance_of_label[l] < 0) continue;  // mask not in view
      EXPECT_EQ(r.iou[l], want_iou[l]) << "view " << k << " mask " << l + 1;
      EXPECT_EQ(r.coverage[l], want_cov[l]) << "view " << k << " mask " << l + 1;
      compared += want_iou[l] > 0;
    }
  }
  EXPECT_GT(compared, 6);
}

TEST(InstanceMap, GridsMatchScalarReference) {
  // One frame into an empty map: background = ray carving with instance end points free,
  // instance grids = hits of their pixels' end points; all bit-exact vs tests/reference.
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMapConfig cfg = pile_config();
  cfg.pixel_stride = 2;
  InstanceMap map(cfg);
  const LabelledView v = render(boxes, eyes()[3]);
  const InstanceFusionResult r = map.integrate(frame_of(v, n));
  reference::RefOccupancy bg(cfg.background);
  std::vector<reference::RefOccupancy> inst(n, reference::RefOccupancy(cfg.background));
  for (auto& g : inst) g.dims = {-1, -1, -1};
  std::vector<float> pts;
  std::vector<std::uint8_t> end_free;
  std::vector<std::vector<float>> ipts(n);
  float rot[9], t[3];
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) rot[3 * a + b] = float(v.T_W_C.linear()(a, b));
    t[a] = float(v.T_W_C.translation()(a));
  }
  for (int row = 0; row < v.rows; row += 2)
    for (int col = 0; col < v.cols; col += 2) {
      const int l = v.labels[row * v.cols + col];
      const float z = v.depth[row * v.cols + col];
      if (l < 0 || !(z > 0)) continue;
      const float x = (float(col) - float(v.K.cx)) / float(v.K.fx),
                  y = (float(row) - float(v.K.cy)) / float(v.K.fy);
      float p[3];
      for (int a = 0; a < 3; ++a)
        p[a] = (rot[3 * a] * x + (rot[3 * a + 1] * y + rot[3 * a + 2])) * z + t[a];
      pts.insert(pts.end(), p, p + 3);
      end_free.push_back(l > 0);
      if (l > 0) ipts[l - 1].insert(ipts[l - 1].end(), p, p + 3);
    }
  reference::insert_points_labelled(bg, pts, end_free, t);
  EXPECT_TRUE(same_voxels(map.background().observed_voxels(), reference::voxels_of(bg)));
  for (int k = 0; k < n; ++k) {
    reference::insert_hits(inst[k], ipts[k]);
    ASSERT_GE(r.instance_of_label[k], 0);
    EXPECT_TRUE(same_voxels(map.instance(r.instance_of_label[k]).observed_voxels(),
                            reference::voxels_of(inst[k])))
        << "instance of box " << k;
  }
  // Rendered masks vs a scalar ray march over the whole segment (no box clipping).
  const LabelledView w = render(boxes, eyes()[4]);
  for (int k = 0; k < n; ++k) {
    const int id = r.instance_of_label[k];
    const std::vector<std::uint8_t> got =
        map.render_mask(id, DepthImage(image_view(w.depth.data(), w.rows, w.cols)), w.K, w.T_W_C);
    const std::vector<std::uint8_t> ref =
        reference::render_mask(inst[k], w.depth, w.rows, w.cols, w.K, w.T_W_C, 2, 1.1f, 1.0f);
    std::int64_t diff = 0, on = 0;
    for (std::size_t i = 0; i < got.size(); ++i) {
      diff += got[i] != ref[i];
      on += ref[i];
    }
    EXPECT_GT(on, 50) << k;
    EXPECT_LE(diff, on / 200 + 2) << "box " << k;  // box clipping may move a grazing ray
  }
}

TEST(InstanceMap, RenderMaskSimdWalkEqualsScalarWalkOnEveryTarget) {
  // The mask render's SIMD walk (lanes = pixels: 16, 8, 4 wide) against its scalar walk (the
  // HWY_SCALAR target's path), bit for bit, on: strides 1 to 3; grids at 1 cm and 4 mm (walks of
  // up to ~60 voxels through the box of an instance's blocks); the default ray ends (1.1 x depth,
  // 1 m for invalid pixels) and long ones (4 x depth, 3 m) that leave the box at its far side;
  // a sixth of the pixels invalid; views from outside the pile and from cameras inside an
  // instance's box (rays starting in the box, in every direction).
  if (!testdata::scalar_target_usable()) GTEST_SKIP() << "no HWY_SCALAR target compiled";
  const std::vector<std::int64_t> targets = testdata::usable_x86_vector_targets();
  if (targets.empty()) GTEST_SKIP() << "no x86 SIMD target compiled and supported";
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  struct Case {
    int stride;
    double voxel, factor, invalid;
  };
  std::int64_t pixels_on = 0, inside_on = 0, checked = 0;
  for (const Case& cs : {Case{1, 0.01, 1.1, 1.0}, Case{2, 0.004, 1.1, 1.0}, Case{3, 0.01, 4.0, 3.0},
                         Case{2, 0.004, 4.0, 3.0}}) {
    InstanceMapConfig cfg = pile_config();
    cfg.pixel_stride = cs.stride;
    cfg.instance_voxel_size = cs.voxel;
    cfg.render_depth_factor = cs.factor;
    cfg.render_invalid_range = cs.invalid;
    InstanceMap map(cfg);
    for (int k = 0; k < 4; ++k) map.integrate(frame_of(render(boxes, eyes()[k]), n));
    ASSERT_GE(map.instance_count(), n);
    // Views: two of the arc, and one from inside each box (its centre, half-way up) towards a
    // point beside the pile.
    std::vector<LabelledView> views = {render(boxes, eyes()[5]), render(boxes, eyes()[6])};
    const std::size_t outside_views = views.size();
    for (const auto& b : boxes) {
      LabelledView w = render(boxes, eyes()[1]);
      w.T_W_C = testdata::look_at(Eigen::Vector3d(b.cx, b.cy, 0.5 * b.top),
                                  Eigen::Vector3d(b.cx + 0.3, b.cy - 0.2, 0.02));
      for (int i = 0; i < w.rows * w.cols; ++i) w.depth[i] = 0.02f + 0.005f * float(i % 61);
      views.push_back(w);
    }
    for (std::size_t vi = 0; vi < views.size(); ++vi) {
      LabelledView& w = views[vi];
      for (int i = 0; i < w.rows * w.cols; i += 6) w.depth[i] = 0.0f;  // invalid pixels
      const DepthImage depth(image_view(w.depth.data(), w.rows, w.cols));
      for (int id = 0; id < map.instance_count(); ++id) {
        std::vector<std::uint8_t> want;
        {
          const testdata::ForceSimdTarget force(HWY_SCALAR);
          want = map.render_mask(id, depth, w.K, w.T_W_C);
        }
        for (std::int64_t t : targets) {
          std::vector<std::uint8_t> got;
          {
            const testdata::ForceSimdTarget force(t);
            got = map.render_mask(id, depth, w.K, w.T_W_C);
          }
          ASSERT_EQ(got.size(), want.size());
          std::int64_t diff = 0;
          for (std::size_t i = 0; i < got.size(); ++i) diff += got[i] != want[i];
          EXPECT_EQ(diff, 0) << hwy::TargetName(t) << " stride " << cs.stride << " voxel "
                             << cs.voxel << " factor " << cs.factor << " view " << vi
                             << " instance " << id;
          ++checked;
        }
        for (std::uint8_t m : want) (vi < outside_views ? pixels_on : inside_on) += m;
      }
    }
  }
  EXPECT_GT(checked, 0);
  EXPECT_GT(pixels_on, 5000);  // the masks are not empty: walks find voxels ...
  EXPECT_GT(inside_on, 5000);  // ... also from cameras inside an instance's box
}

// dense_top_z: the top of a dense background box the grid reaches past (NaN: none); cells above
// it must see no background voxel, and there must be some.
static void check_surrounding_grids(const InstanceMapConfig& cfg, double dense_top_z = NAN) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMap map(cfg);
  std::vector<int> id(n, -1);
  for (const Eigen::Vector3d& eye : eyes()) {
    const InstanceFusionResult r = map.integrate(frame_of(render(boxes, eye), n));
    for (int k = 0; k < n; ++k)
      if (r.instance_of_label[k] >= 0) id[k] = r.instance_of_label[k];
  }
  const int target = id[2];
  const auto& b = boxes[2];
  const Eigen::Vector3d centre(b.cx, b.cy, b.top / 2);
  const double diag = 2 * std::sqrt(b.hx * b.hx + b.hy * b.hy + b.top * b.top / 4) * 1.6;
  for (bool ground : {false, true}) {
    SurroundingGridOptions o;
    o.ground_no_entry = ground;
    const SurroundingGrids g = surrounding_grids(map, target, centre, diag, o);
    ASSERT_EQ(g.self.size(), 32u * 32 * 32);
    EXPECT_DOUBLE_EQ(g.pitch, diag / 32);
    // Scalar reference through the public per-voxel queries.
    std::int64_t bad = 0, self_on = 0, other_on = 0, free_on = 0, unknown_on = 0, past_box = 0,
                 overlap = 0, other_bg = 0, one_state = 0;
    for (int ix = 0; ix < 32; ++ix)
      for (int iy = 0; iy < 32; ++iy)
        for (int iz = 0; iz < 32; ++iz) {
          const Eigen::Vector3d c =
              g.origin + (Eigen::Vector3d(ix, iy, iz) + Eigen::Vector3d::Constant(0.5)) * g.pitch;
          float s = 0, ot = 0, fr = 0;
          bool seen = false;
          const OccupancyMap& bg = map.background();
          const Eigen::Vector3i kb = bg.key_of(c);
          const float lb = bg.log_odds_at(kb);
          if (c.z() > dense_top_z + 1e-9) {
            ++past_box;
            EXPECT_TRUE(std::isnan(lb));
          }
          bool bg_occupied = false;
          if (!std::isnan(lb)) {
            seen = true;
            if (bg.probability_at(kb) >= 0.97f - 1e-6f) {
              ot = 1;
              bg_occupied = true;
            } else if (bg.state_at(kb) == VoxelState::kFree) {
              fr = float(1.0 - 1.0 / (1.0 + std::exp(-double(lb))));
            }
          }
          for (int i = 0; i < map.instance_count(); ++i) {
            const OccupancyMap& gi = map.instance(i);
            const Eigen::Vector3i k = gi.key_of(c);
            const float l = gi.log_odds_at(k);
            if (std::isnan(l)) continue;
            seen = true;
            if (i == target && gi.state_at(k) == VoxelState::kOccupied) s = 1;
            if (i != target && gi.probability_at(k) >= 0.97f - 1e-6f) ot = 1;
          }
          float un = seen ? 0.f : 1.f;
          // cells where the channels would overlap without the one-state rule
          overlap += (s > 0) + (ot > 0) + (fr > 0) > 1;
          other_bg += bg_occupied && s == 0;
          if (ground && c.z() < 0) {
            s = ot = un = 0;
            fr = 1;
          } else if (s > 0) {
            ot = fr = 0;
          } else if (ot > 0) {
            fr = 0;
          }
          const std::size_t idx = (std::size_t(ix) * 32 + iy) * 32 + iz;
          bad +=
              g.self[idx] != s || g.other[idx] != ot || g.free[idx] != fr || g.unknown[idx] != un;
          // one state per cell
          one_state +=
              (g.self[idx] > 0) + (g.other[idx] > 0) + (g.free[idx] > 0) + (g.unknown[idx] > 0) <=
              1;
          self_on += g.self[idx] > 0;
          other_on += g.other[idx] > 0;
          free_on += g.free[idx] > 0.5f;
          unknown_on += g.unknown[idx] > 0;
        }
    EXPECT_EQ(bad, 0);
    EXPECT_EQ(one_state, 32 * 32 * 32);
    // the rule decides cells here: the target's observed voxels are free in the background
    // (its end points are misses there), and the ground's occupied background is "other"
    EXPECT_GT(overlap, 20);
    EXPECT_GT(other_bg, 20);
    EXPECT_GT(self_on, 50);
    EXPECT_GT(other_on, 5);  // the neighbouring boxes reach into the grid
    EXPECT_GT(free_on, 1000);
    EXPECT_GT(unknown_on, 10);
    if (!std::isnan(dense_top_z)) EXPECT_GT(past_box, 100);
  }
}

TEST(InstanceMap, SurroundingGridsMatchScalarReference) { check_surrounding_grids(pile_config()); }

// A dense background box over the pile (the pick demo's choice): the same channels as the
// reference, also where the grid reaches past the box's top at z = 0.14 m (those cells see no
// background voxel).
TEST(InstanceMap, SurroundingGridsMatchScalarReferenceWithDenseBackground) {
  InstanceMapConfig cfg = pile_config();
  cfg.background.storage = OccupancyStorage::kDense;
  cfg.background.dense_dims = Eigen::Vector3i(80, 80, 24);
  check_surrounding_grids(cfg, -0.1 + 24 * 0.01);
}

TEST(InstanceMapBadInput, ErrorsLeaveTheMapUnchanged) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMap map(pile_config());
  const LabelledView v = render(boxes, eyes()[0]);
  map.integrate(frame_of(v, n));
  const auto bg_before = map.background().observed_voxels();
  const int count_before = map.instance_count();
  const auto inst0 = map.instance(0).observed_voxels();
  auto unchanged = [&] {
    return same_voxels(bg_before, map.background().observed_voxels()) &&
           map.instance_count() == count_before &&
           same_voxels(inst0, map.instance(0).observed_voxels());
  };
  // Label image size mismatch.
  InstanceFrame f = frame_of(v, n);
  f.labels = image_view(v.labels.data(), v.rows - 1, v.cols);
  EXPECT_TRUE(ThrowsError([&] { map.integrate(f); }, ErrorCode::kShapeMismatch, "frame.labels"));
  // A label beyond the declared count.
  LabelledView w = v;
  w.labels[100 * w.cols + 100] = n + 1;
  EXPECT_TRUE(ThrowsError([&] { map.integrate(frame_of(w, n)); }, ErrorCode::kInvalidArgument,
                          std::vector<std::string>{"frame.labels", "beyond the declared count"}));
  w.labels[100 * w.cols + 100] = -7;
  EXPECT_TRUE(ThrowsError([&] { map.integrate(frame_of(w, n)); }, ErrorCode::kInvalidArgument,
                          "frame.labels"));
  // Non-finite transform.
  f = frame_of(v, n);
  f.T_W_C(1, 3) = INFINITY;
  EXPECT_TRUE(ThrowsError([&] { map.integrate(f); }, ErrorCode::kInvalidArgument, "frame.T_W_C"));
  f = frame_of(v, n);
  f.intrinsics.fy = -1;
  EXPECT_TRUE(
      ThrowsError([&] { map.integrate(f); }, ErrorCode::kInvalidArgument, "frame.intrinsics.fy"));
  // Memory cap of instance grids.
  InstanceMapConfig small = pile_config();
  small.instance_memory_cap_bytes = 14532;  // one block: the pile's instances need more
  InstanceMap tiny(small);
  EXPECT_TRUE(ThrowsError([&] { tiny.integrate(frame_of(v, n)); }, ErrorCode::kResourceLimit,
                          "instance_memory_cap_bytes"));
  EXPECT_EQ(tiny.instance_count(), 0);
  EXPECT_EQ(tiny.background().observed_voxels().size(), 0u);
  EXPECT_TRUE(unchanged());
  // Bad config.
  InstanceMapConfig c = pile_config();
  c.background.voxel_size = 0;
  EXPECT_TRUE(ThrowsError([&] { InstanceMap m(c); }, ErrorCode::kInvalidArgument, "voxel_size"));
  c = pile_config();
  c.instance_voxel_size = 1e-40;  // its float inverse is infinite: every point would be dropped
  EXPECT_TRUE(
      ThrowsError([&] { InstanceMap m(c); }, ErrorCode::kInvalidArgument, "instance_voxel_size"));
  c = pile_config();
  c.instance_memory_cap_bytes = 10000;  // no block: every frame with a mask would be refused
  EXPECT_TRUE(ThrowsError([&] { InstanceMap m(c); }, ErrorCode::kInvalidArgument,
                          "instance_memory_cap_bytes"));
  c.instance_memory_cap_bytes = 14532;  // exactly one block
  EXPECT_NO_THROW(InstanceMap m(c));
  c = pile_config();
  c.uncertain_label = 0;
  EXPECT_TRUE(
      ThrowsError([&] { InstanceMap m(c); }, ErrorCode::kInvalidArgument, "uncertain_label"));
  // Surrounding grids arguments.
  EXPECT_TRUE(ThrowsError([&] { surrounding_grids(map, 99, Eigen::Vector3d::Zero(), 0.2); },
                          ErrorCode::kInvalidArgument, "target"));
  EXPECT_TRUE(ThrowsError([&] { surrounding_grids(map, 0, Eigen::Vector3d::Zero(), 0.0); },
                          ErrorCode::kInvalidArgument, "object_diagonal"));
  SurroundingGridOptions o;
  o.grid_size = 0;
  EXPECT_TRUE(ThrowsError([&] { surrounding_grids(map, 0, Eigen::Vector3d::Zero(), 0.2, o); },
                          ErrorCode::kInvalidArgument, "grid_size"));
}

// ---- save / load -----------------------------------------------------------------------------

using testdata::read_file_bytes;
using testdata::with_value;

namespace {
::testing::AssertionResult SameIds(const InstanceMap& a, const InstanceMap& b) {
  if (a.instance_count() != b.instance_count())
    return ::testing::AssertionFailure() << a.instance_count() << " vs " << b.instance_count();
  for (int id = 0; id < a.instance_count(); ++id)
    if (a.class_of(id) != b.class_of(id) ||
        !same_voxels(a.instance(id).observed_voxels(), b.instance(id).observed_voxels()))
      return ::testing::AssertionFailure() << "instance " << id << " differs";
  return ::testing::AssertionSuccess();
}
}  // namespace

// A map saved after four views and loaded holds the same instances, classes and voxels, and the
// remaining views track and fuse into it exactly as into the map it was saved from.
TEST(InstanceMap, SavedAndLoadedMapsTrackAndFuseAsTheOriginal) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMapConfig cfg = pile_config();
  cfg.instance_voxel_size = 0.005;
  cfg.pixel_stride = 2;
  cfg.iou_threshold = 0.35;
  cfg.match_class = false;
  cfg.max_range = 2.0;
  cfg.coverage_threshold = 0.85;
  cfg.render_depth_factor = 1.2;
  cfg.render_invalid_range = 0.9;
  InstanceMap map(cfg);
  const std::vector<Eigen::Vector3d> e = eyes();
  for (int k = 0; k < 4; ++k) map.integrate(frame_of(render(boxes, e[k]), n));
  ASSERT_EQ(map.instance_count(), n);
  const std::string path =
      testdata::unique_temp_path(::testing::TempDir(), "pk_instance_map.pkins");
  map.save(path);
  InstanceMap back = InstanceMap::load(path);
  ASSERT_EQ(back.instance_count(), map.instance_count());
  EXPECT_EQ(back.config().instance_voxel_size, cfg.instance_voxel_size);
  EXPECT_EQ(back.config().pixel_stride, cfg.pixel_stride);
  EXPECT_EQ(back.config().iou_threshold, cfg.iou_threshold);
  EXPECT_EQ(back.config().match_class, cfg.match_class);
  EXPECT_EQ(back.config().max_range, cfg.max_range);
  EXPECT_EQ(back.config().background.origin, cfg.background.origin);
  EXPECT_EQ(back.config().background.storage, cfg.background.storage);
  EXPECT_EQ(back.config().background.voxel_size, cfg.background.voxel_size);
  EXPECT_EQ(back.config().background.model.prob_hit, cfg.background.model.prob_hit);
  EXPECT_EQ(back.config().coverage_threshold, cfg.coverage_threshold);
  EXPECT_EQ(back.config().render_depth_factor, cfg.render_depth_factor);
  EXPECT_EQ(back.config().render_invalid_range, cfg.render_invalid_range);

  EXPECT_TRUE(same_voxels(back.background().observed_voxels(), map.background().observed_voxels()));
  for (int id = 0; id < n; ++id) {
    EXPECT_EQ(back.class_of(id), map.class_of(id));
    EXPECT_EQ(back.instance(id).config().voxel_size, 0.005);
    EXPECT_TRUE(
        same_voxels(back.instance(id).observed_voxels(), map.instance(id).observed_voxels()))
        << "instance " << id;
  }
  for (std::size_t k = 4; k < e.size(); ++k) {
    const LabelledView v = render(boxes, e[k]);
    const InstanceFusionResult a = map.integrate(frame_of(v, n)),
                               b = back.integrate(frame_of(v, n));
    EXPECT_EQ(a.instance_of_label, b.instance_of_label) << "view " << k;
    EXPECT_EQ(a.iou, b.iou) << "view " << k;
    EXPECT_EQ(a.created, b.created) << "view " << k;
  }
  EXPECT_TRUE(same_voxels(back.background().observed_voxels(), map.background().observed_voxels()));
  for (int id = 0; id < map.instance_count(); ++id)
    EXPECT_TRUE(
        same_voxels(back.instance(id).observed_voxels(), map.instance(id).observed_voxels()))
        << "instance " << id << " after the later views";
  // an empty map round-trips too (another uncertain label: the views above use -1)
  InstanceMapConfig empty = cfg;
  empty.uncertain_label = -3;
  InstanceMap(empty).save(path);
  const InstanceMap none = InstanceMap::load(path);
  EXPECT_EQ(none.instance_count(), 0);
  EXPECT_EQ(none.config().uncertain_label, -3);
  std::remove(path.c_str());
}

TEST(InstanceMap, BadInstanceMapFilesAreRefused) {
  const auto boxes = pile();
  const int n = static_cast<int>(boxes.size());
  InstanceMap map(pile_config());
  map.integrate(frame_of(render(boxes, eyes()[0]), n));
  ASSERT_GE(map.instance_count(), 2);
  const std::string path =
      testdata::unique_temp_path(::testing::TempDir(), "pk_instance_bad.pkins");
  map.save(path);
  const std::vector<unsigned char> bytes = read_file_bytes(path);
  ASSERT_EQ(with_value<std::uint32_t>(bytes, 8, 1), bytes) << "version word or checksum moved";
  const auto parse = [](const std::vector<unsigned char>& b, const char* needle) {
    return ThrowsError([&] { InstanceMap::load_from_memory(b.data(), b.size()); },
                       ErrorCode::kParseError, needle);
  };
  EXPECT_TRUE(parse(std::vector<unsigned char>(bytes.begin(), bytes.end() - 50), "checksum"));
  std::vector<unsigned char> flip = bytes;
  flip[flip.size() / 3] ^= 0x04;
  EXPECT_TRUE(parse(flip, "checksum"));
  std::vector<unsigned char> foreign = bytes;
  foreign[2] = 'X';
  EXPECT_TRUE(parse(foreign, "magic"));
  EXPECT_TRUE(parse(with_value<std::uint32_t>(bytes, 8, 3), "version 3"));
  EXPECT_TRUE(parse(with_value<double>(bytes, 24, 1.5), "iou_threshold"));
  EXPECT_TRUE(parse(with_value<std::int32_t>(bytes, 64, 0), "uncertain_label"));
  EXPECT_TRUE(parse(with_value<std::uint32_t>(bytes, 68, 2), "match_class"));
  EXPECT_TRUE(parse(with_value<std::uint32_t>(bytes, 100, 1), "padding"));
  // one instance more than the file holds, one fewer (bytes left over)
  const auto count = static_cast<std::uint64_t>(map.instance_count());
  EXPECT_TRUE(parse(with_value<std::uint64_t>(bytes, 80, count + 1), "truncated in instance"));
  EXPECT_TRUE(parse(with_value<std::uint64_t>(bytes, 80, ~std::uint64_t{0}), "more than the file"));
  EXPECT_TRUE(parse(with_value<std::uint64_t>(bytes, 80, count - 1), "after the last instance"));
  // an embedded grid that OccupancyMap::load refuses: the background's first byte
  EXPECT_TRUE(parse(with_value<std::uint8_t>(bytes, 128 + 8, 'X'), "background grid"));
  // a grid of another geometry: the first instance's grid is the background's own file (dense
  // or at another pitch would be refused the same way), here a sparse grid at 2 cm
  OccupancyMapConfig other = pile_config().background;
  other.voxel_size = 0.02;
  const std::string grid_path =
      testdata::unique_temp_path(::testing::TempDir(), "pk_instance_grid.pkocc");
  OccupancyMap(other).save(grid_path);
  const std::vector<unsigned char> grid = read_file_bytes(grid_path);
  std::remove(grid_path.c_str());
  const std::uint64_t bg = [&] {
    std::uint64_t v;
    std::memcpy(&v, bytes.data() + 128, 8);
    return v;
  }();
  const std::size_t first = 128 + 8 + static_cast<std::size_t>(bg);  // instance 0's class
  std::uint64_t len0;
  std::memcpy(&len0, bytes.data() + first + 8, 8);
  std::vector<unsigned char> swapped(bytes.begin(), bytes.begin() + first + 8);
  const std::uint64_t glen = grid.size();
  swapped.insert(swapped.end(), reinterpret_cast<const unsigned char*>(&glen),
                 reinterpret_cast<const unsigned char*>(&glen) + 8);
  swapped.insert(swapped.end(), grid.begin(), grid.end());
  swapped.insert(swapped.end(), bytes.begin() + first + 16 + static_cast<std::size_t>(len0),
                 bytes.end());
  EXPECT_TRUE(parse(with_value<std::uint8_t>(swapped, 0, 'P'), "not the configuration's"));
  // an occupancy map file is not an instance map file
  OccupancyMap(other).save(grid_path);
  EXPECT_TRUE(ThrowsError([&] { InstanceMap::load(grid_path); }, ErrorCode::kParseError, "magic"));
  std::remove(grid_path.c_str());
  // caps: the loader's, each grid within its own
  EXPECT_TRUE(
      ThrowsError([&] { InstanceMap::load(path, Device::cpu(), std::uint64_t{2} << 30, 1000); },
                  ErrorCode::kInvalidArgument, "instance_memory_cap_bytes"));
  EXPECT_TRUE(ThrowsError([&] { InstanceMap::load(path, Device::cpu(), 20000); },
                          ErrorCode::kResourceLimit,
                          std::vector<std::string>{"background grid", "can need"}));
  const InstanceMap capped =
      InstanceMap::load(path, Device::cpu(), std::uint64_t{1} << 30, std::uint64_t{32} << 20);
  EXPECT_EQ(capped.config().background.memory_cap_bytes, std::uint64_t{1} << 30);
  EXPECT_EQ(capped.config().instance_memory_cap_bytes, std::uint64_t{32} << 20);
  EXPECT_EQ(capped.instance(0).config().memory_cap_bytes, std::uint64_t{32} << 20);
  // the same refusals through load(), which reads the file grid by grid and checks the checksum
  // at the end
  const auto file_parse = [&](const std::vector<unsigned char>& b, const char* needle) {
    const std::string p = path + ".edited";
    std::ofstream(p, std::ios::binary)
        .write(reinterpret_cast<const char*>(b.data()), static_cast<std::streamsize>(b.size()));
    const auto r = ThrowsError([&] { InstanceMap::load(p); }, ErrorCode::kParseError, needle);
    std::remove(p.c_str());
    return r;
  };
  EXPECT_TRUE(file_parse(flip, "checksum"));
  // (truncated: the last grid's length runs past the end, found before its bytes are read)
  EXPECT_TRUE(
      file_parse(std::vector<unsigned char>(bytes.begin(), bytes.end() - 50), "past the end"));
  EXPECT_TRUE(file_parse(foreign, "magic"));
  EXPECT_TRUE(file_parse(std::vector<unsigned char>(bytes.begin(), bytes.begin() + 64), "short"));
  EXPECT_TRUE(file_parse(with_value<std::uint64_t>(bytes, 80, count - 1), "after the last"));
  // a byte outside every grid (instance 0's class) changed without its CRC: only the file's own
  // checksum, checked at the end, sees it
  std::vector<unsigned char> cls = bytes;
  cls[first] ^= 0x01;
  EXPECT_TRUE(file_parse(cls, "checksum"));
  // a grid length beyond the rest of the file, refused before any of it is read
  EXPECT_TRUE(file_parse(with_value<std::uint64_t>(bytes, 128, std::uint64_t{1} << 40),
                         "background grid runs past the end"));
  EXPECT_TRUE(SameIds(InstanceMap::load(path), map));
  EXPECT_TRUE(ThrowsError([&] { InstanceMap::load(path + ".missing"); }, ErrorCode::kIoError,
                          "cannot open"));
  EXPECT_TRUE(ThrowsError([&] { map.save("/nonexistent-dir/m.pkins"); }, ErrorCode::kIoError,
                          "/nonexistent-dir/m.pkins"));
  std::remove(path.c_str());
}
