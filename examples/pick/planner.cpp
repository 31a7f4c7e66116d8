#include "examples/pick/planner.hpp"

#include <fcl/fcl.h>
#include <ompl/base/MotionValidator.h>
#include <ompl/base/spaces/RealVectorStateSpace.h>
#include <ompl/geometric/SimpleSetup.h>
#include <ompl/geometric/planners/rrt/RRTConnect.h>
#include <ompl/util/Console.h>
#include <ompl/util/RandomNumbers.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <deque>
#include <functional>

namespace pilekit_pick {

namespace {

using Bvh = fcl::BVHModel<fcl::OBBRSSd>;

std::shared_ptr<Bvh> make_bvh(const pilekit_sim::TriMesh& mesh) {
  auto model = std::make_shared<Bvh>();
  std::vector<fcl::Vector3d> v;
  std::vector<fcl::Triangle> t;
  for (const auto& p : mesh.vertices) v.emplace_back(p.cast<double>());
  for (const auto& f : mesh.triangles) t.emplace_back(f[0], f[1], f[2]);
  model->beginModel();
  model->addSubModel(v, t);
  model->endModel();
  return model;
}

}  // namespace

double trajectory_length(const JointPath& path) {
  double len = 0;
  for (size_t i = 1; i < path.size(); ++i) len += (path[i] - path[i - 1]).norm();
  return len;
}

JointPath interpolate(const JointPath& path, double max_step) {
  JointPath out;
  if (path.empty()) return out;
  out.push_back(path.front());
  for (size_t i = 1; i < path.size(); ++i) {
    const Eigen::VectorXd d = path[i] - path[i - 1];
    const int n = std::max(1, static_cast<int>(std::ceil(d.cwiseAbs().maxCoeff() / max_step)));
    for (int k = 1; k <= n; ++k) out.push_back(path[i - 1] + d * (static_cast<double>(k) / n));
  }
  return out;
}

struct JointPlanner::Impl {
  const pilekit::KinematicChain& chain;
  const pilekit::RobotCollisionModel& robot;
  std::vector<std::unique_ptr<fcl::CollisionObjectd>> obstacles;
  std::shared_ptr<Bvh> held;
  Eigen::Isometry3d T_tcp_obj = Eigen::Isometry3d::Identity();

  Impl(const pilekit::KinematicChain& c, const pilekit::RobotCollisionModel& r)
      : chain(c), robot(r) {}

  bool held_collides(const Eigen::VectorXd& q) const {
    if (!held) return false;
    // Geometry-level collide: no CollisionObject per call (its constructor writes the shared
    // mesh's local bounding box, a race when motions are checked on several threads).
    const Eigen::Isometry3d T = chain.fk(q) * T_tcp_obj;
    fcl::Transform3d tf = fcl::Transform3d::Identity();
    tf.linear() = T.rotation();
    tf.translation() = T.translation();
    for (const auto& o : obstacles) {
      fcl::CollisionRequestd req;
      fcl::CollisionResultd res;
      if (fcl::collide(held.get(), tf, o->collisionGeometry().get(), o->getTransform(), req,
                       res) > 0)
        return true;
    }
    return false;
  }

  bool valid(const Eigen::VectorXd& q) const {
    for (int j = 0; j < chain.dof(); ++j)
      if (q[j] < chain.lower()[j] || q[j] > chain.upper()[j]) return false;
    if (robot.self_collision(q) || robot.scene_collision(q)) return false;
    return !held_collides(q);
  }
};

namespace {

/// OMPL motion validation with the states of a motion checked in parallel (the robot model's
/// const queries and the FCL checks of the held object are thread-safe): the states at
/// j / n of the segment, j = 1 .. n, n = OMPL's validSegmentCount (the spacing of OMPL's
/// DiscreteMotionValidator), visited in bisection order so that a collision in the middle is found
/// early; once one is found, the states after it in the segment are no longer checked. The answer
/// is the same as checking them one by one.
class ParallelMotionValidator : public ompl::base::MotionValidator {
 public:
  using Valid = std::function<bool(const Eigen::VectorXd&)>;
  ParallelMotionValidator(const ompl::base::SpaceInformationPtr& si, Valid valid, int dof)
      : ompl::base::MotionValidator(si), valid_fn_(std::move(valid)), dof_(dof) {}

  bool checkMotion(const ompl::base::State* s1, const ompl::base::State* s2) const override {
    return first_invalid(s1, s2, nullptr) < 0;
  }

  bool checkMotion(const ompl::base::State* s1, const ompl::base::State* s2,
                   std::pair<ompl::base::State*, double>& last_valid) const override {
    int n = 0;
    const int k = first_invalid(s1, s2, &n);
    if (k < 0) return true;
    const double t = static_cast<double>(k - 1) / n;  // the state before the first invalid one
    if (last_valid.first) si_->getStateSpace()->interpolate(s1, s2, t, last_valid.first);
    last_valid.second = t;
    return false;
  }

 private:
  /// Index j in 1 .. n of the first invalid state along the segment, or -1.
  int first_invalid(const ompl::base::State* s1, const ompl::base::State* s2, int* n_out) const {
    using RV = ompl::base::RealVectorStateSpace::StateType;
    const auto* a = s1->as<RV>();
    const auto* b = s2->as<RV>();
    const int n = std::max(1u, si_->getStateSpace()->validSegmentCount(s1, s2));
    if (n_out) *n_out = n;
    const std::vector<int>& order = bisection_order(n);
    std::atomic<int> first{n + 1};
    tbb::parallel_for(tbb::blocked_range<int>(0, n, 4), [&](const tbb::blocked_range<int>& r) {
      Eigen::VectorXd q(dof_);
      for (int i = r.begin(); i != r.end(); ++i) {
        const int j = order[i];
        if (j >= first.load(std::memory_order_relaxed)) continue;
        const double t = static_cast<double>(j) / n;
        for (int d = 0; d < dof_; ++d) q[d] = a->values[d] + t * (b->values[d] - a->values[d]);
        if (!valid_fn_(q)) {
          int f = first.load(std::memory_order_relaxed);
          while (j < f && !first.compare_exchange_weak(f, j, std::memory_order_relaxed)) {
          }
        }
      }
    });
    const int k = first.load();
    if (k <= n) {
      ++invalid_;
      return k;
    }
    ++valid_;
    return -1;
  }

  /// 1 .. n in bisection order: n, then the middle of 1 .. n - 1, then the middles of its
  /// halves, ... (every j once). Built once per n and thread (it depends on n only).
  static const std::vector<int>& bisection_order(int n) {
    // (a deque: growing it keeps the references a running check holds valid)
    thread_local std::deque<std::vector<int>> cache;
    if (cache.size() <= static_cast<std::size_t>(n)) cache.resize(n + 1);
    std::vector<int>& order = cache[n];
    if (!order.empty()) return order;
    order.reserve(n);
    order.push_back(n);
    std::deque<std::pair<int, int>> spans{{1, n - 1}};
    while (!spans.empty()) {
      const auto [lo, hi] = spans.front();
      spans.pop_front();
      if (lo > hi) continue;
      const int mid = (lo + hi) / 2;
      order.push_back(mid);
      spans.emplace_back(lo, mid - 1);
      spans.emplace_back(mid + 1, hi);
    }
    return order;
  }

  Valid valid_fn_;
  int dof_;
};

}  // namespace

JointPlanner::JointPlanner(const pilekit::KinematicChain& chain,
                           const pilekit::RobotCollisionModel& robot)
    : impl_(new Impl(chain, robot)) {
  ompl::msg::setLogLevel(ompl::msg::LOG_WARN);
}
JointPlanner::~JointPlanner() = default;

void JointPlanner::seed(unsigned seed) { ompl::RNG::setSeed(seed == 0 ? 1 : seed); }

void JointPlanner::set_object_obstacles(
    const std::vector<std::pair<pilekit_sim::TriMesh, Eigen::Isometry3d>>& obstacles) {
  impl_->obstacles.clear();
  for (const auto& [mesh, pose] : obstacles)
    impl_->obstacles.emplace_back(
        new fcl::CollisionObjectd(make_bvh(mesh), pose.rotation(), pose.translation()));
}

void JointPlanner::attach(const pilekit_sim::TriMesh& mesh, const Eigen::Isometry3d& T_tcp_obj) {
  // Shrunk by 4 mm per side about its box centre: the resting contacts of a picked object with
  // its neighbours are not collisions (FCL reports touching meshes as colliding).
  pilekit_sim::TriMesh shrunk = mesh;
  const Eigen::AlignedBox3f box = mesh.bounds();
  const Eigen::Vector3f c = box.center(), e = box.sizes();
  for (auto& v : shrunk.vertices)
    for (int k = 0; k < 3; ++k)
      v[k] = c[k] + (v[k] - c[k]) * std::max(0.5f, (e[k] - 0.008f) / std::max(e[k], 1e-6f));
  impl_->held = make_bvh(shrunk);
  impl_->T_tcp_obj = T_tcp_obj;
}

void JointPlanner::detach() { impl_->held.reset(); }

bool JointPlanner::valid(const Eigen::VectorXd& q) const { return impl_->valid(q); }

bool JointPlanner::segment_valid(const Eigen::VectorXd& a, const Eigen::VectorXd& b) const {
  for (const auto& q : interpolate({a, b}, 0.02))
    if (!impl_->valid(q)) return false;
  return true;
}

std::optional<JointPath> JointPlanner::plan(const Eigen::VectorXd& start,
                                            const Eigen::VectorXd& goal, double time_limit) const {
  namespace ob = ompl::base;
  namespace og = ompl::geometric;
  const int dof = impl_->chain.dof();
  if (!impl_->valid(start) || !impl_->valid(goal)) return std::nullopt;
  auto space = std::make_shared<ob::RealVectorStateSpace>(dof);
  ob::RealVectorBounds bounds(dof);
  for (int j = 0; j < dof; ++j) {
    bounds.setLow(j, impl_->chain.lower()[j]);
    bounds.setHigh(j, impl_->chain.upper()[j]);
  }
  space->setBounds(bounds);
  og::SimpleSetup ss(space);
  const Impl* im = impl_.get();
  ss.setStateValidityChecker([im, dof](const ob::State* s) {
    const auto* v = s->as<ob::RealVectorStateSpace::StateType>();
    Eigen::VectorXd q(dof);
    for (int j = 0; j < dof; ++j) q[j] = v->values[j];
    return im->valid(q);
  });
  // Resolution as a fraction of the space's extent: ~0.01 rad steps over the Panda's limits.
  ss.getSpaceInformation()->setStateValidityCheckingResolution(0.002);
  ss.getSpaceInformation()->setMotionValidator(std::make_shared<ParallelMotionValidator>(
      ss.getSpaceInformation(), [im](const Eigen::VectorXd& q) { return im->valid(q); }, dof));
  ss.setPlanner(std::make_shared<og::RRTConnect>(ss.getSpaceInformation()));
  ob::ScopedState<> s(space), g(space);
  for (int j = 0; j < dof; ++j) {
    s[j] = start[j];
    g[j] = goal[j];
  }
  ss.setStartAndGoalStates(s, g);
  ss.setup();
  // A valid straight segment in joint space is the answer as it is (RRT-Connect's path would be
  // simplified to it): no tree is grown.
  if (ss.getSpaceInformation()->checkMotion(s.get(), g.get())) return JointPath{start, goal};
  const ob::PlannerStatus status = ss.solve(time_limit);
  if (status != ob::PlannerStatus::EXACT_SOLUTION) return std::nullopt;
  ss.simplifySolution(0.2);
  JointPath path;
  for (const ob::State* st : ss.getSolutionPath().getStates()) {
    const auto* v = st->as<ob::RealVectorStateSpace::StateType>();
    Eigen::VectorXd q(dof);
    for (int j = 0; j < dof; ++j) q[j] = v->values[j];
    path.push_back(q);
  }
  return path;
}

}  // namespace pilekit_pick
