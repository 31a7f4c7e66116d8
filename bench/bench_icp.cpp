// ICP benchmarks: point-to-point and point-to-plane rigid ICP of a partial view onto a model's
// surface samples, pilekit::icp against Open3D's legacy pipelines::registration::RegistrationICP
// (same points, same initial pose, same correspondence distance, 15 iterations each: both
// convergence tests are disabled so that every run does the same work). Names follow
// <Kernel>/<case>/<impl>; the counters report the pose error after the run, so that equal work
// also shows an equal result.
//
// Case: the pick demo's use (examples/pick_demo.cpp): 1,000 observed points (three faces of an
// 8 x 6 x 4 cm box seen from one side, 1 mm noise) registered to 2,000 samples of the whole
// surface, from an initial pose 5 mm and 3 degrees off.

#include <benchmark/benchmark.h>

#include <Eigen/Geometry>
#include <cmath>
#include <random>
#include <vector>

#include "pilekit/pilekit.hpp"

#ifdef PILEKIT_HAVE_OPEN3D
#include <open3d/Open3D.h>
#endif

using namespace pilekit;

namespace {

// Scenario constants: do not change, or results stop being comparable with bench/RESULTS.md.
constexpr unsigned kSeed = 7;
constexpr int kModel = 2000, kObserved = 1000, kIterations = 15;
constexpr double kMaxCorrespondence = 0.02;  // m (IcpOptions' default)

struct IcpCase {
  std::vector<float> model;     // surface samples, model frame
  std::vector<float> observed;  // world frame
  Eigen::Isometry3d truth;      // model -> world
  Eigen::Isometry3d initial;
};

// A point on the surface of the box [-h, h] (face chosen by area).
Eigen::Vector3d box_surface(const Eigen::Vector3d& h, std::mt19937& rng, bool visible_only) {
  std::uniform_real_distribution<double> U(-1.0, 1.0);
  const double area[3] = {h.y() * h.z(), h.x() * h.z(), h.x() * h.y()};
  std::uniform_real_distribution<double> A(0.0, area[0] + area[1] + area[2]);
  const double a = A(rng);
  const int axis = a < area[0] ? 0 : a < area[0] + area[1] ? 1 : 2;
  Eigen::Vector3d p(U(rng) * h.x(), U(rng) * h.y(), U(rng) * h.z());
  // the visible faces: +x, +y, +z (a camera up and to one side)
  p[axis] = visible_only || U(rng) > 0 ? h[axis] : -h[axis];
  return p;
}

const IcpCase& icp_case() {
  static const IcpCase c = [] {
    IcpCase c;
    std::mt19937 rng(kSeed);
    const Eigen::Vector3d h(0.04, 0.03, 0.02);
    for (int i = 0; i < kModel; ++i) {
      const Eigen::Vector3d p = box_surface(h, rng, false);
      c.model.insert(c.model.end(), {float(p.x()), float(p.y()), float(p.z())});
    }
    c.truth = Eigen::Translation3d(0.5, -0.1, 0.05) *
              Eigen::AngleAxisd(0.7, Eigen::Vector3d(0.2, 0.3, 1.0).normalized());
    std::normal_distribution<double> noise(0.0, 0.001);
    for (int i = 0; i < kObserved; ++i) {
      const Eigen::Vector3d p =
          c.truth * box_surface(h, rng, true) + Eigen::Vector3d(noise(rng), noise(rng), noise(rng));
      c.observed.insert(c.observed.end(), {float(p.x()), float(p.y()), float(p.z())});
    }
    c.initial = Eigen::Translation3d(0.004, -0.003, 0.0) * c.truth *
                Eigen::AngleAxisd(3.0 * M_PI / 180.0, Eigen::Vector3d(1, 1, 0).normalized());
    return c;
  }();
  return c;
}

Eigen::Vector4d quat_xyzw(const Eigen::Isometry3d& T) {
  const Eigen::Quaterniond q(T.rotation());
  return Eigen::Vector4d(q.x(), q.y(), q.z(), q.w());
}

void report(benchmark::State& st, const Eigen::Isometry3d& T) {
  const Eigen::Isometry3d E = icp_case().truth.inverse() * T;
  st.counters["err_mm"] = 1e3 * E.translation().norm();
  st.counters["err_deg"] = Eigen::AngleAxisd(E.rotation()).angle() * 180.0 / M_PI;
  st.counters["threads"] = cpu_thread_count();
}

void BM_icp_pilekit(benchmark::State& st, bool point_to_plane) {
  const IcpCase& c = icp_case();
  // the observed points move onto the model: icp(model = observed, observed = model samples)
  // on the inverse pose, as the pick demo runs it
  IcpOptions o;
  o.point_to_plane = point_to_plane;
  o.max_iterations = kIterations;
  o.max_correspondence_distance = kMaxCorrespondence;
  o.convergence_translation = 0;  // never stops early
  const Eigen::Isometry3d T0 = c.initial.inverse();
  IcpResult r;
  for (auto _ : st) {
    r = icp(points_view<const float>(c.observed.data(), kObserved),
            points_view<const float>(c.model.data(), kModel), quat_xyzw(T0), T0.translation(), o);
    benchmark::DoNotOptimize(r.translation.data());
  }
  const Eigen::Quaterniond q(r.quaternion_xyzw[3], r.quaternion_xyzw[0], r.quaternion_xyzw[1],
                             r.quaternion_xyzw[2]);
  const Eigen::Isometry3d T_M_W = Eigen::Translation3d(r.translation) * q;
  report(st, T_M_W.inverse());
  st.counters["iterations"] = r.iterations;
}

#ifdef PILEKIT_HAVE_OPEN3D
void BM_icp_open3d(benchmark::State& st, bool point_to_plane) {
  namespace reg = open3d::pipelines::registration;
  const IcpCase& c = icp_case();
  open3d::geometry::PointCloud source, target;
  for (int i = 0; i < kObserved; ++i)
    source.points_.emplace_back(c.observed[3 * i], c.observed[3 * i + 1], c.observed[3 * i + 2]);
  for (int i = 0; i < kModel; ++i)
    target.points_.emplace_back(c.model[3 * i], c.model[3 * i + 1], c.model[3 * i + 2]);
  const reg::ICPConvergenceCriteria crit(0.0, 0.0, kIterations);
  const Eigen::Matrix4d T0 = c.initial.inverse().matrix();
  reg::RegistrationResult r;
  for (auto _ : st) {
    if (point_to_plane) {
      // pilekit::icp estimates the target's normals (k = 10) inside each call: so does this case
      open3d::geometry::PointCloud t = target;
      t.EstimateNormals(open3d::geometry::KDTreeSearchParamKNN(10), false);
      r = reg::RegistrationICP(source, t, kMaxCorrespondence, T0,
                               reg::TransformationEstimationPointToPlane(), crit);
    } else {
      r = reg::RegistrationICP(source, target, kMaxCorrespondence, T0,
                               reg::TransformationEstimationPointToPoint(), crit);
    }
    benchmark::DoNotOptimize(r.transformation_.data());
  }
  Eigen::Isometry3d T_M_W;
  T_M_W.matrix() = r.transformation_;
  report(st, T_M_W.inverse());
}
#endif

}  // namespace

BENCHMARK_CAPTURE(BM_icp_pilekit, p2p, false)
    ->Name("Icp/1000obs_2000model_15it_point_to_point/pilekit_cpu")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_icp_pilekit, p2l, true)
    ->Name("Icp/1000obs_2000model_15it_point_to_plane/pilekit_cpu")
    ->Unit(benchmark::kMillisecond);
#ifdef PILEKIT_HAVE_OPEN3D
BENCHMARK_CAPTURE(BM_icp_open3d, p2p, false)
    ->Name("Icp/1000obs_2000model_15it_point_to_point/open3d")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_icp_open3d, p2l, true)
    ->Name("Icp/1000obs_2000model_15it_point_to_plane/open3d")
    ->Unit(benchmark::kMillisecond);
#endif
