// Evaluation of collision-based pose refinement (ICC) on physically feasible YCB piles.
//
// For each scene: 5-7 random YCB objects (../shared/data/ycb) are dropped onto a ground plane
// and settled with Bullet (convex parts of textured_vhacd.obj); the settled poses are the ground
// truth. Observations are the objects' surface model points at the true pose with 1 mm noise,
// kept where visible from an orthographic camera above the pile (a simplification of a depth
// camera and of fusion, see docs/pose_refinement.md). Fused grids per
// object (32^3, pitch = model bbox diagonal / 32, centred on the observed centroid): self = the
// object's observed points, other = the other objects' observed points, plus the ground (z < 0)
// as impenetrable. Initial estimates = truth perturbed by 1.5 cm (per axis, normal) and 10 deg
// about a random axis, which drives neighbours into each other. Methods: ICC (refine_poses with
// the MoreFusion defaults), ICP (point-to-plane, per object), ICC then ICP.
// Reported over all scenes: mean ADD-S (m) and total intersection = sum over objects of L+ with
// only the other objects' estimates and the ground as no-entry.
//
// Usage: pilekit_icc_eval [--scenes N] [--data DIR] [--seed S]
// Defaults: 50 scenes, PILEKIT_DATA/ycb, seed 1. Exit status: 0 when ICC reduced the total
// intersection (and when the YCB meshes are not there: nothing to evaluate, said on stdout), 1
// when it did not or on an error (a missing or malformed mesh), 2 for a bad command line.

#include <btBulletDynamicsCommon.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <memory>
#include <random>
#include <sstream>
#include <stdexcept>
#include <string>
#include <unordered_map>
#include <vector>

#include "examples/cli.hpp"
#include "pilekit/pose_refinement.hpp"

using namespace pilekit;

namespace {

const char* kObjects[] = {"003_cracker_box",    "005_tomato_soup_can",
                          "006_mustard_bottle", "021_bleach_cleanser",
                          "024_bowl",           "025_mug",
                          "035_power_drill"};
constexpr int kNumObjects = 7;

struct Model {
  std::string name;
  ModelPoints solid;                          // at pitch
  std::vector<float> surface;                 // solid points with sdf < pitch, subsampled to <= 600
  std::vector<float> metric;  // ADD-S points: a shell at pitch / 4 (sdf < pitch / 4), ~4000
  double pitch = 0;                           // bbox diagonal / 32
  Eigen::Vector3d centre_offset;              // mean of the solid points (model frame)
  std::vector<std::vector<btVector3>> hulls;  // convex parts for Bullet
};

std::vector<std::vector<btVector3>> load_vhacd(const std::string& path) {
  std::ifstream f(path);
  if (!f) throw std::runtime_error("cannot open " + path);
  std::vector<btVector3> v;
  std::vector<std::vector<int>> groups;
  std::string line;
  // (a short "v" line left coordinates uninitialised, and a bad index said only "stoi" or
  // "vector::_M_range_check"; found by a review)
  for (int line_no = 1; std::getline(f, line); ++line_no) {
    const std::string where = path + ":" + std::to_string(line_no);
    std::istringstream s(line);
    std::string tag;
    s >> tag;
    if (tag == "o") groups.emplace_back();
    if (tag == "v") {
      double x, y, z;
      if (!(s >> x >> y >> z)) throw std::runtime_error(where + ": a vertex needs x y z");
      v.emplace_back(x, y, z);
    }
    if (tag == "f") {
      if (groups.empty()) groups.emplace_back();
      std::string idx;
      while (s >> idx) {
        std::size_t used = 0;
        long i = 0;
        try {
          i = std::stol(idx, &used);
        } catch (const std::exception&) {
          used = 0;
        }
        if (used == 0 || i < 1 || i > static_cast<long>(v.size()))
          throw std::runtime_error(where + ": face index '" + idx + "' is not one of the " +
                                   std::to_string(v.size()) + " vertices so far (1-based)");
        groups.back().push_back(static_cast<int>(i - 1));
      }
    }
  }
  std::vector<std::vector<btVector3>> hulls;
  for (const auto& g : groups) {
    std::vector<btVector3> h;
    for (int i : g) h.push_back(v[i]);
    if (h.size() >= 4) hulls.push_back(h);
  }
  if (hulls.empty()) throw std::runtime_error(path + " holds no convex part");
  return hulls;
}

Model load_model(const std::string& dir, const std::string& name) {
  Model m;
  m.name = name;
  const std::string mesh = dir + "/" + name + "/textured.obj";
  // pitch from the bounding box of a coarse pass (bbox diagonal / 32, as MoreFusion)
  ModelPoints coarse = model_points_from_mesh(mesh, 0.01);
  Eigen::Vector3d lo = Eigen::Vector3d::Constant(1e9), hi = -lo;
  for (std::int64_t i = 0; i < coarse.size(); ++i)
    for (int a = 0; a < 3; ++a)
      lo[a] = std::min(lo[a], double(coarse.points[3 * i + a]) - 0.005),
      hi[a] = std::max(hi[a], double(coarse.points[3 * i + a]) + 0.005);
  m.pitch = (hi - lo).norm() / 32.0;
  m.solid = model_points_from_mesh(mesh, m.pitch);
  m.centre_offset.setZero();
  for (std::int64_t i = 0; i < m.solid.size(); ++i)
    for (int a = 0; a < 3; ++a) m.centre_offset[a] += m.solid.points[3 * i + a];
  m.centre_offset /= double(m.solid.size());
  std::vector<float> surf;
  for (std::int64_t i = 0; i < m.solid.size(); ++i)
    if (m.solid.sdf[i] < m.pitch)
      surf.insert(surf.end(), m.solid.points.begin() + 3 * i, m.solid.points.begin() + 3 * i + 3);
  const std::size_t n = surf.size() / 3, step = std::max<std::size_t>(1, n / 600);
  for (std::size_t i = 0; i < n; i += step)
    m.surface.insert(m.surface.end(), surf.begin() + 3 * i, surf.begin() + 3 * i + 3);
  // ADD-S needs points dense on the surface (MoreFusion and PoseCNN use the model's surface
  // points): it measures each point's distance to the other pose's surface, and with the ~600
  // above, about 1.4 cm apart on the cracker box, a point's nearest is mostly its own, so errors
  // read nearer ADD (ICC's mean 3.95 mm on them, 3.06 mm on this shell; bench/
  // RESULTS_collision_loss.md). Every (n / 4000)-th shell point: 4,000 to 6,000 per model.
  const double fine = m.pitch / 4;
  const ModelPoints dense = model_points_from_mesh(mesh, fine);
  std::vector<float> shell;
  for (std::int64_t i = 0; i < dense.size(); ++i)
    if (dense.sdf[i] < fine)
      shell.insert(shell.end(), dense.points.begin() + 3 * i, dense.points.begin() + 3 * i + 3);
  const std::size_t ns = shell.size() / 3, mstep = std::max<std::size_t>(1, ns / 4000);
  for (std::size_t i = 0; i < ns; i += mstep)
    m.metric.insert(m.metric.end(), shell.begin() + 3 * i, shell.begin() + 3 * i + 3);
  m.hulls = load_vhacd(dir + "/" + name + "/textured_vhacd.obj");
  return m;
}

struct Pose {
  Eigen::Quaterniond q;
  Eigen::Vector3d t;
};

Eigen::Vector4d xyzw(const Eigen::Quaterniond& q) { return {q.x(), q.y(), q.z(), q.w()}; }

// Drops the objects and returns their settled poses (model frame origin, T_W_M).
std::vector<Pose> settle(const std::vector<const Model*>& objs, std::mt19937& rng) {
  btDefaultCollisionConfiguration config;
  btCollisionDispatcher dispatcher(&config);
  btDbvtBroadphase broadphase;
  btSequentialImpulseConstraintSolver solver;
  btDiscreteDynamicsWorld world(&dispatcher, &broadphase, &solver, &config);
  world.setGravity(btVector3(0, 0, -9.81));
  btStaticPlaneShape ground(btVector3(0, 0, 1), 0);
  btRigidBody ground_body(0, nullptr, &ground);
  world.addRigidBody(&ground_body);
  std::uniform_real_distribution<double> U(-1, 1);
  std::vector<std::unique_ptr<btCompoundShape>> shapes;
  std::vector<std::unique_ptr<btConvexHullShape>> parts;
  std::vector<std::unique_ptr<btDefaultMotionState>> states;
  std::vector<std::unique_ptr<btRigidBody>> bodies;
  for (std::size_t i = 0; i < objs.size(); ++i) {
    auto shape = std::make_unique<btCompoundShape>();
    for (const auto& h : objs[i]->hulls) {
      auto part = std::make_unique<btConvexHullShape>();
      for (const btVector3& p : h) part->addPoint(p, false);
      part->recalcLocalAabb();
      part->setMargin(0.001f);
      shape->addChildShape(btTransform::getIdentity(), part.get());
      parts.push_back(std::move(part));
    }
    Eigen::Quaterniond q = Eigen::Quaterniond::UnitRandom();
    (void)q;
    q = Eigen::Quaterniond(Eigen::AngleAxisd(M_PI * U(rng), Eigen::Vector3d::UnitZ()) *
                           Eigen::AngleAxisd(0.5 * M_PI * U(rng), Eigen::Vector3d::UnitX()));
    btTransform T(btQuaternion(q.x(), q.y(), q.z(), q.w()),
                  btVector3(0.08 * U(rng), 0.08 * U(rng), 0.15 + 0.12 * i));
    auto state = std::make_unique<btDefaultMotionState>(T);
    const btScalar mass = 0.3;
    btVector3 inertia(0, 0, 0);
    shape->calculateLocalInertia(mass, inertia);
    btRigidBody::btRigidBodyConstructionInfo info(mass, state.get(), shape.get(), inertia);
    info.m_friction = 0.6;
    auto body = std::make_unique<btRigidBody>(info);
    world.addRigidBody(body.get());
    shapes.push_back(std::move(shape));
    states.push_back(std::move(state));
    bodies.push_back(std::move(body));
  }
  for (int s = 0; s < 240 * 4; ++s) world.stepSimulation(1.0 / 240, 1, 1.0 / 240);
  std::vector<Pose> out;
  for (auto& b : bodies) {
    btTransform T;
    b->getMotionState()->getWorldTransform(T);
    const btQuaternion r = T.getRotation();
    out.push_back({Eigen::Quaterniond(r.w(), r.x(), r.y(), r.z()).normalized(),
                   Eigen::Vector3d(T.getOrigin().x(), T.getOrigin().y(), T.getOrigin().z())});
    world.removeRigidBody(b.get());
  }
  world.removeRigidBody(&ground_body);
  return out;
}

std::vector<float> transform(const std::vector<float>& p, const Pose& T, double noise,
                             std::mt19937& rng) {
  std::normal_distribution<double> N(0, noise);
  std::vector<float> w(p.size());
  const Eigen::Matrix3d R = T.q.toRotationMatrix();
  for (std::size_t i = 0; i < p.size() / 3; ++i) {
    const Eigen::Vector3d y = R * Eigen::Vector3d(p[3 * i], p[3 * i + 1], p[3 * i + 2]) + T.t;
    for (int a = 0; a < 3; ++a) w[3 * i + a] = float(y[a] + (noise > 0 ? N(rng) : 0.0));
  }
  return w;
}

struct Scene {
  std::vector<const Model*> objs;
  std::vector<Pose> truth;
  std::vector<std::vector<float>> observed;  // world
  std::vector<VoxelGridSpec> grids;
  std::vector<std::vector<float>> self, other;  // fused
};

// The grid voxels (binary) occupied by points.
void occupy(const std::vector<float>& pts, const VoxelGridSpec& g, std::vector<float>& grid) {
  for (std::size_t i = 0; i < pts.size() / 3; ++i) {
    int idx[3];
    bool in = true;
    for (int a = 0; a < 3; ++a) {
      idx[a] = int(std::floor((pts[3 * i + a] - g.origin[a]) / g.pitch));
      in = in && idx[a] >= 0 && idx[a] < g.size;
    }
    if (in) grid[(std::size_t(idx[0]) * g.size + idx[1]) * g.size + idx[2]] = 1.0f;
  }
}

// Intersection = sum of L+ over objects at `poses`, no-entry = other estimates + ground only.
double intersection(const Scene& s, const std::vector<Pose>& poses) {
  const int N = int(s.objs.size());
  std::vector<std::vector<float>> ground(N), self(N);
  std::vector<CollisionObject> o(N);
  std::vector<FusedGrids> f(N);
  for (int n = 0; n < N; ++n) {
    const VoxelGridSpec& g = s.grids[n];
    const std::size_t nv = std::size_t(g.size) * g.size * g.size;
    ground[n].assign(nv, 0.0f);
    self[n].assign(nv, 0.0f);
    for (int i = 0; i < g.size; ++i)
      for (int j = 0; j < g.size; ++j)
        for (int k = 0; k < g.size; ++k)
          if (g.origin.z() + (k + 0.5) * g.pitch < 0)
            ground[n][(std::size_t(i) * g.size + j) * g.size + k] = 1.0f;
    o[n].points = points_view(s.objs[n]->solid.points.data(), s.objs[n]->solid.size());
    o[n].sdf = array_view(s.objs[n]->solid.sdf.data(), s.objs[n]->solid.size());
    o[n].quaternion_xyzw = xyzw(poses[n].q);
    o[n].translation = poses[n].t;
    o[n].grid = g;
    f[n].self = grid_view(self[n].data(), g.size, g.size, g.size);
    f[n].other = grid_view(ground[n].data(), g.size, g.size, g.size);
  }
  return collision_loss(o, f).positive.sum();
}

std::vector<double> add_s_per_object(const Scene& s, const std::vector<Pose>& poses) {
  std::vector<double> out;
  for (std::size_t n = 0; n < s.objs.size(); ++n) {
    // the true pose first: the mean runs over the true points (MoreFusion's average_distance)
    const auto& p = s.objs[n]->metric;
    out.push_back(pose_add_s(points_view(p.data(), std::int64_t(p.size() / 3)), xyzw(s.truth[n].q),
                             s.truth[n].t, xyzw(poses[n].q), poses[n].t));
  }
  return out;
}

// Adam steps taken and early stops over all ICC runs
struct IccSteps {
  long steps = 0;
  int runs = 0, stopped_early = 0;
};

std::vector<Pose> run_icc(const Scene& s, const std::vector<Pose>& init, IccSteps& steps) {
  const int N = int(s.objs.size());
  std::vector<CollisionObject> o(N);
  std::vector<FusedGrids> f(N);
  for (int n = 0; n < N; ++n) {
    const VoxelGridSpec& g = s.grids[n];
    o[n].points = points_view(s.objs[n]->solid.points.data(), s.objs[n]->solid.size());
    o[n].sdf = array_view(s.objs[n]->solid.sdf.data(), s.objs[n]->solid.size());
    o[n].quaternion_xyzw = xyzw(init[n].q);
    o[n].translation = init[n].t;
    o[n].grid = g;
    f[n].self = grid_view(s.self[n].data(), g.size, g.size, g.size);
    f[n].other = grid_view(s.other[n].data(), g.size, g.size, g.size);
    f[n].pitch = g.pitch;
  }
  const RefineResult r = refine_poses(o, f);
  steps.steps += r.iterations;
  ++steps.runs;
  steps.stopped_early += r.stopped_early;
  std::vector<Pose> out(N);
  for (int n = 0; n < N; ++n) {
    const Eigen::Vector4d& q = r.quaternions_xyzw[n];
    out[n] = {Eigen::Quaterniond(q[3], q[0], q[1], q[2]), r.translations[n]};
  }
  return out;
}

// ICP from the observed points to the model's surface points: every observed point has its
// counterpart on the model, while the model's hidden side has none in the observation (matching
// model -> observation pairs hidden-side points with visible ones within the correspondence
// distance and biases the result). So icp() runs with the roles swapped, on the inverse pose.
std::vector<Pose> run_icp(const Scene& s, const std::vector<Pose>& init) {
  std::vector<Pose> out(init.size());
  for (std::size_t n = 0; n < init.size(); ++n) {
    const auto& m = s.objs[n]->surface;
    const auto& y = s.observed[n];
    IcpOptions o;
    o.max_correspondence_distance = 0.05;
    const Eigen::Quaterniond q_inv = init[n].q.conjugate();
    const Eigen::Vector3d t_inv = -(q_inv * init[n].t);
    const IcpResult r =
        icp(points_view(y.data(), std::int64_t(y.size() / 3)),
            points_view(m.data(), std::int64_t(m.size() / 3)), xyzw(q_inv), t_inv, o);
    const Eigen::Quaterniond q(r.quaternion_xyzw[3], r.quaternion_xyzw[0], r.quaternion_xyzw[1],
                               r.quaternion_xyzw[2]);
    out[n] = {q.conjugate(), -(q.conjugate() * r.translation)};
  }
  return out;
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  const std::size_t h = v.size() / 2;
  return v.size() % 2 ? v[h] : 0.5 * (v[h - 1] + v[h]);
}

}  // namespace

// The evaluation (main reports its exceptions).
static int run(int argc, char** argv) {
  int scenes = 50;
  unsigned seed = 1;
  std::string data = PILEKIT_DEFAULT_DATA "/ycb";
  if (const char* env = std::getenv("PILEKIT_DATA")) data = std::string(env) + "/ycb";
  bool data_given = false;
  pilekit_examples::Cli cli(argc, argv,
                            "usage: pilekit_icc_eval [--scenes N] [--data DIR] [--seed S]\n"
                            "  defaults: 50 scenes, PILEKIT_DATA/ycb, seed 1\n");
  try {
    while (cli.next()) {
      if (cli.is("--scenes"))
        scenes = static_cast<int>(cli.integer(1, 100000));
      else if (cli.is("--data")) {
        data = cli.value();
        data_given = true;
      } else if (cli.is("--seed"))
        seed = static_cast<unsigned>(cli.integer(0, 4294967295LL));
      else
        cli.unknown();
    }
  } catch (const pilekit_examples::CliError& e) {
    return cli.fail(e);
  }
  if (cli.help()) return 0;
  // A folder named with --data must hold the meshes (exit 1); the default one may be absent
  // (exit 77, which the ctest entry reports as skipped). Both exited 0 before, so the test passed
  // without data (found by a review).
  if (!std::ifstream(data + "/003_cracker_box/textured.obj").good()) {
    std::fprintf(stderr, "YCB meshes not found in %s: nothing to evaluate\n", data.c_str());
    return data_given ? 1 : 77;
  }
  std::vector<Model> models;
  for (const char* name : kObjects) models.push_back(load_model(data, name));
  for (const Model& m : models)
    std::printf(
        "model %-22s pitch %.4f m, %lld solid points, %zu surface points, %zu ADD-S points, "
        "%zu hulls\n",
        m.name.c_str(), m.pitch, (long long)m.solid.size(), m.surface.size() / 3,
        m.metric.size() / 3, m.hulls.size());
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> U(-1, 1);
  std::normal_distribution<double> N01(0, 1);
  const char* names[] = {"initial", "ICC", "ICP", "ICC+ICP"};
  std::vector<double> add_s[4];
  double inter[4] = {0, 0, 0, 0};
  int objects_total = 0, icc_reduced = 0;
  IccSteps icc_steps;
  for (int sc = 0; sc < scenes; ++sc) {
    Scene s;
    const int n_obj = 5 + int(rng() % 3);
    std::vector<int> pick(kNumObjects);
    for (int i = 0; i < kNumObjects; ++i) pick[i] = i;
    std::shuffle(pick.begin(), pick.end(), rng);
    for (int i = 0; i < n_obj; ++i) s.objs.push_back(&models[pick[i]]);
    s.truth = settle(s.objs, rng);
    // Observation: surface points at the true pose with 1 mm noise, kept where visible from an
    // orthographic camera above the pile (within 4 mm of the highest point of their 3 mm cell).
    {
      std::vector<std::vector<float>> all;
      for (int n = 0; n < n_obj; ++n)
        all.push_back(transform(s.objs[n]->surface, s.truth[n], 0.001, rng));
      const double cell = 0.003;
      auto key = [&](float x, float y) {
        return (long long)std::floor(x / cell + 1e4) * 100000 +
               (long long)std::floor(y / cell + 1e4);
      };
      std::unordered_map<long long, float> top;
      for (const auto& w : all)
        for (std::size_t i = 0; i < w.size() / 3; ++i) {
          auto it = top.emplace(key(w[3 * i], w[3 * i + 1]), w[3 * i + 2]).first;
          it->second = std::max(it->second, w[3 * i + 2]);
        }
      for (const auto& w : all) {
        std::vector<float> vis;
        for (std::size_t i = 0; i < w.size() / 3; ++i)
          if (w[3 * i + 2] >= top[key(w[3 * i], w[3 * i + 1])] - 0.004f)
            vis.insert(vis.end(), w.begin() + 3 * i, w.begin() + 3 * i + 3);
        if (vis.size() < 3 * 10) vis = w;  // fully hidden: keep all (rare)
        s.observed.push_back(vis);
      }
    }
    for (int n = 0; n < n_obj; ++n) {
      Eigen::Vector3d c = Eigen::Vector3d::Zero();
      const auto& y = s.observed[n];
      for (std::size_t i = 0; i < y.size() / 3; ++i)
        c += Eigen::Vector3d(y[3 * i], y[3 * i + 1], y[3 * i + 2]);
      c /= double(y.size() / 3);
      s.grids.push_back(VoxelGridSpec::centered(c, s.objs[n]->pitch, 32));
    }
    for (int n = 0; n < n_obj; ++n) {
      const VoxelGridSpec& g = s.grids[n];
      const std::size_t nv = std::size_t(g.size) * g.size * g.size;
      s.self.emplace_back(nv, 0.0f);
      s.other.emplace_back(nv, 0.0f);
      occupy(s.observed[n], g, s.self[n]);
      for (int m = 0; m < n_obj; ++m)
        if (m != n) occupy(s.observed[m], g, s.other[n]);
      for (int i = 0; i < g.size; ++i)
        for (int j = 0; j < g.size; ++j)
          for (int k = 0; k < g.size; ++k)
            if (g.origin.z() + (k + 0.5) * g.pitch < 0)
              s.other[n][(std::size_t(i) * g.size + j) * g.size + k] = 1.0f;
    }
    std::vector<Pose> init(n_obj);
    for (int n = 0; n < n_obj; ++n) {
      const Eigen::Vector3d axis = Eigen::Vector3d(N01(rng), N01(rng), N01(rng)).normalized();
      init[n].q = Eigen::Quaterniond(Eigen::AngleAxisd(10.0 * M_PI / 180, axis)) * s.truth[n].q;
      init[n].t = s.truth[n].t + 0.015 * Eigen::Vector3d(N01(rng), N01(rng), N01(rng));
    }
    const std::vector<Pose> icc = run_icc(s, init, icc_steps);
    const std::vector<Pose> icp_only = run_icp(s, init);
    const std::vector<Pose> both = run_icp(s, icc);
    const std::vector<Pose>* res[4] = {&init, &icc, &icp_only, &both};
    double it[4];
    for (int k = 0; k < 4; ++k) {
      const std::vector<double> e = add_s_per_object(s, *res[k]);
      add_s[k].insert(add_s[k].end(), e.begin(), e.end());
      it[k] = intersection(s, *res[k]);
      inter[k] += it[k];
    }
    icc_reduced += it[1] < it[0];
    objects_total += n_obj;
  }
  std::printf("\n%d scenes, %d objects (perturbation 1.5 cm / 10 deg)\n", scenes, objects_total);
  std::printf("%-10s %12s %12s %10s %10s %20s\n", "method", "ADD-S mean", "ADD-S median",
              "AUC 0.1m", "acc <2cm", "total intersection");
  for (int k = 0; k < 4; ++k) {
    double m = 0;
    for (double e : add_s[k]) m += e / add_s[k].size();
    std::printf("%-10s %12.5f %12.5f %10.4f %10.4f %20.4f\n", names[k], m, median(add_s[k]),
                pose_auc(add_s[k], 0.1), pose_accuracy(add_s[k], 0.02), inter[k]);
  }
  std::printf("ICC reduced the intersection in %d of %d scenes\n", icc_reduced, scenes);
  std::printf("ICC: %.1f Adam steps per scene on average, early stop in %d of %d scenes\n",
              icc_steps.runs ? double(icc_steps.steps) / icc_steps.runs : 0.0,
              icc_steps.stopped_early, icc_steps.runs);
  return inter[1] < inter[0] ? 0 : 1;
}

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const std::exception& e) {  // pilekit::Error, a malformed mesh, Bullet set-up
    std::fprintf(stderr, "pilekit_icc_eval: %s\n", e.what());
    return 1;
  }
}
