#include "examples/pick/planner.hpp"

#include <fcl/fcl.h>
#include <ompl/base/spaces/RealVectorStateSpace.h>
#include <ompl/geometric/SimpleSetup.h>
#include <ompl/geometric/planners/rrt/RRTConnect.h>
#include <ompl/util/Console.h>

#include <algorithm>
#include <cmath>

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
    const Eigen::Isometry3d T = chain.fk(q) * T_tcp_obj;
    fcl::CollisionObjectd obj(held, T.rotation(), T.translation());
    for (const auto& o : obstacles) {
      fcl::CollisionRequestd req;
      fcl::CollisionResultd res;
      if (fcl::collide(&obj, o.get(), req, res) > 0) return true;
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

JointPlanner::JointPlanner(const pilekit::KinematicChain& chain,
                           const pilekit::RobotCollisionModel& robot)
    : impl_(new Impl(chain, robot)) {
  ompl::msg::setLogLevel(ompl::msg::LOG_WARN);
}
JointPlanner::~JointPlanner() = default;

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
  ss.setPlanner(std::make_shared<og::RRTConnect>(ss.getSpaceInformation()));
  ob::ScopedState<> s(space), g(space);
  for (int j = 0; j < dof; ++j) {
    s[j] = start[j];
    g[j] = goal[j];
  }
  ss.setStartAndGoalStates(s, g);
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
