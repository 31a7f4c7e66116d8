// Fuzz target: argument validation and kernels of the collision-loss family with fuzzed point
// sets (shapes, strides incl. 0 / -1, NaN / inf / huge values), SDFs, poses, grid specs, fused
// grids and options: voxelize_points (+ backward), collision_loss, refine_poses (<= 4
// iterations), icp, pose_add / pose_add_s, and model_points_from_triangles on fuzzed triangles.
// Grids are kept small (<= 12^3) so each run is fast. Anything other than a result or a
// pilekit::Error is a finding, and so is an output buffer a refused call wrote to, or a result
// of the wrong size.

#include <algorithm>
#include <cmath>
#include <cstring>
#include <memory>
#include <cstdint>
#include <cstdlib>
#include <string>
#include <vector>

#include "fuzz/fuzz_input.hpp"
#include "pilekit/pilekit.hpp"
#include "support/digest.hpp"

namespace {

using pilekit::testdata::Digest;

// Owns the buffer behind a fuzzed n x 3 point view.
struct Points {
  std::vector<float> buf;
  pilekit::PointsView<const float> view;
  void make(fuzz::Input& in, std::int64_t max_n = 24) {
    const std::int64_t n = in.small(-1, static_cast<int>(max_n));
    const std::int64_t c = in.get<std::uint8_t>() < 20 ? in.small(-1, 4) : 3;
    std::int64_t s0, s1;
    fuzz::strides(in, n, c, s0, s1);
    buf.resize(fuzz::extent(n, c, s0, s1));
    for (float& v : buf) v = static_cast<float>(in.real(0.001));
    view = pilekit::PointsView<const float>(buf.data(), {n, c}, {s0, s1});
  }
};

struct Sdf {
  std::vector<float> buf;
  pilekit::ArrayView<const float> view;
  void make(fuzz::Input& in, std::int64_t n) {
    const std::int64_t m = in.get<std::uint8_t>() < 20 ? in.small(-1, 8) : n;
    const std::int64_t s = in.get<std::uint8_t>() < 20 ? in.small(-1, 2) : 1;
    buf.resize(m > 0 && s > 0 ? 1 + (m - 1) * s : 1);
    for (float& v : buf) v = static_cast<float>(in.real(0.0005));
    view = pilekit::ArrayView<const float>(buf.data(), {m}, {s});
  }
};

pilekit::VoxelGridSpec grid_spec(fuzz::Input& in) {
  pilekit::VoxelGridSpec g;
  g.size = in.get<std::uint8_t>() < 10 ? in.small(-1, 3) * 150 : in.small(1, 12);
  g.pitch = in.bit() ? 0.01 : in.real(1e-3);
  g.origin = Eigen::Vector3d::Constant(-0.5 * g.size * 0.01);
  if (in.bit()) g.origin = Eigen::Vector3d(in.real(), in.real(), in.real());
  return g;
}

pilekit::CollisionLossOptions loss_options(fuzz::Input& in) {
  pilekit::CollisionLossOptions o;
  o.variant = static_cast<pilekit::VoxelizeVariant>(in.small(0, 2));  // 2: not an enumerator
  o.normalization = static_cast<pilekit::LossNormalization>(in.small(0, 2));
  if (in.bit()) o.sdf_offset = in.real(1e-3);
  return o;
}

// Owns the buffer of a size^3 grid view; sometimes the wrong size or strides.
struct Grid {
  std::vector<float> buf;
  pilekit::GridView<float> view;
  void make(fuzz::Input& in, int size, bool allow_empty) {
    if (allow_empty && in.bit()) return;
    std::int64_t n[3] = {size, size, size};
    if (in.get<std::uint8_t>() < 20) n[in.small(0, 2)] = in.small(-1, 13);
    std::int64_t s[3] = {n[1] * n[2], n[2], 1};
    if (in.get<std::uint8_t>() < 20) s[in.small(0, 2)] = in.small(-1, 3);
    buf.resize(fuzz::extent3(n[0], n[1], n[2], s[0], s[1], s[2]));
    for (float& v : buf)
      v = in.get<std::uint8_t>() < 250 ? in.small(0, 4) * 0.25f : float(in.real());
    view = pilekit::GridView<float>(buf.data(), {n[0], n[1], n[2]}, {s[0], s[1], s[2]});
  }
  std::uint64_t digest() const { return Digest().vec(buf).value(); }
};

void voxelize(fuzz::Input& in) {
  Points p;
  p.make(in);
  Sdf sdf;
  sdf.make(in, p.view.shape[0]);
  if (in.bit()) sdf.view = {};
  const pilekit::VoxelGridSpec g = grid_spec(in);
  const pilekit::CollisionLossOptions o = loss_options(in);
  const int size = g.size > 0 && g.size <= 16 ? g.size : 4;
  Grid grid, surface, inside;
  grid.make(in, size, false);
  surface.make(in, size, true);
  inside.make(in, size, true);
  const std::uint64_t before =
      Digest().pod(grid.digest()).pod(surface.digest()).pod(inside.digest()).value();
  try {
    pilekit::voxelize_points(p.view, sdf.view, g, o, {grid.view, surface.view, inside.view});
  } catch (const pilekit::Error&) {
    if (Digest().pod(grid.digest()).pod(surface.digest()).pod(inside.digest()).value() != before)
      std::abort();  // a refused call wrote to its outputs
    throw;
  }
  // backward with the forward's outputs as upstream gradients
  std::vector<float> gp(std::max<std::int64_t>(1, 3 * p.view.shape[0]), -7.0f);
  pilekit::voxelize_points_backward(
      p.view, sdf.view, g, o, pilekit::GridView<const float>(grid.view),
      pilekit::GridView<const float>(surface.view), pilekit::GridView<const float>(inside.view),
      pilekit::PointsView<float>(gp.data(), {p.view.shape[0], 3}, {3, 1}));
}

// Objects with their buffers; grids sized to each object's spec.
struct Scene {
  std::vector<Points> pts;
  std::vector<Sdf> sdf;
  std::vector<Grid> self, other, free;
  std::vector<pilekit::CollisionObject> objects;
  std::vector<pilekit::FusedGrids> grids;
  void make(fuzz::Input& in) {
    const int n = in.small(0, 3);
    pts.resize(n), sdf.resize(n), self.resize(n), other.resize(n), free.resize(n);
    for (int i = 0; i < n; ++i) {
      pts[i].make(in, 16);
      sdf[i].make(in, pts[i].view.shape[0]);
      pilekit::CollisionObject o{pts[i].view, sdf[i].view};
      if (in.bit()) o.quaternion_xyzw = Eigen::Vector4d(in.real(), in.real(), in.real(), in.real());
      if (in.bit()) o.translation = Eigen::Vector3d(in.real(), in.real(), in.real());
      o.grid = grid_spec(in);
      objects.push_back(o);
    }
    const int ng = in.get<std::uint8_t>() < 20 ? in.small(0, 3) : n;
    for (int i = 0; i < ng; ++i) {
      const int size = i < n && objects[i].grid.size > 0 && objects[i].grid.size <= 16
                           ? objects[i].grid.size
                           : 4;
      if (i >= n) self.emplace_back(), other.emplace_back(), free.emplace_back();
      self[i].make(in, size, in.get<std::uint8_t>() < 10);
      other[i].make(in, size, true);
      free[i].make(in, size, true);
      pilekit::FusedGrids f{pilekit::GridView<const float>(self[i].view),
                            pilekit::GridView<const float>(other[i].view),
                            pilekit::GridView<const float>(free[i].view)};
      if (in.bit()) f.pitch = i < n && in.bit() ? objects[i].grid.pitch : in.real(1e-3);
      grids.push_back(f);
    }
  }
};

void loss(fuzz::Input& in) {
  Scene s;
  s.make(in);
  const pilekit::CollisionLossOptions o = loss_options(in);
  // CollisionProblem must refuse exactly what collision_loss refuses (the scene in its
  // constructor, a failing evaluation in evaluate()), with the same message, and give its values.
  std::string problem_error, loss_error;
  std::unique_ptr<pilekit::CollisionProblem> problem;
  try {
    problem = std::make_unique<pilekit::CollisionProblem>(s.objects, s.grids, o);
  } catch (const pilekit::Error& e) {
    problem_error = e.what();
  }
  pilekit::CollisionLossResult r;
  try {
    r = pilekit::collision_loss(s.objects, s.grids, o);
  } catch (const pilekit::Error& e) {
    loss_error = e.what();
  }
  if (problem && !loss_error.empty()) {
    try {
      problem->evaluate(problem->initial_poses());
    } catch (const pilekit::Error& e) {
      problem_error = e.what();
    }
  }
  if (problem_error != loss_error) std::abort();
  if (!loss_error.empty()) return;
  const auto n = static_cast<Eigen::Index>(s.objects.size());
  if (r.positive.size() != n || r.negative.size() != n || r.gradient.rows() != n ||
      r.gradient.cols() != 7 || !std::isfinite(r.loss) || !r.gradient.allFinite())
    std::abort();
  const pilekit::CollisionLossResult e = problem->evaluate(problem->initial_poses());
  if (std::memcmp(&e.loss, &r.loss, sizeof(double)) != 0 ||
      !(e.gradient.array() == r.gradient.array()).all())
    std::abort();
  // Fuzzed poses (also of the wrong shape): a clear error or a finite result.
  Eigen::MatrixXd P = problem->initial_poses();
  if (in.bit()) P.conservativeResize(in.small(0, 5), in.small(5, 8));
  for (Eigen::Index i = 0; i < P.size(); ++i)
    if (in.bit()) P.data()[i] += in.real();
  const pilekit::CollisionLossResult f = problem->evaluate(P);
  if (!std::isfinite(f.loss) || !f.gradient.allFinite()) std::abort();
}

void refine(fuzz::Input& in) {
  Scene s;
  s.make(in);
  pilekit::RefineOptions o;
  o.loss = loss_options(in);
  o.max_iterations = in.small(-1, 4);
  if (in.bit()) o.lr_quaternion = in.real(1e-3), o.lr_translation = in.real(1e-4);
  if (in.bit()) o.adam_beta1 = in.real(), o.adam_beta2 = in.real(), o.adam_eps = in.real(1e-9);
  if (in.bit())
    o.early_stop_window = in.small(-1, 3), o.early_stop_threshold = in.real(),
    o.early_stop_patience = in.small(-1, 2);
  const pilekit::RefineResult r = pilekit::refine_poses(s.objects, s.grids, o);
  if (r.quaternions_xyzw.size() != s.objects.size() || r.translations.size() != s.objects.size() ||
      r.iterations > o.max_iterations ||
      r.loss_history.size() != static_cast<std::size_t>(r.iterations) + 1)
    std::abort();
}

void icp(fuzz::Input& in) {
  Points model, observed;
  model.make(in, 20);
  observed.make(in, 20);
  pilekit::IcpOptions o;
  o.point_to_plane = in.bit();
  o.max_iterations = in.small(-1, 5);
  if (in.bit()) o.max_correspondence_distance = in.real(1e-3);
  o.normal_neighbours = in.small(-1, 12);
  if (in.bit()) o.convergence_translation = in.real(1e-6);
  const Eigen::Vector4d q(in.real(), in.real(), in.real(), 1 + in.real());
  const Eigen::Vector3d t(in.real(), in.real(), in.real());
  const pilekit::IcpResult r = pilekit::icp(model.view, observed.view, q, t, o);
  if (!r.quaternion_xyzw.allFinite() || !r.translation.allFinite()) std::abort();
  if (in.bit())
    pilekit::pose_add(model.view, q, t, r.quaternion_xyzw, r.translation);
  else
    pilekit::pose_add_s(model.view, q, t, r.quaternion_xyzw, r.translation);
}

void triangles(fuzz::Input& in) {
  std::vector<float> v(3 * in.small(0, 8) + (in.get<std::uint8_t>() < 20 ? in.small(0, 2) : 0));
  for (float& x : v) x = static_cast<float>(in.real(0.003));
  std::vector<std::int32_t> f(3 * in.small(0, 8) +
                              (in.get<std::uint8_t>() < 20 ? in.small(0, 2) : 0));
  for (auto& i : f) i = in.small(-1, static_cast<int>(v.size() / 3));
  double pitch = in.bit() ? 0.02 * in.small(1, 8) : in.real(1e-3);
  // A valid but fine pitch is a legitimately slow request (up to 1024^3 voxels): keep valid
  // pitches at >= 1/12 of the largest extent so each input stays fast; invalid ones stay.
  float lo = 0, hi = 0;
  for (float x : v)
    if (std::isfinite(x)) lo = std::min(lo, x), hi = std::max(hi, x);
  if (pitch > 0 && std::isfinite(pitch)) pitch = std::max(pitch, (double(hi) - lo) / 12);
  const pilekit::ModelPoints m = pilekit::model_points_from_triangles(v, f, pitch);
  if (m.points.size() != 3 * m.sdf.size()) std::abort();
  for (float d : m.sdf)
    if (!(d >= 0) || !std::isfinite(d)) std::abort();
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size > 8192) return 0;
  fuzz::Input in{data, size};
  try {
    switch (in.small(0, 4)) {
      case 0:
        voxelize(in);
        break;
      case 1:
        loss(in);
        break;
      case 2:
        refine(in);
        break;
      case 3:
        icp(in);
        break;
      default:
        triangles(in);
        break;
    }
  } catch (const pilekit::Error&) {
  }
  return 0;
}
