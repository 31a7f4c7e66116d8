// Reliability of the pose-refinement and robot-collision families (issue 8): bad-input matrices
// for collision_loss, refine_poses, voxelize_points (+ backward) and RobotCollisionModel, each row
// with the ErrorCode it must raise and digests of every involved array or model before and after;
// concurrent calls on shared inputs and independent scenes from several threads; oversized
// requests refused before allocating.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <fstream>
#include <random>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include "pilekit/collision.hpp"
#include "pilekit/pose_refinement.hpp"
#include "reference/collision_loss_reference.hpp"
#include "support/bad_input_matrix.hpp"
#include "support/data.hpp"
#include "support/digest.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;
using testdata::BadInputRow;
using testdata::Digest;
using testdata::expect_bad_input_matrix;

namespace {

std::uint64_t scene_digest(const reference::Scene& s) {
  Digest d;
  for (const auto* arrays : {&s.points, &s.sdf, &s.self, &s.other, &s.free})
    for (const std::vector<float>& a : *arrays) d.vec(a);
  for (const auto& q : s.q) d.bytes(q.data(), sizeof(double) * 4);
  for (const auto& t : s.t) d.bytes(t.data(), sizeof(double) * 3);
  return d.value();
}

// Points around a small grid with sdf values (the voxelization's inputs).
struct Cloud {
  std::vector<float> p, sdf;
  VoxelGridSpec g;
  int n = 0;
  PointsView<const float> points() const { return points_view(p.data(), n); }
  ArrayView<const float> sdf_view() const { return array_view(sdf.data(), n); }
};
Cloud make_cloud(int n, int G, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> U(0, 1);
  Cloud c;
  c.n = n;
  c.g.origin = Eigen::Vector3d(-0.1, 0.05, 0.2);
  c.g.pitch = 0.01;
  c.g.size = G;
  for (int i = 0; i < n; ++i) {
    for (int a = 0; a < 3; ++a) c.p.push_back(float(c.g.origin[a] + c.g.pitch * (G * U(rng))));
    c.sdf.push_back(float(0.01 * (2.0 * U(rng) - 0.5)));
  }
  return c;
}

const Device kCuda = Device::cuda(0);

}  // namespace

TEST(ReliabilityCollisionLoss, BadInputMatrixLeavesEverySceneArrayUnchanged) {
  const reference::Scene s = reference::random_scene(2, 40, 8, 21);
  const int G = s.G;
  const std::uint64_t before = scene_digest(s);
  std::vector<float> nan_free = s.free[0];
  nan_free[17] = NAN;
  std::vector<float> padded(2 * G * G * G, 0.0f);
  std::vector<float> nan_points = s.points[1];
  nan_points[4] = INFINITY;
  // Each row edits a fresh copy of the scene's views (the arrays stay the scene's own).
  using Edit = std::function<void(std::vector<CollisionObject>&, std::vector<FusedGrids>&)>;
  struct Case {
    std::string what;
    ErrorCode code;
    std::string needle;
    Edit edit;
  };
  const std::int64_t k0 = s.sdf[0].size(), k1 = s.sdf[1].size();
  const std::vector<Case> cases = {
      {"sdf on another device", ErrorCode::kDeviceMismatch, "objects[0].sdf",
       [&](auto& o, auto&) { o[0].sdf.device = kCuda; }},
      {"points on another device", ErrorCode::kDeviceMismatch, "objects[1].points",
       [&](auto& o, auto&) { o[1].points.device = kCuda; }},
      {"points n x 2", ErrorCode::kShapeMismatch, "objects[0].points",
       [&](auto& o, auto&) {
         o[0].points = PointsView<const float>(s.points[0].data(), {k0, 2}, {3, 1});
       }},
      {"points missing", ErrorCode::kNullPointer, "objects[0].points",
       [&](auto& o, auto&) { o[0].points = {}; }},
      {"points rows overlap", ErrorCode::kBadStride, "objects[0].points",
       [&](auto& o, auto&) {
         o[0].points = PointsView<const float>(s.points[0].data(), {k0 / 2, 3}, {2, 1});
       }},
      {"non-finite point", ErrorCode::kInvalidArgument, "objects[1].points",
       [&](auto& o, auto&) { o[1].points = points_view<const float>(nan_points.data(), k1); }},
      {"sdf missing", ErrorCode::kNullPointer, "objects[0].sdf",
       [&](auto& o, auto&) { o[0].sdf = {}; }},
      {"sdf too short", ErrorCode::kShapeMismatch, "objects[1].sdf",
       [&](auto& o, auto&) { o[1].sdf.shape[0] -= 1; }},
      {"quaternion norm 1e7", ErrorCode::kInvalidArgument, "norm",
       [&](auto& o, auto&) { o[0].quaternion_xyzw = Eigen::Vector4d(1e7, 0, 0, 0); }},
      {"translation 2e6 m", ErrorCode::kInvalidArgument, "objects[1].translation",
       [&](auto& o, auto&) { o[1].translation.x() = 2e6; }},
      {"grid size 257", ErrorCode::kInvalidArgument, "objects[0].grid.size",
       [&](auto& o, auto&) { o[0].grid.size = 257; }},
      {"grid origin NaN", ErrorCode::kInvalidArgument, "objects[1].grid.origin",
       [&](auto& o, auto&) { o[1].grid.origin.y() = NAN; }},
      {"grid pitch 1e-9", ErrorCode::kInvalidArgument, "float32",
       [&](auto& o, auto&) { o[0].grid.pitch = 1e-9; }},
      {"self grid missing", ErrorCode::kNullPointer, "grids[0].self",
       [&](auto&, auto& g) { g[0].self = {}; }},
      {"other grid of another size", ErrorCode::kShapeMismatch, "grids[1].other",
       [&](auto&, auto& g) { g[1].other = grid_view(s.other[1].data(), G, G, G / 2); }},
      {"free grid with NaN", ErrorCode::kInvalidArgument, "grids[0].free",
       [&](auto&, auto& g) { g[0].free = grid_view<const float>(nan_free.data(), G, G, G); }},
      {"self grid not contiguous", ErrorCode::kBadStride, "grids[0].self",
       [&](auto&, auto& g) {
         g[0].self = GridView<const float>(padded.data(), {G, G, G}, {2 * G * G, G, 1});
       }},
      {"self grid on another device", ErrorCode::kDeviceMismatch, "grids[1].self",
       [&](auto&, auto& g) { g[1].self.device = kCuda; }},
      {"fused pitch of another object", ErrorCode::kShapeMismatch, "grids[1].pitch",
       [&](auto& o, auto& g) { g[1].pitch = o[1].grid.pitch * 2; }},
      {"fewer grids than objects", ErrorCode::kShapeMismatch, "grids",
       [&](auto&, auto& g) { g.pop_back(); }},
      {"no objects", ErrorCode::kInvalidArgument, "objects",
       [&](auto& o, auto& g) {
         o.clear();
         g.clear();
       }},
      {"more than 4096 objects", ErrorCode::kResourceLimit, "4096",
       [&](auto& o, auto& g) {
         const CollisionObject first = o[0];
         const FusedGrids first_grids = g[0];
         o.resize(4097, first);
         g.resize(4097, first_grids);
       }},
  };
  std::vector<BadInputRow> rows;
  for (const Case& c : cases) {
    for (int fn = 0; fn < 2; ++fn) {
      rows.push_back(
          {c.what + (fn ? " (refine_poses)" : " (collision_loss)"), c.code, c.needle, [&s, &c, fn] {
             std::vector<CollisionObject> o = s.objects();
             std::vector<FusedGrids> g = s.fused();
             c.edit(o, g);
             if (fn == 0)
               collision_loss(o, g);
             else
               refine_poses(o, g);
           }});
    }
  }
  // Options and devices.
  auto loss_with = [&s](CollisionLossOptions lo, Device d = Device::cpu()) {
    return [&s, lo, d] { collision_loss(s.objects(), s.fused(), lo, d); };
  };
  auto refine_with = [&s](RefineOptions ro, Device d = Device::cpu()) {
    return [&s, ro, d] { refine_poses(s.objects(), s.fused(), ro, d); };
  };
  CollisionLossOptions lo;
  lo.sdf_offset = NAN;
  rows.push_back(
      {"sdf_offset NaN", ErrorCode::kInvalidArgument, "options.sdf_offset", loss_with(lo)});
  lo = {};
  lo.variant = static_cast<VoxelizeVariant>(7);
  rows.push_back(
      {"variant out of range", ErrorCode::kInvalidArgument, "options.variant", loss_with(lo)});
  lo = {};
  lo.normalization = static_cast<LossNormalization>(-1);
  rows.push_back({"normalization out of range", ErrorCode::kInvalidArgument,
                  "options.normalization", loss_with(lo)});
  if (cuda_device_count() == 0) {  // with a GPU (and the CUDA backend) both run
    rows.push_back(
        {"loss on an absent GPU", ErrorCode::kDeviceUnavailable, "cuda:0", loss_with({}, kCuda)});
    rows.push_back({"refine on an absent GPU", ErrorCode::kDeviceUnavailable, "cuda:0",
                    refine_with({}, kCuda)});
  }
  rows.push_back({"loss on cuda:99", ErrorCode::kDeviceUnavailable, "cuda:99",
                  loss_with({}, Device::cuda(99))});
  RefineOptions ro;
  ro.max_iterations = -1;
  rows.push_back({"max_iterations -1", ErrorCode::kInvalidArgument, "options.max_iterations",
                  refine_with(ro)});
  ro = {};
  ro.max_iterations = 100001;
  rows.push_back({"max_iterations 100001", ErrorCode::kInvalidArgument, "options.max_iterations",
                  refine_with(ro)});
  ro = {};
  ro.lr_quaternion = 0;
  rows.push_back(
      {"lr_quaternion 0", ErrorCode::kInvalidArgument, "options.lr_quaternion", refine_with(ro)});
  ro = {};
  ro.lr_translation = NAN;
  rows.push_back({"lr_translation NaN", ErrorCode::kInvalidArgument, "options.lr_translation",
                  refine_with(ro)});
  ro = {};
  ro.adam_eps = -1;
  rows.push_back({"adam_eps -1", ErrorCode::kInvalidArgument, "options.adam_eps", refine_with(ro)});
  ro = {};
  ro.adam_beta1 = 1.0;
  rows.push_back(
      {"adam_beta1 1", ErrorCode::kInvalidArgument, "options.adam_beta1", refine_with(ro)});
  ro = {};
  ro.adam_beta2 = NAN;
  rows.push_back(
      {"adam_beta2 NaN", ErrorCode::kInvalidArgument, "options.adam_beta2", refine_with(ro)});
  ro = {};
  ro.early_stop_window = 0;
  rows.push_back({"early_stop_window 0", ErrorCode::kInvalidArgument, "options.early_stop_window",
                  refine_with(ro)});
  ro = {};
  ro.early_stop_threshold = INFINITY;
  rows.push_back({"early_stop_threshold inf", ErrorCode::kInvalidArgument,
                  "options.early_stop_threshold", refine_with(ro)});
  ro = {};
  ro.loss.sdf_offset = INFINITY;
  rows.push_back({"refine loss.sdf_offset inf", ErrorCode::kInvalidArgument, "options.sdf_offset",
                  refine_with(ro)});
  EXPECT_GT(expect_bad_input_matrix(rows, [&] { return scene_digest(s); }), 50);
  // Control: the unmodified scene is accepted and the arrays are still the originals.
  EXPECT_TRUE(std::isfinite(collision_loss(s.objects(), s.fused()).loss));
  EXPECT_EQ(scene_digest(s), before);
}

TEST(ReliabilityCollisionLoss, VoxelizeBadInputMatrixLeavesOutputsUnchanged) {
  const Cloud c = make_cloud(30, 6, 4);
  const int G = c.g.size, n = c.n;
  std::vector<float> grid(G * G * G, 3.0f), surf(G * G * G, 3.0f), ins(G * G * G, 3.0f);
  std::vector<float> grad_points(3 * n, 5.0f), gg(G * G * G, 0.25f), gnan = gg;
  gnan[11] = NAN;
  const VoxelizeOutput out{grid_view(grid.data(), G, G, G), grid_view(surf.data(), G, G, G),
                           grid_view(ins.data(), G, G, G)};
  auto vox = [&](PointsView<const float> p, ArrayView<const float> sdf, VoxelGridSpec g,
                 CollisionLossOptions o, VoxelizeOutput v,
                 Device d = Device::cpu()) { return [=] { voxelize_points(p, sdf, g, o, v, d); }; };
  auto back = [&](PointsView<const float> p, ArrayView<const float> sdf, VoxelGridSpec g,
                  GridView<const float> dg, GridView<const float> ds, PointsView<float> gp,
                  Device d = Device::cpu()) {
    return [=] { voxelize_points_backward(p, sdf, g, {}, dg, ds, {}, gp, d); };
  };
  const auto P = c.points();
  const auto S = c.sdf_view();
  const GridView<const float> ggv = grid_view<const float>(gg.data(), G, G, G);
  const PointsView<float> gpv = points_view(grad_points.data(), n);
  VoxelGridSpec g0 = c.g, gnanp = c.g, g257 = c.g;
  g0.size = 0;
  gnanp.pitch = NAN;
  g257.size = 257;
  CollisionLossOptions bad_variant;
  bad_variant.variant = static_cast<VoxelizeVariant>(3);
  VoxelizeOutput no_grid = out, small_surf = out, cuda_ins = out, overlap = out;
  no_grid.grid = {};
  small_surf.surface = grid_view(surf.data(), G, G, G - 1);
  cuda_ins.inside.device = kCuda;
  overlap.grid = GridView<float>(grid.data(), {G, G, G}, {G, G, 1});
  std::vector<BadInputRow> rows = {
      {"out.grid missing", ErrorCode::kNullPointer, "out.grid", vox(P, S, c.g, {}, no_grid)},
      {"out.surface of another size", ErrorCode::kShapeMismatch, "out.surface",
       vox(P, S, c.g, {}, small_surf)},
      {"out.inside on another device", ErrorCode::kDeviceMismatch, "out.inside",
       vox(P, S, c.g, {}, cuda_ins)},
      {"out.grid planes overlap", ErrorCode::kBadStride, "out.grid", vox(P, S, c.g, {}, overlap)},
      {"points n x 2", ErrorCode::kShapeMismatch, "points",
       vox(PointsView<const float>(c.p.data(), {n, 2}, {3, 1}), S, c.g, {}, out)},
      {"points missing", ErrorCode::kNullPointer, "points", vox({}, S, c.g, {}, out)},
      {"points on another device", ErrorCode::kDeviceMismatch, "points",
       vox(PointsView<const float>(c.p.data(), {n, 3}, {3, 1}, kCuda), S, c.g, {}, out)},
      {"sdf too short", ErrorCode::kShapeMismatch, "sdf",
       vox(P, array_view(c.sdf.data(), n - 1), c.g, {}, out)},
      {"sdf missing with surface requested", ErrorCode::kNullPointer, "sdf",
       vox(P, {}, c.g, {}, out)},
      {"sdf on another device", ErrorCode::kDeviceMismatch, "sdf",
       vox(P, array_view(c.sdf.data(), n, kCuda), c.g, {}, out)},
      {"grid.size 0", ErrorCode::kInvalidArgument, "grid.size", vox(P, S, g0, {}, out)},
      {"grid.size 257", ErrorCode::kInvalidArgument, "grid.size", vox(P, S, g257, {}, out)},
      {"grid.pitch NaN", ErrorCode::kInvalidArgument, "grid.pitch", vox(P, S, gnanp, {}, out)},
      {"variant out of range", ErrorCode::kInvalidArgument, "options.variant",
       vox(P, S, c.g, bad_variant, out)},
      // backward
      {"grad_points missing", ErrorCode::kNullPointer, "grad_points", back(P, S, c.g, ggv, {}, {})},
      {"grad_points rows", ErrorCode::kShapeMismatch, "grad_points",
       back(P, S, c.g, ggv, {}, points_view(grad_points.data(), n - 1))},
      {"grad_points on another device", ErrorCode::kDeviceMismatch, "grad_points",
       back(P, S, c.g, ggv, {}, PointsView<float>(grad_points.data(), {n, 3}, {3, 1}, kCuda))},
      {"grad_grid of another size", ErrorCode::kShapeMismatch, "grad_grid",
       back(P, S, c.g, grid_view<const float>(gg.data(), G - 1, G, G), {}, gpv)},
      {"grad_grid NaN", ErrorCode::kInvalidArgument, "gradient",
       back(P, S, c.g, grid_view<const float>(gnan.data(), G, G, G), {}, gpv)},
      {"grad_surface without sdf", ErrorCode::kNullPointer, "sdf", back(P, {}, c.g, ggv, ggv, gpv)},
      {"backward grid.size 0", ErrorCode::kInvalidArgument, "grid.size",
       back(P, S, g0, ggv, {}, gpv)},
  };
  if (cuda_device_count() == 0) {
    // Every view claims the GPU; with none present the device itself is refused.
    const VoxelizeOutput on_gpu{
        GridView<float>(grid.data(), {G, G, G}, {G * G, G, 1}, kCuda), {}, {}};
    rows.push_back({"voxelize on an absent GPU", ErrorCode::kDeviceUnavailable, "device",
                    vox(PointsView<const float>(c.p.data(), {n, 3}, {3, 1}, kCuda),
                        ArrayView<const float>(), c.g, {}, on_gpu, kCuda)});
  }
  const std::uint64_t inputs = Digest().vec(c.p).vec(c.sdf).vec(gg).vec(gnan).value();
  EXPECT_GT(expect_bad_input_matrix(rows,
                                    [&] {
                                      return Digest()
                                          .vec(grid)
                                          .vec(surf)
                                          .vec(ins)
                                          .vec(grad_points)
                                          .vec(c.p)
                                          .vec(c.sdf)
                                          .value();
                                    }),
            20);
  EXPECT_EQ(Digest().vec(c.p).vec(c.sdf).vec(gg).vec(gnan).value(), inputs);
  // Control: the same outputs are written by a valid call.
  voxelize_points(P, S, c.g, {}, out);
  EXPECT_NE(grid, std::vector<float>(G * G * G, 3.0f));
}

TEST(ReliabilityCollision, RobotModelBadInputMatrixLeavesTheModelUnchanged) {
  const std::string urdf = testdata::data_dir() + "/panda/panda.urdf";
  if (!std::ifstream(urdf).good()) GTEST_SKIP() << "Panda URDF not found at " << urdf;
  const KinematicChain chain = KinematicChain::panda(KinematicChain::panda_suction_tool());
  RobotCollisionModel m = RobotCollisionModel::from_urdf_file(urdf, chain);
  Transform box = Transform::Identity();
  box.translation() = Eigen::Vector3d(0.5, 0.0, 0.2);
  m.add_box(box, Eigen::Vector3d(0.2, 0.2, 0.4));
  std::mt19937 rng(3);
  Eigen::MatrixXd qs(7, 24);
  for (int b = 0; b < qs.cols(); ++b)
    for (int j = 0; j < 7; ++j)
      qs(j, b) = std::uniform_real_distribution<double>(chain.lower()[j], chain.upper()[j])(rng);
  auto state = [&] {
    Digest d;
    d.pod(m.scene_size());
    for (const auto& l : m.links()) d.str(l);
    for (const auto& p : m.checked_pairs()) d.str(p.first).str(p.second);
    d.vec(m.check(qs));
    return d.value();
  };
  const Eigen::VectorXd home = KinematicChain::panda_home();
  Eigen::VectorXd nan_q = home;
  nan_q[3] = NAN;
  Eigen::MatrixXd qs_inf = qs;
  qs_inf(2, 5) = -INFINITY;
  Transform sheared = Transform::Identity();
  sheared.linear()(0, 1) = 0.3;
  Eigen::Matrix3Xd v(3, 3);
  v << 0, 1, 0, 0, 0, 1, 0, 0, 0;
  Eigen::Matrix3Xi f(3, 1);
  f << 0, 1, 3;
  // values finite but far too large (a review: prismatic values of 1e300 made link positions
  // inf and a pair's distance NaN; FCL's bounding volumes square coordinates)
  Eigen::VectorXd huge_q = home;
  huge_q[1] = 1e300;
  Eigen::MatrixXd qs_huge = qs;
  qs_huge(4, 3) = -1e12;
  Eigen::Matrix3Xd v_far = v;
  v_far(2, 1) = 1e200;
  Eigen::Matrix3Xi f_ok(3, 1);
  f_ok << 0, 1, 2;
  const std::string tiny_urdf =
      R"(<robot name="r"><link name="a"/><link name="b"/><joint name="j" type="revolute">)"
      R"(<parent link="a"/><child link="b"/><axis xyz="0 0 1"/>)"
      R"(<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>)";
  const KinematicChain other = KinematicChain::from_urdf_string(tiny_urdf, "a", "b");
  // the same robot with a 1e300 m collision box on link b (FCL's bounding volumes would be inf)
  const std::string huge_box_urdf =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_huge_box.urdf";
  std::ofstream(huge_box_urdf)
      << R"(<robot name="r"><link name="a"/><link name="b"><collision><geometry>)"
      << R"(<box size="1e300 0.1 0.1"/></geometry></collision></link>)"
      << R"(<joint name="j" type="revolute"><parent link="a"/><child link="b"/>)"
      << R"(<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>)"
      << "</robot>";
  const std::vector<BadInputRow> rows = {
      {"disable unknown link_a", ErrorCode::kInvalidArgument, "link_a",
       [&] { m.disable_pair("no_such_link", "panda_link3"); }},
      {"disable unknown link_b", ErrorCode::kInvalidArgument, "link_b",
       [&] { m.disable_pair("panda_link3", "no_such_link"); }},
      {"disable a link with itself", ErrorCode::kInvalidArgument, "both",
       [&] { m.disable_pair("panda_link3", "panda_link3"); }},
      {"box of zero size", ErrorCode::kInvalidArgument, "size[1]",
       [&] { m.add_box(box, Eigen::Vector3d(0.1, 0, 0.1)); }},
      {"sheared box pose", ErrorCode::kInvalidArgument, "T_base_box",
       [&] { m.add_box(sheared, Eigen::Vector3d(0.1, 0.1, 0.1)); }},
      {"mesh index out of range", ErrorCode::kInvalidArgument, "triangles",
       [&] { m.add_mesh(v, f, Transform::Identity()); }},
      {"self_collision 6 joints", ErrorCode::kShapeMismatch, "q",
       [&] { m.self_collision(Eigen::VectorXd::Zero(6)); }},
      {"scene_collision NaN joint", ErrorCode::kInvalidArgument, "q",
       [&] { m.scene_collision(nan_q); }},
      {"colliding_pairs NaN joint", ErrorCode::kInvalidArgument, "q",
       [&] { m.colliding_pairs(nan_q); }},
      {"check 8 rows", ErrorCode::kShapeMismatch, "qs",
       [&] { m.check(Eigen::MatrixXd::Zero(8, 4)); }},
      {"check infinite joint", ErrorCode::kInvalidArgument, "qs", [&] { m.check(qs_inf); }},
      {"check joint beyond 1e9", ErrorCode::kInvalidArgument, "qs", [&] { m.check(qs_huge); }},
      {"self_collision joint 1e300", ErrorCode::kInvalidArgument, "q",
       [&] { m.self_collision(huge_q); }},
      {"link_meshes joint 1e300", ErrorCode::kInvalidArgument, "q", [&] { m.link_meshes(huge_q); }},
      {"box of size 1e300", ErrorCode::kInvalidArgument, "size[0]",
       [&] { m.add_box(box, Eigen::Vector3d(1e300, 0.1, 0.1)); }},
      {"mesh vertex at 1e200", ErrorCode::kInvalidArgument, "vertices",
       [&] { m.add_mesh(v_far, f_ok, Transform::Identity()); }},
      {"URDF missing", ErrorCode::kIoError, "no_such.urdf",
       [&] { RobotCollisionModel::from_urdf_file("/nonexistent/no_such.urdf", chain); }},
      {"chain of another robot", ErrorCode::kInvalidArgument, "base link",
       [&] { RobotCollisionModel::from_urdf_file(urdf, other); }},
      {"URDF box of 1e300 m", ErrorCode::kParseError, "box size x",
       [&] { RobotCollisionModel::from_urdf_file(huge_box_urdf, other); }},
  };
  EXPECT_EQ(expect_bad_input_matrix(rows, state), 19);
  std::remove(huge_box_urdf.c_str());
  EXPECT_EQ(m.scene_size(), 1);
}

TEST(ReliabilityCollisionLoss, ConcurrentCallsOnSharedAndIndependentScenesMatchSequential) {
  const reference::Scene a = reference::random_scene(3, 60, 10, 31);
  const reference::Scene b = reference::random_scene(2, 40, 8, 32);
  const Cloud c = make_cloud(200, 12, 33);
  RefineOptions ro;
  ro.max_iterations = 4;
  struct Out {
    CollisionLossResult loss;
    RefineResult refined;
    std::vector<float> grid;
    std::vector<float> grad;
  };
  auto run = [&](const reference::Scene& s) {
    Out o;
    o.loss = collision_loss(s.objects(), s.fused());
    o.refined = refine_poses(s.objects(), s.fused(), ro);
    const int G = c.g.size;
    o.grid.assign(G * G * G, 0.0f);
    voxelize_points(c.points(), c.sdf_view(), c.g, {}, {grid_view(o.grid.data(), G, G, G), {}, {}});
    std::vector<float> dg(G * G * G, 1.0f);
    o.grad.assign(3 * c.n, 0.0f);
    voxelize_points_backward(c.points(), c.sdf_view(), c.g, {},
                             grid_view<const float>(dg.data(), G, G, G), {}, {},
                             points_view(o.grad.data(), c.n));
    return o;
  };
  const Out ref_a = run(a), ref_b = run(b);
  ASSERT_GT(ref_a.loss.gradient.cwiseAbs().maxCoeff(), 0.0);  // a real gradient to compare
  std::vector<Out> out(4);
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t) threads.emplace_back([&, t] { out[t] = run(t < 2 ? a : b); });
  for (auto& th : threads) th.join();
  for (int t = 0; t < 4; ++t) {
    const Out& r = t < 2 ? ref_a : ref_b;
    EXPECT_EQ(out[t].loss.loss, r.loss.loss) << t;
    EXPECT_EQ(out[t].loss.gradient, r.loss.gradient) << t;
    EXPECT_EQ(out[t].refined.loss_history, r.refined.loss_history) << t;
    EXPECT_EQ(out[t].refined.translations, r.refined.translations) << t;
    EXPECT_EQ(out[t].grid, r.grid) << t;
    EXPECT_EQ(out[t].grad, r.grad) << t;
  }
}

TEST(ReliabilityLimits, CollisionFamilyRefusesOversizedRequestsBeforeAllocating) {
  const reference::Scene s = reference::random_scene(1, 10, 4, 41);
  const Cloud c = make_cloud(8, 4, 42);
  std::vector<float> grid(64, 0.0f);
  testdata::AddressSpaceCap cap(std::uint64_t{1} << 30);
  // 2^28 + 1 points claimed over a small buffer: refused on the count, nothing is read.
  const PointsView<const float> huge(c.p.data(), {(std::int64_t{1} << 28) + 1, 3}, {3, 1});
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        voxelize_points(huge, {}, c.g, {}, {grid_view(grid.data(), 4, 4, 4), {}, {}});
      },
      ErrorCode::kResourceLimit, "points"));
  std::vector<CollisionObject> o = s.objects();
  o[0].points = huge;
  EXPECT_TRUE(testdata::ThrowsError([&] { collision_loss(o, s.fused()); },
                                    ErrorCode::kResourceLimit, "objects[0].points"));
  // 10^4 objects: refused on the count before any scene is packed.
  std::vector<CollisionObject> many(10000, s.objects()[0]);
  std::vector<FusedGrids> many_grids(10000, s.fused()[0]);
  EXPECT_TRUE(testdata::ThrowsError([&] { refine_poses(many, many_grids); },
                                    ErrorCode::kResourceLimit, "4096"));
  // A 2^20-cell grid edge (2^60 voxels) is outside the documented [1, 256].
  VoxelGridSpec g = c.g;
  g.size = 1 << 20;
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        voxelize_points(c.points(), {}, g, {}, {grid_view(grid.data(), 4, 4, 4), {}, {}});
      },
      ErrorCode::kInvalidArgument, "grid.size"));
}

namespace {

// Calls whose packed copies of 2^22 points (tens of MB) cannot be had under an address-space
// cap 16 MiB above the process's size: kOutOfMemory naming the call, not std::bad_alloc (before,
// these entry points let bad_alloc escape; found by a review). Returns the failed checks.
std::string collision_out_of_memory_scenario() {
  std::string failed;
  const auto check = [&](const ::testing::AssertionResult& ok, const char* what) {
    if (!ok) failed += std::string(what) + ": " + ok.message() + "; ";
  };
  const std::int64_t n = std::int64_t{1} << 22;
  std::vector<float> pts(static_cast<std::size_t>(3 * n)), sdf(static_cast<std::size_t>(n));
  for (std::int64_t i = 0; i < n; ++i) {
    pts[3 * i] = 0.01f * static_cast<float>(i % 97) / 97.0f;
    pts[3 * i + 1] = 0.01f * static_cast<float>(i % 89) / 89.0f;
    pts[3 * i + 2] = 0.01f * static_cast<float>(i % 83) / 83.0f;
    sdf[i] = 0.001f;
  }
  const reference::Scene s = reference::random_scene(1, 10, 8, 43);
  std::vector<CollisionObject> o = s.objects();
  o[0].points = points_view(pts.data(), n);
  o[0].sdf = array_view(sdf.data(), n);
  const std::vector<FusedGrids> g = s.fused();
  std::vector<float> out(512, 0.0f);
  const PointsView<const float> few = points_view(pts.data(), 1000);
  // the worker threads exist before the cap (on many cores their stacks alone would exceed it;
  // found by a review): small calls on the threaded paths
  (void)collision_loss(s.objects(), g);
  (void)icp(few, few, Eigen::Vector4d(0, 0, 0, 1), Eigen::Vector3d::Zero());
  {
    testdata::AddressSpaceCap cap(std::uint64_t{16} << 20);
    if (!cap.active()) return "address-space cap unavailable";
    using testdata::ThrowsError;
    check(ThrowsError([&] { collision_loss(o, g); }, ErrorCode::kOutOfMemory, "collision_loss"),
          "collision_loss");
    check(ThrowsError([&] { refine_poses(o, g); }, ErrorCode::kOutOfMemory, "refine_poses"),
          "refine_poses");
    check(
        ThrowsError([&] { CollisionProblem p(o, g); }, ErrorCode::kOutOfMemory, "CollisionProblem"),
        "CollisionProblem");
    check(ThrowsError(
              [&] {
                voxelize_points(o[0].points, o[0].sdf, o[0].grid, {},
                                {grid_view(out.data(), 8, 8, 8), {}, {}});
              },
              ErrorCode::kOutOfMemory, "voxelize_points"),
          "voxelize_points");
    check(ThrowsError(
              [&] { icp(few, o[0].points, Eigen::Vector4d(0, 0, 0, 1), Eigen::Vector3d::Zero()); },
              ErrorCode::kOutOfMemory, "icp"),
          "icp");
    using Metric =
        double (*)(PointsView<const float>, const Eigen::Vector4d&, const Eigen::Vector3d&,
                   const Eigen::Vector4d&, const Eigen::Vector3d&);
    const std::pair<Metric, const char*> metrics[] = {{pose_add, "pose_add"},
                                                      {pose_add_s, "pose_add_s"}};
    for (const auto& entry : metrics) {  // (clang 14 cannot capture structured bindings)
      const Metric metric = entry.first;
      const char* const name = entry.second;
      const Eigen::Vector4d q(0, 0, 0, 1);
      const Eigen::Vector3d t = Eigen::Vector3d::Zero();
      check(ThrowsError([&] { metric(o[0].points, q, t, q, t); }, ErrorCode::kOutOfMemory, name),
            name);
    }
  }
  // and the calls work on small inputs once the cap is lifted
  check(collision_loss(s.objects(), g).gradient.allFinite() ? ::testing::AssertionSuccess()
                                                            : ::testing::AssertionFailure(),
        "collision_loss after the cap");
  return failed;
}

}  // namespace

// In a fresh process, as the other address-space-cap tests.
TEST(ReliabilityCollision, OutOfMemoryIsKOutOfMemoryNamingTheCall) {
  testdata::expect_scenario_in_fresh_process(collision_out_of_memory_scenario);
}

// Refinement keeps its iterates where the loss is defined: learning rates large enough to throw
// the poses beyond 1e6 m are kBackendError (it returned such poses before, which collision_loss
// then refused; found by a review).
TEST(ReliabilityCollision, RefinementThatLeavesTheLossRangeIsAnError) {
  const reference::Scene s = reference::random_scene(3, 200, 16, 5);
  RefineOptions ro;
  ro.lr_translation = 1e7;
  EXPECT_TRUE(testdata::ThrowsError([&] { refine_poses(s.objects(), s.fused(), ro); },
                                    ErrorCode::kBackendError, "learning rates are too large"));
  ro.lr_translation = 0.001;
  EXPECT_NO_THROW(refine_poses(s.objects(), s.fused(), ro));
}

// Metrics refuse what they cannot measure: a negative error (pose_accuracy counted it as accurate;
// pose_auc refused it) and translations beyond 1e9 m (pose_add returned inf); messages name the
// arguments (found by a review).
TEST(ReliabilityCollision, PoseMetricsRefuseNegativeErrorsAndHugeTranslations) {
  EXPECT_TRUE(testdata::ThrowsError(
      [] {
        pose_accuracy({-1.0, 0.5}, 0.02);
      },
      ErrorCode::kInvalidArgument, "negative"));
  const std::vector<float> pts = {0, 0, 0, 0.1f, 0, 0};
  const Eigen::Vector4d q(0, 0, 0, 1);
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        pose_add(points_view(pts.data(), 2), q, Eigen::Vector3d(1e308, 0, 0), q,
                 Eigen::Vector3d::Zero());
      },
      ErrorCode::kInvalidArgument, "(q1, t1)"));
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        pose_add_s(points_view(pts.data(), 2), q, Eigen::Vector3d::Zero(), q,
                   Eigen::Vector3d(0, -2e9, 0));
      },
      ErrorCode::kInvalidArgument, "(q2, t2)"));
  EXPECT_NEAR(pose_add(points_view(pts.data(), 2), q, Eigen::Vector3d(1e8, 0, 0), q,
                       Eigen::Vector3d(1e8, 0, 0)),
              0.0, 1e-12);
}

// A mesh whose header asks for more memory than there is: kOutOfMemory (assimp catches the
// std::bad_alloc itself, and it was reported as a parse error; found by a review). A 40-byte OFF
// file claiming 400M vertices, in a fresh process under an address-space cap.
TEST(ReliabilityCollision, MeshAskingForTooMuchMemoryIsOutOfMemory) {
  testdata::expect_scenario_in_fresh_process([] {
    const std::string off = "OFF\n400000000 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n";
    testdata::AddressSpaceCap cap(std::uint64_t{256} << 20);
    if (!cap.active()) return std::string("address-space cap unavailable");
    try {
      model_points_from_mesh_memory(off.data(), off.size(), "off", 0.01);
      return std::string("no error");
    } catch (const Error& e) {
      const std::string m = e.what();
      return e.code() == ErrorCode::kOutOfMemory &&
                     m.find("out of memory reading mesh in memory") != std::string::npos
                 ? std::string()
                 : "not kOutOfMemory naming the mesh: " + m;
    }
  });
}
