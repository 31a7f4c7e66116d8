#include "examples/sim/world.hpp"

#include <btBulletDynamicsCommon.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <stdexcept>

namespace pilekit_sim {

namespace {

constexpr double kStep = 1.0 / 240.0;

btTransform to_bt(const Eigen::Isometry3d& T) {
  const Eigen::Quaterniond q(T.rotation());
  return btTransform(btQuaternion(q.x(), q.y(), q.z(), q.w()),
                     btVector3(T.translation().x(), T.translation().y(), T.translation().z()));
}

Eigen::Isometry3d from_bt(const btTransform& t) {
  const btQuaternion q = t.getRotation();
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = Eigen::Quaterniond(q.w(), q.x(), q.y(), q.z()).toRotationMatrix();
  T.translation() = Eigen::Vector3d(t.getOrigin().x(), t.getOrigin().y(), t.getOrigin().z());
  return T;
}

}  // namespace

struct World::Impl {
  btDefaultCollisionConfiguration config;
  btCollisionDispatcher dispatcher{&config};
  btDbvtBroadphase broadphase;
  btSequentialImpulseConstraintSolver solver;
  btDiscreteDynamicsWorld world{&dispatcher, &broadphase, &solver, &config};
  std::vector<std::unique_ptr<btCollisionShape>> shapes;
  std::vector<std::unique_ptr<btMotionState>> states;
  std::vector<std::unique_ptr<btRigidBody>> bodies;  // all bodies, for cleanup
  std::vector<btRigidBody*> objects;
  std::vector<ObjectModel> models;
  std::vector<btRigidBody*> kinematic;
  std::unique_ptr<btTypedConstraint> suction;
  int held = -1;

  Impl() { world.setGravity(btVector3(0, 0, -9.81)); }
  ~Impl() {
    if (suction) world.removeConstraint(suction.get());
    for (auto& b : bodies) world.removeRigidBody(b.get());
  }

  btCollisionShape* own(btCollisionShape* s) {
    shapes.emplace_back(s);
    return s;
  }

  btCollisionShape* convex_compound(const std::vector<TriMesh>& parts) {
    auto* compound = static_cast<btCompoundShape*>(own(new btCompoundShape()));
    for (const auto& part : parts) {
      auto* hull = static_cast<btConvexHullShape*>(own(new btConvexHullShape()));
      for (const auto& v : part.vertices) hull->addPoint(btVector3(v.x(), v.y(), v.z()), false);
      hull->recalcLocalAabb();
      hull->optimizeConvexHull();
      hull->setMargin(0.001f);
      compound->addChildShape(btTransform::getIdentity(), hull);
    }
    return compound;
  }

  btRigidBody* add_body(btCollisionShape* shape, double mass, const Eigen::Isometry3d& pose) {
    btVector3 inertia(0, 0, 0);
    if (mass > 0) shape->calculateLocalInertia(mass, inertia);
    states.emplace_back(new btDefaultMotionState(to_bt(pose)));
    btRigidBody::btRigidBodyConstructionInfo info(mass, states.back().get(), shape, inertia);
    info.m_friction = 0.6;
    info.m_rollingFriction = 0.001;
    info.m_spinningFriction = 0.001;
    bodies.emplace_back(new btRigidBody(info));
    btRigidBody* body = bodies.back().get();
    world.addRigidBody(body);
    return body;
  }
};

World::World() : impl_(new Impl) {}
World::~World() = default;
void World::clear() { impl_ = std::make_unique<Impl>(); }

void World::add_table(const Eigen::Vector2d& center, double half_size) {
  btCollisionShape* shape = impl_->own(new btBoxShape(btVector3(half_size, half_size, 0.25)));
  // Thick, so that small fast objects cannot tunnel through it.
  Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
  pose.translation() = Eigen::Vector3d(center.x(), center.y(), -0.25);
  impl_->add_body(shape, 0.0, pose);
}

int World::add_object(const ObjectModel& model, const Eigen::Isometry3d& pose) {
  btCollisionShape* shape = nullptr;
  switch (model.shape) {
    case ObjectModel::Shape::kBox:
      shape = impl_->own(new btBoxShape(
          btVector3(model.half_extents.x(), model.half_extents.y(), model.half_extents.z())));
      break;
    case ObjectModel::Shape::kCylinder:
      shape =
          impl_->own(new btCylinderShapeZ(btVector3(model.radius, model.radius, model.height / 2)));
      break;
    case ObjectModel::Shape::kConvexParts:
      shape = impl_->convex_compound(model.convex_parts);
      break;
  }
  btRigidBody* body = impl_->add_body(shape, model.mass, pose);
  // Continuous collision detection for fast small objects; a little damping so compound hulls
  // stop jittering; Bullet puts bodies to sleep below these speeds (settle() counts them).
  const Eigen::Vector3f extent = model.visual.bounds().sizes();
  body->setCcdMotionThreshold(0.25f * extent.minCoeff());
  body->setCcdSweptSphereRadius(0.2f * extent.minCoeff());
  body->setDamping(0.05, 0.2);
  body->setSleepingThresholds(0.01f, 0.05f);
  impl_->objects.push_back(body);
  impl_->models.push_back(model);
  return static_cast<int>(impl_->objects.size()) - 1;
}

int World::add_kinematic(const std::vector<TriMesh>& parts, const Eigen::Isometry3d& pose) {
  btRigidBody* body = impl_->add_body(impl_->convex_compound(parts), 0.0, pose);
  body->setCollisionFlags(body->getCollisionFlags() | btCollisionObject::CF_KINEMATIC_OBJECT);
  body->setActivationState(DISABLE_DEACTIVATION);
  impl_->kinematic.push_back(body);
  return static_cast<int>(impl_->kinematic.size()) - 1;
}

void World::set_kinematic_pose(int k, const Eigen::Isometry3d& pose) {
  btRigidBody* body = impl_->kinematic.at(k);
  body->getMotionState()->setWorldTransform(to_bt(pose));
  body->setWorldTransform(to_bt(pose));
}

void World::step(double seconds) {
  const int n = std::max(1, static_cast<int>(std::lround(seconds / kStep)));
  for (int i = 0; i < n; ++i) impl_->world.stepSimulation(kStep, 0, kStep);
}

bool World::settle(double max_seconds, double lin_tol, double ang_tol) {
  const int needed = static_cast<int>(0.25 / kStep);
  int calm = 0;
  for (double t = 0; t < max_seconds; t += kStep) {
    impl_->world.stepSimulation(kStep, 0, kStep);
    bool at_rest = true;
    for (btRigidBody* b : impl_->objects)
      if (b->getActivationState() != ISLAND_SLEEPING &&
          (b->getLinearVelocity().length() > lin_tol || b->getAngularVelocity().length() > ang_tol))
        at_rest = false;
    for (btRigidBody* b : impl_->objects)
      if (b->getWorldTransform().getOrigin().z() < -0.5) return false;  // fell off the table
    calm = at_rest ? calm + 1 : 0;
    if (calm >= needed) return true;
  }
  if (std::getenv("PILEKIT_SIM_DEBUG"))
    for (size_t i = 0; i < impl_->objects.size(); ++i) {
      btRigidBody* b = impl_->objects[i];
      std::fprintf(stderr, "  %s: state %d |v| %.4f |w| %.4f\n", impl_->models[i].name.c_str(),
                   b->getActivationState(), b->getLinearVelocity().length(),
                   b->getAngularVelocity().length());
    }
  return false;
}

double World::top_z() const {
  double top = 0.0;
  for (btRigidBody* b : impl_->objects) {
    btVector3 lo, hi;
    b->getAabb(lo, hi);
    top = std::max(top, static_cast<double>(hi.z()));
  }
  return top;
}

int World::num_objects() const { return static_cast<int>(impl_->objects.size()); }

Eigen::Isometry3d World::object_pose(int i) const {
  return from_bt(impl_->objects.at(i)->getWorldTransform());
}

Eigen::Vector3d World::object_linear_velocity(int i) const {
  const btVector3 v = impl_->objects.at(i)->getLinearVelocity();
  return {v.x(), v.y(), v.z()};
}

const ObjectModel& World::object_model(int i) const { return impl_->models.at(i); }

int World::first_object_hit(const Eigen::Vector3d& from, const Eigen::Vector3d& to,
                            double* distance) const {
  const btVector3 a(from.x(), from.y(), from.z()), b(to.x(), to.y(), to.z());
  btCollisionWorld::AllHitsRayResultCallback hits(a, b);
  impl_->world.rayTest(a, b, hits);
  int best = -1;
  btScalar best_fraction = 2;
  for (int h = 0; h < hits.m_collisionObjects.size(); ++h)
    for (std::size_t i = 0; i < impl_->objects.size(); ++i)
      if (hits.m_collisionObjects[h] == impl_->objects[i] &&
          hits.m_hitFractions[h] < best_fraction) {
        best_fraction = hits.m_hitFractions[h];
        best = static_cast<int>(i);
      }
  if (distance) *distance = best >= 0 ? double(best_fraction) * (to - from).norm() : -1.0;
  return best;
}

void World::attach(int i, int k) {
  detach();
  btRigidBody* obj = impl_->objects.at(i);
  btRigidBody* tool = impl_->kinematic.at(k);
  // Fixed joint in the current relative pose: frames are the tool's and the object's inverse
  // world transforms times one common world frame (the tool's).
  const btTransform frame_in_tool = btTransform::getIdentity();
  const btTransform frame_in_obj = obj->getWorldTransform().inverse() * tool->getWorldTransform();
  impl_->suction.reset(new btFixedConstraint(*tool, *obj, frame_in_tool, frame_in_obj));
  impl_->world.addConstraint(impl_->suction.get(), true);
  // The robot holding the object does not push it (e.g. fingers just behind the cup on a
  // curved surface): no contacts between the held object and any kinematic body.
  for (btRigidBody* k : impl_->kinematic) obj->setIgnoreCollisionCheck(k, true);
  impl_->held = i;
}

void World::detach() {
  if (impl_->suction) {
    impl_->world.removeConstraint(impl_->suction.get());
    impl_->suction.reset();
  }
  if (impl_->held >= 0)
    for (btRigidBody* k : impl_->kinematic)
      impl_->objects.at(impl_->held)->setIgnoreCollisionCheck(k, false);
  impl_->held = -1;
}

int World::attached_object() const { return impl_->held; }

std::vector<ObjectModel> procedural_models() {
  std::vector<ObjectModel> m;
  auto box = [&](const char* name, int cls, Eigen::Vector3f h, float mass, Eigen::Vector3f c) {
    ObjectModel o;
    o.name = name;
    o.class_id = cls;
    o.shape = ObjectModel::Shape::kBox;
    o.half_extents = h;
    o.visual = make_box(h);
    o.mass = mass;
    o.color = c;
    m.push_back(o);
  };
  auto cyl = [&](const char* name, int cls, float r, float h, float mass, Eigen::Vector3f c) {
    ObjectModel o;
    o.name = name;
    o.class_id = cls;
    o.shape = ObjectModel::Shape::kCylinder;
    o.radius = r;
    o.height = h;
    o.visual = make_cylinder(r, h);
    o.mass = mass;
    o.color = c;
    m.push_back(o);
  };
  box("cracker_box", 0, {0.036f, 0.082f, 0.107f}, 0.41f, {0.85f, 0.2f, 0.15f});
  cyl("soup_can", 1, 0.034f, 0.102f, 0.35f, {0.9f, 0.9f, 0.85f});
  box("sugar_box", 2, {0.019f, 0.045f, 0.088f}, 0.51f, {0.95f, 0.85f, 0.3f});
  cyl("bottle", 3, 0.03f, 0.19f, 0.6f, {0.95f, 0.8f, 0.1f});
  box("block", 4, {0.04f, 0.04f, 0.025f}, 0.2f, {0.2f, 0.5f, 0.9f});
  {
    // The bowl is concave: rendered as the full shell, simulated as a compound of convex pieces
    // (base disc + wall segments).
    ObjectModel o;
    o.name = "bowl";
    o.class_id = 5;
    o.shape = ObjectModel::Shape::kConvexParts;
    const float r = 0.08f, h = 0.055f, t = 0.006f;
    o.visual = make_bowl(r, h, t);
    o.convex_parts.push_back(make_cylinder(r * 0.6f, t, 16));
    for (auto& v : o.convex_parts.back().vertices) v.z() += -h / 2 + t / 2;
    const int segments = 12;
    for (int s = 0; s < segments; ++s) {
      const float a0 = 2.0f * static_cast<float>(M_PI) * s / segments;
      const float a1 = 2.0f * static_cast<float>(M_PI) * (s + 1) / segments;
      TriMesh wedge;
      for (float a : {a0, a1})
        for (float z : {-h / 2, h / 2}) {
          const float rr = (z < 0) ? r * 0.6f : r;
          wedge.vertices.emplace_back(rr * std::cos(a), rr * std::sin(a), z);
          wedge.vertices.emplace_back((rr - t) * std::cos(a), (rr - t) * std::sin(a), z);
        }
      o.convex_parts.push_back(wedge);
    }
    o.mass = 0.15f;
    o.color = {0.3f, 0.8f, 0.4f};
    m.push_back(o);
  }
  box("flat_box", 6, {0.06f, 0.045f, 0.015f}, 0.25f, {0.6f, 0.3f, 0.8f});
  return m;
}

std::vector<ObjectModel> ycb_models(const std::string& dir) {
  namespace fs = std::filesystem;
  if (!fs::is_directory(dir)) throw std::runtime_error("YCB folder '" + dir + "' does not exist");
  std::vector<fs::path> folders;
  for (const auto& e : fs::directory_iterator(dir))
    if (e.is_directory() && fs::exists(e.path() / "textured.obj") &&
        fs::exists(e.path() / "textured_vhacd.obj"))
      folders.push_back(e.path());
  std::sort(folders.begin(), folders.end());
  std::vector<ObjectModel> models;
  const Eigen::Vector3f palette[7] = {
      {0.85f, 0.2f, 0.15f}, {0.9f, 0.9f, 0.85f}, {0.95f, 0.8f, 0.1f}, {0.2f, 0.5f, 0.9f},
      {0.3f, 0.8f, 0.4f},   {0.6f, 0.3f, 0.8f},  {0.9f, 0.5f, 0.2f}};
  for (const auto& f : folders) {
    ObjectModel o;
    o.name = f.filename().string();
    o.class_id = static_cast<int>(models.size()) % 7;
    o.shape = ObjectModel::Shape::kConvexParts;
    o.visual = load_mesh((f / "textured.obj").string());
    o.convex_parts = load_mesh_parts((f / "textured_vhacd.obj").string());
    // Mass from the mesh volume at 500 kg/m^3 (thin shells such as the bowl get a floor of 0.1).
    o.mass = std::max(0.1f, static_cast<float>(std::abs(o.visual.signed_volume()) * 500.0));
    o.color = palette[models.size() % 7];
    models.push_back(std::move(o));
  }
  if (models.empty())
    throw std::runtime_error("no YCB object (textured.obj + textured_vhacd.obj) in '" + dir + "'");
  return models;
}

int build_pile(World& world, const std::vector<ObjectModel>& models, const PileOptions& opt,
               std::mt19937& rng, int max_attempts) {
  if (models.empty()) throw std::runtime_error("build_pile: no object models");
  for (int attempt = 1; attempt <= max_attempts; ++attempt) {
    World trial;
    trial.add_table(opt.center, opt.table_half_size);
    std::uniform_int_distribution<size_t> pick(0, models.size() - 1);
    std::uniform_real_distribution<double> u(-1.0, 1.0);
    std::normal_distribution<double> n01(0.0, 1.0);
    std::vector<std::pair<int, Eigen::Isometry3d>> spawned;
    for (int i = 0; i < opt.num_objects; ++i) {
      Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();
      Eigen::Quaterniond q(n01(rng), n01(rng), n01(rng), n01(rng));
      pose.linear() = q.normalized().toRotationMatrix();
      const size_t m = pick(rng);
      // Above everything already there, so that no spawn overlaps the pile (an overlap is
      // resolved by an explosive push).
      const double clearance = 0.5 * models[m].diagonal() + 0.02;
      pose.translation() =
          Eigen::Vector3d(opt.center.x() + opt.spawn_radius * u(rng),
                          opt.center.y() + opt.spawn_radius * u(rng), trial.top_z() + clearance);
      trial.add_object(models[m], pose);
      trial.step(0.5);  // let it fall before the next one comes
    }
    bool ok = trial.settle(opt.max_settle_seconds);
    if (!ok && std::getenv("PILEKIT_SIM_DEBUG"))
      std::fprintf(stderr, "pile attempt %d: not settled\n", attempt);
    for (int i = 0; ok && i < trial.num_objects(); ++i) {
      const Eigen::Vector3d p =
          trial.object_pose(i) * trial.object_model(i).visual.bounds().center().cast<double>();
      if (std::abs(p.x() - opt.center.x()) > opt.table_half_size ||
          std::abs(p.y() - opt.center.y()) > opt.table_half_size || p.z() < 0.0) {
        if (std::getenv("PILEKIT_SIM_DEBUG"))
          std::fprintf(stderr, "pile attempt %d: object %d off the table at (%.3f %.3f %.3f)\n",
                       attempt, i, p.x(), p.y(), p.z());
        ok = false;
      }
    }
    if (!ok) continue;
    // Rebuild in the caller's world at the settled poses, and settle there once more (contacts
    // restart from zero velocity, so the pile barely moves).
    world.add_table(opt.center, opt.table_half_size);
    for (int i = 0; i < trial.num_objects(); ++i)
      world.add_object(trial.object_model(i), trial.object_pose(i));
    if (world.settle(1.0)) return attempt;
    if (std::getenv("PILEKIT_SIM_DEBUG"))
      std::fprintf(stderr, "pile attempt %d: not at rest after the rebuild\n", attempt);
    world.clear();
  }
  return 0;
}

}  // namespace pilekit_sim
