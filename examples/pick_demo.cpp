// Reference robot pipeline: an end-to-end simulated pick from a pile.
//
//   pilekit_pick_demo [--piles N] [--objects N] [--seed S] [--ycb DIR] [--target CLASS]
//                     [--data DIR] [--out DIR] [--noise K] [--pixel-stride N]
//                     [--qnet-weights FILE.safetensors] [--qnet-random SEED]
// Exit codes: 0 done, 1 error, 2 bad arguments, 77 data folder (Panda URDF) not found.
// --noise K: depth noise sigma = K d^2 (K metres of noise at 1 m; default 0.001).
// A pile that does not settle or whose viewpoints are out of reach is skipped (in summary.json).
//
// Per pile: Bullet settles a pile on a table; a Franka Panda with a suction tool moves a wrist
// RGB-D camera (rendered with Embree) to viewpoints reached with pilekit IK; pilekit builds
// heightmaps from the views; a target is chosen (named class or the most occluded object); the
// suction grasp is the visible target surface point nearest the centroid of that surface, with
// the normal-aligned orientation (thesis eq. 4.1-4.2); then every extraction method (naive joint
// interpolation, heuristic straight-up, OMPL RRT-Connect with FCL checks) runs on the same pile
// in Bullet, the arm's collision meshes as kinematic bodies and the suction cup sealed only on
// the target's surface, and is scored by the SafePicking safety metrics. Writes PNGs, PLY and
// summary.json to --out and a table to stdout.
#include <tbb/parallel_for.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <map>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <optional>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

#include "examples/cli.hpp"
#include "examples/pick/planner.hpp"
#include "examples/sim/frame_io.hpp"
#include "examples/sim/renderer.hpp"
#include "examples/sim/world.hpp"
#include "pilekit/pilekit.hpp"
#include "reference/network_reference.hpp"

namespace fs = std::filesystem;
using pilekit_pick::JointPath;
using pilekit_pick::JointPlanner;
using pilekit_sim::ObjectModel;
using pilekit_sim::RgbdFrame;
using pilekit_sim::TriMesh;

namespace {

// ---- small utilities ----------------------------------------------------------------------

struct Options {
  int piles = 3;
  int objects = 8;
  unsigned seed = 7;
  std::string ycb;
  std::string target_class;
  std::string qnet_weights;  ///< FusionNet safetensors: adds the Q-network method
  int qnet_random = -1;      ///< >= 0: random FusionNet weights with this seed (plumbing only)
  std::string data;
  std::string out = "out/demo";
  double noise = 0.001;
  int pixel_stride = 2;  ///< fusion uses every N-th row and column (MoreFusion: 2)
  int width = 640, height = 480;
};

class StageClock {
 public:
  void start(const std::string& name) {
    name_ = name;
    t0_ = std::chrono::steady_clock::now();
  }
  double stop() {
    const double ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0_).count();
    ms_[name_] += ms;
    return ms;
  }
  const std::map<std::string, double>& totals() const { return ms_; }

 private:
  std::string name_;
  std::chrono::steady_clock::time_point t0_;
  std::map<std::string, double> ms_;
};

void progress(int pile, int piles, const std::string& what) {
  std::printf("[pile %d/%d] %s\n", pile + 1, piles, what.c_str());
  std::fflush(stdout);
}

void write_png(const std::string& path, const cv::Mat& m) {
  if (!cv::imwrite(path, m)) throw std::runtime_error("cannot write '" + path + "'");
}

void save_views(const std::vector<RgbdFrame>& views, const std::string& prefix) {
  for (size_t i = 0; i < views.size(); ++i)
    pilekit_sim::write_rgbd_pngs(views[i], prefix + "_view" + std::to_string(i));
}

void save_heightmap(const std::string& path, const std::vector<float>& h, int rows, int cols,
                    float lo, float hi) {
  cv::Mat u8(rows, cols, CV_8UC1), color;
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c)
      u8.at<uint8_t>(rows - 1 - r, c) = static_cast<uint8_t>(
          std::clamp((h[static_cast<size_t>(r) * cols + c] - lo) / (hi - lo), 0.0f, 1.0f) * 255);
  cv::applyColorMap(u8, color, cv::COLORMAP_VIRIDIS);
  cv::resize(color, color, cv::Size(cols * 4, rows * 4), 0, 0, cv::INTER_NEAREST);
  write_png(path, color);
}

// ---- the scene ----------------------------------------------------------------------------

/// A settled pile: models and poses; every method starts from it.
struct Pile {
  std::vector<ObjectModel> models;
  std::vector<Eigen::Isometry3d> poses;
  Eigen::Vector2d center;
  double table_half = 0.4;
};

// Camera on the wrist: at the TCP, optical axis = tool z (looking out of the suction cup),
// 5 cm behind the cup so the cup is not in view.
Eigen::Isometry3d T_tcp_cam() {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.translation() = Eigen::Vector3d(0.0, 0.0, -0.05);
  return T;
}

const pilekit::CameraIntrinsics kCamera{525.0, 525.0, 319.5, 239.5};

struct Robot {
  pilekit::KinematicChain chain;
  pilekit::RobotCollisionModel collision;
  Eigen::VectorXd home;
};

/// The data folder (Panda URDF) is missing: exit code 77, which the smoke tests treat as "skipped"
/// (ctest SKIP_RETURN_CODE) so a checkout without ../shared/data still passes its tests.
struct MissingData : std::runtime_error {
  using std::runtime_error::runtime_error;
};
constexpr int kExitMissingData = 77;

Robot make_robot(const std::string& data) {
  const std::string urdf = data + "/panda/panda.urdf";
  if (!fs::exists(urdf))
    throw MissingData("Panda URDF not found at '" + urdf +
                      "' (set --data or PILEKIT_DATA to the shared data folder)");
  pilekit::KinematicChain chain =
      pilekit::KinematicChain::panda(pilekit::KinematicChain::panda_suction_tool());
  auto collision = pilekit::RobotCollisionModel::from_urdf_file(urdf, chain);
  return Robot{chain, std::move(collision), pilekit::KinematicChain::panda_home()};
}

/// The meshes collision checks use for an object: its convex parts when they are triangle meshes
/// (the YCB models' V-HACD parts, a few thousand triangles instead of the visual mesh's ~10^5,
/// whose FCL trees took seconds to build per pile), else its visual mesh (the procedural shapes;
/// their parts are hull point sets).
std::vector<const TriMesh*> collision_meshes(const ObjectModel& m) {
  std::vector<const TriMesh*> out;
  bool parts = m.shape == ObjectModel::Shape::kConvexParts && !m.convex_parts.empty();
  for (const auto& p : m.convex_parts) parts = parts && !p.triangles.empty();
  if (parts)
    for (const auto& p : m.convex_parts) out.push_back(&p);
  else
    out.push_back(&m.visual);
  return out;
}

// Robot scene obstacles: the table top and every object except `skip` (the target while it is
// being approached or carried).
void set_robot_scene(pilekit::RobotCollisionModel& robot, const Pile& pile,
                     const std::vector<Eigen::Isometry3d>& poses, int skip) {
  robot.clear_scene();
  Eigen::Isometry3d table = Eigen::Isometry3d::Identity();
  table.translation() = Eigen::Vector3d(pile.center.x(), pile.center.y(), -0.02);
  robot.add_box(table, Eigen::Vector3d(2 * pile.table_half, 2 * pile.table_half, 0.04));
  for (size_t i = 0; i < pile.models.size(); ++i) {
    if (static_cast<int>(i) == skip) continue;
    for (const TriMesh* part : collision_meshes(pile.models[i])) {
      const TriMesh& m = *part;
      Eigen::Matrix3Xd V(3, m.vertices.size());
      Eigen::Matrix3Xi F(3, m.triangles.size());
      for (size_t k = 0; k < m.vertices.size(); ++k) V.col(k) = m.vertices[k].cast<double>();
      for (size_t k = 0; k < m.triangles.size(); ++k) F.col(k) = m.triangles[k];
      robot.add_mesh(V, F, poses[i]);
    }
  }
}

/// IK for one pose, seeded first from `seed` (when given); returns the first collision-free
/// solution or nothing.
std::optional<Eigen::VectorXd> solve_ik(const Robot& robot, const Eigen::Isometry3d& T_base_tcp,
                                        const Eigen::VectorXd* seed, bool check_collision,
                                        std::uint64_t rng_seed = 1) {
  pilekit::IkOptions opt;
  opt.free_tool_z_rotation = true;  // suction (and the camera: any roll of the view is fine)
  opt.max_seeds = 16;
  if (seed != nullptr) {
    opt.seeding = pilekit::IkSeeding::kGiven;
    opt.given_seeds = *seed;
  }
  for (int attempt = 0; attempt < 4; ++attempt) {
    opt.rng_seed = rng_seed + 101 * attempt;
    const pilekit::IkSolver solver(robot.chain, opt);
    const pilekit::IkResult r = solver.solve({T_base_tcp});
    if (!r.success[0]) continue;
    const Eigen::VectorXd q = r.q.col(0);
    if (check_collision &&
        (robot.collision.self_collision(q) || robot.collision.scene_collision(q)))
      continue;
    return q;
  }
  return std::nullopt;
}

/// Cartesian straight line of the TCP from fk(q0) by `delta` (world frame), orientation kept,
/// waypoints every 1 cm, each solved by IK seeded with the previous one.
std::optional<JointPath> cartesian_line(const Robot& robot, const Eigen::VectorXd& q0,
                                        const Eigen::Vector3d& delta) {
  JointPath path{q0};
  const Eigen::Isometry3d T0 = robot.chain.fk(q0);
  const int n = std::max(1, static_cast<int>(std::ceil(delta.norm() / 0.01)));
  for (int k = 1; k <= n; ++k) {
    Eigen::Isometry3d T = T0;
    T.translation() += delta * (static_cast<double>(k) / n);
    const auto q = solve_ik(robot, T, &path.back(), false);
    if (!q || (*q - path.back()).cwiseAbs().maxCoeff() > 0.3) return std::nullopt;  // no jumps
    path.push_back(*q);
  }
  return path;
}

// ---- perception and decision ----------------------------------------------------------------

struct Grasp {
  int target = -1;         ///< object index
  Eigen::Vector3d point;   ///< world
  Eigen::Vector3d normal;  ///< world, towards the camera
  int pixels = 0;          ///< visible target pixels used
};

/// Visible pixels of each object over all views.
std::vector<int> visible_pixels(const std::vector<RgbdFrame>& views, int n) {
  std::vector<int> count(n, 0);
  for (const auto& f : views)
    for (uint16_t l : f.label)
      if (l >= 1 && l <= n) ++count[l - 1];
  return count;
}

/// Target candidates, best first: the named class when given (most visible instance first), else
/// the most occluded objects that show >= 400 pixels in the first view. Occlusion = the pixels
/// the first view's mask shows of an object over the pixels its model covers when rendered alone
/// at its refined estimate (quarter resolution, counts scaled by 16): the choice uses what
/// perception knows, not the true poses. The renderer's objects are back at the true poses after.
std::vector<int> rank_targets(const Pile& pile, const std::vector<Eigen::Isometry3d>& estimate,
                              const std::vector<RgbdFrame>& views, pilekit_sim::Renderer& renderer,
                              const std::vector<int>& handles, const Eigen::Isometry3d& T_W_C0,
                              const std::string& target_class) {
  const int n = static_cast<int>(pile.models.size());
  const std::vector<int> visible = visible_pixels({views[0]}, n);
  constexpr int kScale = 4;
  const int w = views[0].width / kScale, h = views[0].height / kScale;
  // pixel (u, v) of the small image covers pixels kScale u .. kScale u + kScale - 1
  const pilekit::CameraIntrinsics K{kCamera.fx / kScale, kCamera.fy / kScale,
                                    (kCamera.cx + 0.5) / kScale - 0.5,
                                    (kCamera.cy + 0.5) / kScale - 0.5};
  std::vector<std::pair<double, int>> ranked;
  for (int i = 0; i < n; ++i) {
    if (visible[i] < 400) continue;
    double score;
    if (!target_class.empty()) {
      if (pile.models[i].name != target_class) continue;
      score = -visible[i];
    } else {
      for (int j = 0; j < static_cast<int>(handles.size()); ++j)
        renderer.set_visible(handles[j], j == i + 1);  // handle 0 is the table
      renderer.set_pose(handles[i + 1], estimate[i]);
      const RgbdFrame alone = renderer.render(K, T_W_C0, w, h);
      renderer.set_pose(handles[i + 1], pile.poses[i]);
      int unoccluded = 0;
      for (uint16_t l : alone.label) unoccluded += l == i + 1;
      score = static_cast<double>(visible[i]) / std::max(1, kScale * kScale * unoccluded);
    }
    ranked.emplace_back(score, i);
  }
  for (int h : handles) renderer.set_visible(h, true);
  std::sort(ranked.begin(), ranked.end());
  std::vector<int> order;
  for (const auto& r : ranked) order.push_back(r.second);
  return order;
}

/// Grasp point = the visible target surface point nearest the centroid of the visible target
/// points (all views); normal = least-variance direction of the points near it, facing the
/// camera (thesis eq. 4.1-4.2: the suction axis is aligned with the surface normal).
Grasp grasp_from_views(const std::vector<RgbdFrame>& views,
                       const std::vector<Eigen::Isometry3d>& T_W_Cs, int target) {
  std::vector<Eigen::Vector3d> pts, eyes;
  for (size_t k = 0; k < views.size(); ++k) {
    const RgbdFrame& f = views[k];
    for (int v = 0; v < f.height; v += 2)
      for (int u = 0; u < f.width; u += 2) {
        const size_t i = static_cast<size_t>(v) * f.width + u;
        if (f.label[i] != target + 1 || f.depth[i] <= 0) continue;
        const double z = f.depth[i];
        pts.push_back(T_W_Cs[k] * Eigen::Vector3d((u - kCamera.cx) / kCamera.fx * z,
                                                  (v - kCamera.cy) / kCamera.fy * z, z));
        eyes.push_back(T_W_Cs[k].translation());
      }
  }
  Grasp g;
  g.target = target;
  g.pixels = static_cast<int>(pts.size());
  if (pts.empty()) return g;
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (const auto& p : pts) c += p;
  c /= static_cast<double>(pts.size());
  size_t nearest = 0;
  for (size_t i = 1; i < pts.size(); ++i)
    if ((pts[i] - c).squaredNorm() < (pts[nearest] - c).squaredNorm()) nearest = i;
  g.point = pts[nearest];
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  std::vector<Eigen::Vector3d> local;
  for (const auto& p : pts)
    if ((p - g.point).norm() < 0.02) local.push_back(p);
  for (const auto& p : local) mean += p;
  mean /= static_cast<double>(local.size());
  Eigen::Matrix3d cov = Eigen::Matrix3d::Zero();
  for (const auto& p : local) cov += (p - mean) * (p - mean).transpose();
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(cov);
  g.normal = es.eigenvectors().col(0);
  if (g.normal.dot(eyes[nearest] - g.point) < 0) g.normal = -g.normal;
  return g;
}

/// TCP pose with the tool z axis along -normal (pushing into the surface) at `p`.
Eigen::Isometry3d suction_pose(const Eigen::Vector3d& p, const Eigen::Vector3d& normal) {
  const Eigen::Vector3d z = -normal.normalized();
  Eigen::Vector3d x = Eigen::Vector3d::UnitX() - z * z.x();
  if (x.norm() < 1e-6) x = Eigen::Vector3d::UnitY() - z * z.y();
  x.normalize();
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear().col(0) = x;
  T.linear().col(1) = z.cross(x);
  T.linear().col(2) = z;
  T.translation() = p;
  return T;
}

// ---- perception: object-level fusion and pose refinement -----------------------------------

Eigen::Vector4d quat_xyzw(const Eigen::Isometry3d& T) {
  Eigen::Quaterniond q(T.rotation());
  if (q.w() < 0) q.coeffs() *= -1;
  return {q.x(), q.y(), q.z(), q.w()};
}

Eigen::Isometry3d pose_of(const Eigen::Vector4d& q, const Eigen::Vector3d& t) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear() = Eigen::Quaterniond(q[3], q[0], q[1], q[2]).normalized().toRotationMatrix();
  T.translation() = t;
  return T;
}

/// Solid model points (pitch = diagonal / 32) with their SDF, computed once per model: piles
/// repeat models, and the points live in the model frame.
const pilekit::ModelPoints& model_points_of(const ObjectModel& model) {
  static std::map<std::string, pilekit::ModelPoints> cache;
  auto it = cache.find(model.name);
  if (it != cache.end()) return it->second;
  std::vector<float> V;
  std::vector<std::int32_t> F;
  for (const auto& v : model.visual.vertices) V.insert(V.end(), {v.x(), v.y(), v.z()});
  for (const auto& t : model.visual.triangles) F.insert(F.end(), {t.x(), t.y(), t.z()});
  pilekit::ModelPoints all = pilekit::model_points_from_triangles(V, F, model.diagonal() / 32.0);
  // At most ~2,000 points per object (the size the collision-loss benchmark uses): a solid box
  // at diagonal / 32 has tens of thousands.
  const std::int64_t step = std::max<std::int64_t>(1, all.size() / 2000);
  pilekit::ModelPoints kept;
  for (std::int64_t k = 0; k < all.size(); k += step) {
    kept.points.insert(kept.points.end(), &all.points[3 * k], &all.points[3 * k + 3]);
    kept.sdf.push_back(all.sdf[k]);
  }
  return cache.emplace(model.name, std::move(kept)).first->second;
}

/// 2,000 points sampled uniformly (area-weighted, fixed seed) on the visual mesh's surface, in
/// the model frame, once per model: the targets of ICP. The solid model points are voxel centres
/// up to a pitch inside the surface, so aligning them to observed surface points is biased.
const std::vector<float>& surface_samples_of(const ObjectModel& model) {
  static std::map<std::string, std::vector<float>> cache;
  auto it = cache.find(model.name);
  if (it != cache.end()) return it->second;
  const auto& V = model.visual.vertices;
  std::vector<double> cumulative;
  double area = 0;
  for (const auto& t : model.visual.triangles) {
    area += 0.5 * (V[t.y()] - V[t.x()]).cross(V[t.z()] - V[t.x()]).norm();
    cumulative.push_back(area);
  }
  std::vector<float> out;
  std::mt19937 rng(12345);
  std::uniform_real_distribution<double> U(0.0, 1.0);
  for (int k = 0; k < 2000 && area > 0; ++k) {
    const size_t f = std::min<size_t>(
        cumulative.size() - 1,
        std::lower_bound(cumulative.begin(), cumulative.end(), U(rng) * area) - cumulative.begin());
    double a = U(rng), b = U(rng);
    if (a + b > 1) a = 1 - a, b = 1 - b;
    const auto& t = model.visual.triangles[f];
    const Eigen::Vector3f p =
        V[t.x()] + float(a) * (V[t.y()] - V[t.x()]) + float(b) * (V[t.z()] - V[t.x()]);
    out.insert(out.end(), {p.x(), p.y(), p.z()});
  }
  return cache.emplace(model.name, std::move(out)).first->second;
}

struct Perception {
  int instances = 0;  ///< instances the map created
  bool one_id_per_object = true;
  std::vector<Eigen::Isometry3d> initial, refined;
  std::vector<double> add_s_initial, add_s_icc, add_s_refined;
  /// Wall time of fusion, grids, ICC and ICP (the ADD-S evaluation against the truth excluded).
  double pipeline_ms = 0;
};

/// Fuses the views into an InstanceMap with the rendered masks, perturbs the true poses (standing
/// in for a pose estimator: 6 mm, ~6 degrees), then refines them jointly by ICC in each object's
/// surrounding grids and per object by point-to-plane ICP on its observed points.
Perception perceive(const Pile& pile, const std::vector<RgbdFrame>& views,
                    const std::vector<Eigen::Isometry3d>& T_W_Cs, int pixel_stride,
                    std::mt19937& rng, StageClock& clock) {
  const int n = static_cast<int>(pile.models.size());
  Perception out;
  // Object-model preparation (model points with SDF, surface samples): once per model and cached
  // (done offline in a real system), so outside the per-pick time. Also makes the per-object
  // tasks below pure readers of the caches.
  clock.start("preparation: model points (once per model)");
  for (const auto& m : pile.models) {
    model_points_of(m);
    surface_samples_of(m);
  }
  clock.stop();
  const auto t_start = std::chrono::steady_clock::now();
  clock.start("perception: instance fusion");
  pilekit::InstanceMapConfig cfg;
  // The background: a dense 1 cm box over the table and the camera positions (the workspace is
  // known, so no block allocation walk per frame; voxels outside the box are not mapped).
  cfg.background.storage = pilekit::OccupancyStorage::kDense;
  cfg.background.origin = Eigen::Vector3d(pile.center.x() - 0.48, pile.center.y() - 0.48, -0.08);
  cfg.background.dense_dims = Eigen::Vector3i(96, 96, 72);
  cfg.instance_voxel_size = 0.005;
  cfg.pixel_stride = pixel_stride;  // MoreFusion's authors used every 2nd row and column
  // Tracking renders each instance up to render_depth_factor x the measured depth. The default
  // (1.1, MoreFusion's) lets an instance show through an occluder up to ~5 cm in front of it at
  // this camera's 0.4-0.6 m, and pile 3 of the default then got a second instance for a mostly
  // hidden object (IoU 0.15); 1.03 keeps ~1.5 cm, three 5 mm voxels.
  cfg.render_depth_factor = 1.03;
  pilekit::InstanceMap map(cfg);
  std::vector<int> instance_of(n, -1);
  std::vector<std::vector<float>> observed(n);
  std::vector<int> classes;
  for (const auto& m : pile.models) classes.push_back(m.class_id);
  for (size_t k = 0; k < views.size(); ++k) {
    const RgbdFrame& f = views[k];
    std::vector<std::int32_t> labels(f.label.begin(), f.label.end());
    pilekit::InstanceFrame frame;
    frame.depth =
        pilekit::DepthImage(pilekit::image_view<const float>(f.depth.data(), f.height, f.width));
    frame.labels = pilekit::image_view<const std::int32_t>(labels.data(), f.height, f.width);
    frame.class_ids = classes;
    frame.intrinsics = kCamera;
    frame.T_W_C = T_W_Cs[k];
    const pilekit::InstanceFusionResult r = map.integrate(frame);
    for (int i = 0; i < n; ++i) {
      const int id = r.instance_of_label[i];
      if (id < 0) continue;
      if (instance_of[i] >= 0 && instance_of[i] != id) out.one_id_per_object = false;
      instance_of[i] = id;
    }
    for (int v = 0; v < f.height; v += cfg.pixel_stride)
      for (int u = 0; u < f.width; u += cfg.pixel_stride) {
        const size_t i = static_cast<size_t>(v) * f.width + u;
        if (f.label[i] == 0 || f.depth[i] <= 0) continue;
        const double z = f.depth[i];
        const Eigen::Vector3d p = T_W_Cs[k] * Eigen::Vector3d((u - kCamera.cx) / kCamera.fx * z,
                                                              (v - kCamera.cy) / kCamera.fy * z, z);
        for (int c = 0; c < 3; ++c) observed[f.label[i] - 1].push_back(static_cast<float>(p[c]));
      }
  }
  out.instances = map.instance_count();
  clock.stop();

  std::normal_distribution<double> n01(0.0, 1.0);
  std::vector<pilekit::ModelPoints> points(n);
  std::vector<pilekit::SurroundingGrids> grids(n);
  std::vector<pilekit::FusedGrids> fused;
  std::vector<pilekit::CollisionObject> objects;
  std::vector<int> refined_index(n, -1);
  for (int i = 0; i < n; ++i) {
    Eigen::Isometry3d T = pile.poses[i];
    T.translation() += 0.006 * Eigen::Vector3d(n01(rng), n01(rng), n01(rng));
    T.linear() = Eigen::AngleAxisd(0.1 * n01(rng),
                                   Eigen::Vector3d(n01(rng), n01(rng), n01(rng)).normalized())
                     .toRotationMatrix() *
                 T.linear();
    out.initial.push_back(T);
  }
  clock.start("perception: surrounding grids");
  // One task per object (the map is only read: concurrent const queries are safe).
  tbb::parallel_for(0, n, [&](int i) {
    if (instance_of[i] < 0) return;  // never seen: keeps its initial estimate
    points[i] = model_points_of(pile.models[i]);
    if (points[i].size() == 0) return;
    pilekit::SurroundingGridOptions gopt;
    gopt.ground_no_entry = true;
    const Eigen::Vector3d centre =
        out.initial[i] * pile.models[i].visual.bounds().center().cast<double>();
    grids[i] = pilekit::surrounding_grids(map, instance_of[i], centre, pile.models[i].diagonal(),
                                          gopt);
  });
  for (int i = 0; i < n; ++i) {
    if (instance_of[i] < 0 || points[i].size() == 0) continue;
    const int G = grids[i].grid_size;
    pilekit::FusedGrids g;
    g.self = pilekit::grid_view<const float>(grids[i].self.data(), G, G, G);
    g.other = pilekit::grid_view<const float>(grids[i].other.data(), G, G, G);
    g.free = pilekit::grid_view<const float>(grids[i].free.data(), G, G, G);
    g.pitch = grids[i].pitch;
    pilekit::CollisionObject o;
    o.points = pilekit::points_view<const float>(points[i].points.data(), points[i].size());
    o.sdf = pilekit::array_view<const float>(points[i].sdf.data(), points[i].size());
    o.quaternion_xyzw = quat_xyzw(out.initial[i]);
    o.translation = out.initial[i].translation();
    o.grid.origin = grids[i].origin;
    o.grid.pitch = grids[i].pitch;
    o.grid.size = G;
    refined_index[i] = static_cast<int>(objects.size());
    objects.push_back(o);
    fused.push_back(g);
  }
  out.refined = out.initial;
  std::vector<Eigen::Isometry3d> after_icc = out.initial;
  // Point-to-point: with one or two faces of a box in view, point-to-plane lets the model slide
  // along them (measured: mean ADD-S 3.2 -> 10.4 mm on the default piles).
  pilekit::IcpOptions icp_options;
  icp_options.point_to_plane = false;
  icp_options.max_iterations = 15;
  icp_options.convergence_translation = 1e-5;
  clock.stop();
  clock.start("perception: ICC");
  if (!objects.empty()) {
    const pilekit::RefineResult r = pilekit::refine_poses(objects, fused);
    for (int i = 0; i < n; ++i)
      if (refined_index[i] >= 0)
        after_icc[i] =
            pose_of(r.quaternions_xyzw[refined_index[i]], r.translations[refined_index[i]]);
  }
  clock.stop();
  clock.start("perception: ICP");
  // One task per object: the ICPs are independent.
  tbb::parallel_for(0, n, [&](int i) {
    out.refined[i] = after_icc[i];
    if (refined_index[i] < 0 || observed[i].size() < 90) return;
    // ICP from the observed points (at most ~1,000) to the model's surface samples: every
    // observed point has its counterpart on the model, while many model points (the hidden
    // side) have none in a partial view. So icp() runs with the roles swapped, on the inverse
    // pose T_M_W, and the result is inverted back.
    const std::vector<float>& surface = surface_samples_of(pile.models[i]);
    std::vector<float> obs;
    const size_t n_obs = observed[i].size() / 3, step_o = (n_obs + 999) / 1000;
    for (size_t k = 0; k < n_obs; k += step_o)
      obs.insert(obs.end(), &observed[i][3 * k], &observed[i][3 * k + 3]);
    if (surface.size() < 90) return;
    const Eigen::Isometry3d T_M_W = after_icc[i].inverse();
    const pilekit::IcpResult r =
        pilekit::icp(pilekit::points_view<const float>(obs.data(), obs.size() / 3),
                     pilekit::points_view<const float>(surface.data(), surface.size() / 3),
                     quat_xyzw(T_M_W), T_M_W.translation(), icp_options);
    out.refined[i] = pose_of(r.quaternion_xyzw, r.translation).inverse();
  });
  clock.stop();
  out.pipeline_ms =
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t_start).count();
  // Evaluation against the true poses (not part of the timed pipeline): ADD-S over the 2,000
  // surface samples (the solid model points are voxel centres inside the object, where an
  // estimate's points always find a near neighbour: the error read as the lattice spacing), the
  // true pose first (the mean runs over the true points, as MoreFusion's average_distance).
  for (int i = 0; i < n; ++i) {
    const std::vector<float>& surface = surface_samples_of(pile.models[i]);
    const auto pv =
        pilekit::points_view<const float>(surface.data(), std::int64_t(surface.size() / 3));
    auto err = [&](const Eigen::Isometry3d& T) {
      return pilekit::pose_add_s(pv, quat_xyzw(pile.poses[i]), pile.poses[i].translation(),
                                 quat_xyzw(T), T.translation());
    };
    out.add_s_initial.push_back(err(out.initial[i]));
    out.add_s_icc.push_back(err(after_icc[i]));
    out.add_s_refined.push_back(err(out.refined[i]));
  }
  return out;
}

double mean(const std::vector<double>& v) {
  double m = 0;
  for (double x : v) m += x / std::max<size_t>(1, v.size());
  return m;
}

// ---- the Q-network method (SafePicking) ------------------------------------------------------

/// SafePicking's extraction: N = 5 steps; at each the FusionNet scores every (residual action,
/// continue / terminate) pair for the observation (heightmap at the grasp point with the target
/// channel, object tokens: class one-hot, pose with x, y relative to the grasp point, grasped
/// flag, end-effector history of 5 poses) and the best pair is taken; each action moves the tool
/// by its residual (translation in the world, rotation about the tool axes), solved by IK. After
/// the episode the tool is lifted to 30 cm above the grasp. Returns the joint path.
std::optional<JointPath> qnet_extraction(const pilekit::QNetwork& net, const Robot& robot,
                                         const Pile& pile,
                                         const std::vector<Eigen::Isometry3d>& estimate, int target,
                                         const Eigen::VectorXd& q_grasp,
                                         const pilekit::Heightmap& hm, std::string* failure) {
  const pilekit::ActionSet actions = pilekit::ActionSet::code486();
  const Eigen::Isometry3d T_grasp = robot.chain.fk(q_grasp);
  const Eigen::Vector3d g = T_grasp.translation();
  std::vector<Eigen::Isometry3d> history(5, T_grasp);
  JointPath path{q_grasp};
  Eigen::Isometry3d T = T_grasp;
  const Eigen::Isometry3d T_tool_obj = T_grasp.inverse() * estimate[target];
  auto pose7 = [&](const Eigen::Isometry3d& P, float* out) {
    const Eigen::Quaterniond q(P.rotation());
    const Eigen::Vector3d t = P.translation();
    const float v[7] = {float(t.x() - g.x()), float(t.y() - g.y()), float(t.z()), float(q.x()),
                        float(q.y()),         float(q.z()),         float(q.w())};
    std::copy(v, v + 7, out);
  };
  for (int step = 0; step < 5; ++step) {
    pilekit::QObservation ob;
    ob.heightmap.resize(2 * 128 * 128);
    for (int i = 0; i < 128 * 128; ++i) {
      ob.heightmap[i] = hm.height[i];
      ob.heightmap[128 * 128 + i] = hm.mask[i];
    }
    // The target first, then the nearest others (at most 8 tokens).
    std::vector<std::pair<double, int>> order;
    for (size_t i = 0; i < pile.models.size(); ++i)
      order.emplace_back(
          static_cast<int>(i) == target ? -1.0 : (estimate[i].translation() - g).head<2>().norm(),
          static_cast<int>(i));
    std::sort(order.begin(), order.end());
    for (size_t k = 0; k < order.size() && k < 8; ++k) {
      const int i = order[k].second;
      std::vector<float> f(50, 0.0f);
      f[pile.models[i].class_id % 7] = 1.0f;
      pose7(i == target ? T * T_tool_obj : estimate[i], &f[7]);
      f[14] = i == target ? 1.0f : 0.0f;
      for (int h = 0; h < 5; ++h) pose7(history[h], &f[15 + 7 * h]);
      ob.objects.insert(ob.objects.end(), f.begin(), f.end());
    }
    const pilekit::QChoice c = pilekit::argmax_q(net.score(ob, actions));
    if (c.action < 0) {
      *failure = "Q-network returned no finite value";
      return std::nullopt;
    }
    const float* a = &actions.values[6 * c.action];
    Eigen::Isometry3d next = T;
    next.translation() += Eigen::Vector3d(a[0], a[1], a[2]);
    next.linear() = T.linear() * (Eigen::AngleAxisd(a[3], Eigen::Vector3d::UnitX()) *
                                  Eigen::AngleAxisd(a[4], Eigen::Vector3d::UnitY()) *
                                  Eigen::AngleAxisd(a[5], Eigen::Vector3d::UnitZ()))
                                     .toRotationMatrix();
    const auto q = solve_ik(robot, next, &path.back(), false);
    if (!q) {
      *failure = "no IK for Q-network step " + std::to_string(step + 1);
      return std::nullopt;
    }
    path.push_back(*q);
    T = robot.chain.fk(*q);
    history.erase(history.begin());
    history.push_back(T);
    if (c.terminate) break;
  }
  const double rise = g.z() + 0.3 - T.translation().z();
  if (rise > 0.005) {
    const auto up = cartesian_line(robot, path.back(), Eigen::Vector3d(0, 0, rise));
    if (!up) {
      *failure = "no IK for the final lift";
      return std::nullopt;
    }
    path.insert(path.end(), up->begin() + 1, up->end());
  }
  return path;
}

// ---- execution in Bullet --------------------------------------------------------------------

struct ExecResult {
  bool success = false;
  std::string failure;
  double translation_sum = 0;   ///< m, non-target objects, start -> end
  double max_velocity_sum = 0;  ///< m/s, non-target objects, max over the execution
  double lift = 0;              ///< m, target z gain
  double path_length = 0;       ///< rad
  double heightmap_changed_percent = 0;  ///< cells of the heightmap that changed (before/after)
  double heightmap_changed_litres = 0;   ///< volume of the change
  bool executed = false;                 ///< a plan was found and run (else no motion figures)
  std::vector<Eigen::Isometry3d> final_poses;
};

/// Rebuilds the pile, puts the arm at the grasp configuration, seals the suction cup on the
/// target when the target's surface is at the cup (suction = fixed constraint between the
/// kinematic tool body and the object), drives the arm along the joint path at <= 1 rad/s and
/// measures the non-target objects.
ExecResult execute(const Robot& robot, const Pile& pile, int target, const JointPath& path) {
  ExecResult r;
  pilekit_sim::World world;
  world.add_table(pile.center, pile.table_half);
  for (size_t i = 0; i < pile.models.size(); ++i) world.add_object(pile.models[i], pile.poses[i]);
  // The suction cup as a kinematic convex body in the TCP frame (a 5 cm cylinder behind the
  // contact point), and every collision mesh of the URDF (links, hand, fingers) as a kinematic
  // convex body moved with its link: the arm pushes the objects it touches.
  TriMesh cup = pilekit_sim::make_cylinder(0.015f, 0.05f, 16);
  for (auto& v : cup.vertices) v.z() -= 0.026f;
  const JointPath dense = pilekit_pick::interpolate(path, 0.01);
  const int tool = world.add_kinematic({cup}, robot.chain.fk(dense.front()));
  std::vector<int> links;  // per link mesh: its kinematic body, -1 for a degenerate one
  for (const auto& lm : robot.collision.link_meshes(dense.front())) {
    TriMesh part;
    const Eigen::Matrix3Xd local = lm.pose.inverse() * lm.vertices;
    for (Eigen::Index c = 0; c < local.cols(); ++c)
      part.vertices.push_back(local.col(c).cast<float>());
    links.push_back(part.vertices.size() < 4 ? -1 : world.add_kinematic({part}, lm.pose));
  }
  // The seal: the first object on the tool axis, probed from 2 cm behind to 2 cm beyond the
  // contact point, must be the target, with its surface within 1 cm of the contact point (the
  // grasp point is a depth sample of the true surface, so this catches depth noise, IK error
  // and a neighbour in the way).
  {
    const Eigen::Isometry3d T = robot.chain.fk(dense.front());
    const Eigen::Vector3d z = T.linear().col(2);  // into the surface
    double d = -1;
    const int hit =
        world.first_object_hit(T.translation() - 0.02 * z, T.translation() + 0.02 * z, &d);
    if (hit != target || std::abs(d - 0.02) > 0.01) {
      r.failure = hit < 0 ? "no surface within 2 cm of the suction cup on its axis"
                          : (hit != target
                                 ? "another object is first on the suction cup's axis"
                                 : "the target's surface is " + std::to_string(std::abs(d - 0.02)) +
                                       " m from the suction cup");
    }
  }
  if (r.failure.empty()) world.attach(target, tool);
  std::vector<double> vmax(pile.models.size(), 0.0);
  const double z0 = world.object_pose(target).translation().z();
  for (size_t k = 1; k < dense.size(); ++k) {
    const double dq = (dense[k] - dense[k - 1]).cwiseAbs().maxCoeff();
    world.set_kinematic_pose(tool, robot.chain.fk(dense[k]));
    const auto poses = robot.collision.link_mesh_poses(dense[k]);
    for (size_t j = 0; j < poses.size(); ++j)
      if (links[j] >= 0) world.set_kinematic_pose(links[j], poses[j]);
    world.step(std::max(dq / 1.0, 1.0 / 240.0));
    for (int i = 0; i < world.num_objects(); ++i)
      vmax[i] = std::max(vmax[i], world.object_linear_velocity(i).norm());
  }
  world.step(0.5);
  for (int i = 0; i < world.num_objects(); ++i) {
    r.final_poses.push_back(world.object_pose(i));
    if (i == target) continue;
    r.translation_sum += (world.object_pose(i).translation() - pile.poses[i].translation()).norm();
    r.max_velocity_sum += vmax[i];
  }
  r.lift = world.object_pose(target).translation().z() - z0;
  r.path_length = pilekit_pick::trajectory_length(path);
  r.success = r.failure.empty() && r.lift > 0.1;
  if (!r.success && r.failure.empty())
    r.failure = "target lifted only " + std::to_string(r.lift) + " m";
  return r;
}

/// Heightmap of the pile at `poses` (target hidden), seen from the views' cameras.
pilekit::Heightmap heightmap_of(pilekit_sim::Renderer& renderer, const std::vector<int>& handles,
                                const std::vector<Eigen::Isometry3d>& poses, int target,
                                const std::vector<Eigen::Isometry3d>& T_W_Cs,
                                const pilekit::HeightmapSpec& spec, int width, int height,
                                std::vector<RgbdFrame>* frames_out = nullptr) {
  for (size_t i = 0; i < poses.size(); ++i) renderer.set_pose(handles[i + 1], poses[i]);
  renderer.set_visible(handles[target + 1], false);
  std::vector<RgbdFrame> frames;
  for (const auto& T : T_W_Cs) frames.push_back(renderer.render(kCamera, T, width, height));
  renderer.set_visible(handles[target + 1], true);
  std::vector<pilekit::DepthFrame> df;
  for (size_t k = 0; k < frames.size(); ++k)
    df.push_back({pilekit::DepthImage(pilekit::image_view<const float>(
                      frames[k].depth.data(), frames[k].height, frames[k].width)),
                  {},
                  kCamera,
                  T_W_Cs[k]});
  pilekit::Heightmap h = pilekit::make_heightmap(df, spec);
  if (frames_out) *frames_out = std::move(frames);
  return h;
}

}  // namespace

int main(int argc, char** argv) {
  Options o;
  if (const char* d = std::getenv("PILEKIT_DATA")) o.data = d;
  if (o.data.empty()) o.data = PILEKIT_DEFAULT_DATA;
  pilekit_examples::Cli cli(
      argc, argv,
      "usage: pilekit_pick_demo [--piles N] [--objects N] [--seed S] [--ycb DIR]"
      " [--target CLASS] [--data DIR] [--out DIR] [--noise K]"
      " [--qnet-weights FILE.safetensors] [--qnet-random SEED] [--pixel-stride N]\n"
      "  defaults: --piles 3 --objects 8 --seed 7, procedural objects, --out out/demo,\n"
      "  --noise 0.001 (depth noise sigma = K d^2: K metres at 1 m), --pixel-stride 2\n"
      "  exit codes: 0 done, 1 error, 2 bad arguments, 77 data folder (Panda URDF) not found\n");
  try {
    while (cli.next()) {
      if (cli.is("--piles"))
        o.piles = static_cast<int>(cli.integer(1, 1000));
      else if (cli.is("--objects"))
        o.objects = static_cast<int>(cli.integer(1, 20));
      else if (cli.is("--seed"))
        o.seed = static_cast<unsigned>(cli.integer(0, 4294967295LL));
      else if (cli.is("--ycb"))
        o.ycb = cli.value();
      else if (cli.is("--target"))
        o.target_class = cli.value();
      else if (cli.is("--data"))
        o.data = cli.value();
      else if (cli.is("--out"))
        o.out = cli.value();
      else if (cli.is("--noise"))
        o.noise = cli.real(0.0, 0.05);
      else if (cli.is("--qnet-weights"))
        o.qnet_weights = cli.value();
      else if (cli.is("--qnet-random"))
        o.qnet_random = static_cast<int>(cli.integer(0, 2147483647LL));
      else if (cli.is("--pixel-stride"))
        o.pixel_stride = static_cast<int>(cli.integer(1, 16));
      else
        cli.unknown();
    }
  } catch (const pilekit_examples::CliError& e) {
    return cli.fail(e);
  }
  if (cli.help()) return 0;
  try {
    const std::vector<ObjectModel> models =
        o.ycb.empty() ? pilekit_sim::procedural_models() : pilekit_sim::ycb_models(o.ycb);
    if (!o.target_class.empty()) {
      // A class no model has would skip every pile as "no reachable target": refused up front.
      std::string known;
      bool found = false;
      for (const auto& m : models) {
        found = found || m.name == o.target_class;
        if (known.find(" " + m.name + ",") == std::string::npos) known += " " + m.name + ",";
      }
      if (!found) {
        if (!known.empty()) known.pop_back();
        std::cerr << "--target '" << o.target_class << "' is not a class of the object set;"
                  << " classes:" << known << "\n";
        return 2;
      }
    }
    Robot robot = make_robot(o.data);
    // (after the arguments, the object set and the data folder are known good: a bad option
    // left an empty output folder behind before; found by a review)
    fs::create_directories(o.out);
    std::mt19937 rng(o.seed);
    pilekit_pick::JointPlanner::seed(o.seed);  // RRT-Connect's plans repeat from run to run
    nlohmann::json summary;
    summary["options"] = {{"piles", o.piles},
                          {"objects", o.objects},
                          {"seed", o.seed},
                          {"ycb", o.ycb.empty() ? "procedural" : o.ycb},
                          {"noise_sigma_at_1m_m", o.noise},
                          {"pixel_stride", o.pixel_stride},
                          {"target", o.target_class.empty() ? "most occluded" : o.target_class},
                          {"data", o.data},
                          {"cpu_threads", pilekit::cpu_thread_count()},
                          {"simd", pilekit::cpu_simd_target()}};
    std::vector<std::string> methods = {"naive", "heuristic", "rrt_connect"};
    std::optional<pilekit::QNetwork> qnet;
    if (!o.qnet_weights.empty()) {
      if (!fs::exists(o.qnet_weights))
        throw std::runtime_error("Q-network weights '" + o.qnet_weights + "' not found");
      qnet.emplace(pilekit::QNetwork::from_safetensors(o.qnet_weights));
    } else if (o.qnet_random >= 0) {
      // Untrained: shows the plumbing and the cost, not a policy.
      qnet.emplace(pilekit::reference::random_qnetwork(pilekit::QNetworkVariant::kFusion,
                                                       static_cast<unsigned>(o.qnet_random)));
    }
    if (qnet) methods.push_back("qnet");
    summary["options"]["qnet"] =
        !qnet ? "none (no weights file given)"
              : (o.qnet_weights.empty() ? "random weights (untrained)" : o.qnet_weights);
    std::map<std::string, std::vector<ExecResult>> results;
    StageClock clock;
    std::vector<double> decision_ms;

    for (int p = 0; p < o.piles; ++p) {
      const std::string prefix = o.out + "/pile" + std::to_string(p);
      // 1. The pile.
      progress(p, o.piles, "simulating a pile of " + std::to_string(o.objects) + " objects");
      Pile pile;
      pile.center = Eigen::Vector2d(0.5, 0.0);
      {
        pilekit_sim::PileOptions popt;
        popt.num_objects = o.objects;
        popt.center = pile.center;
        pilekit_sim::World world;
        clock.start("physics: pile");
        const int attempts = pilekit_sim::build_pile(world, models, popt, rng);
        clock.stop();
        if (attempts == 0) {  // (ended the whole run before; found by a review)
          progress(p, o.piles, "no pile settled within 5 attempts; pile skipped");
          summary["piles"].push_back({{"skipped", "no pile settled within 5 attempts"}});
          continue;
        }
        for (int i = 0; i < world.num_objects(); ++i) {
          pile.models.push_back(world.object_model(i));
          pile.poses.push_back(world.object_pose(i));
        }
      }
      // 2. Views reached with IK: three viewpoints 0.45 m above the pile, looking at it.
      progress(p, o.piles, "moving the wrist camera to 3 viewpoints (IK) and rendering RGB-D");
      pilekit_sim::Renderer renderer;
      std::vector<int> handles;
      Eigen::Isometry3d table_pose = Eigen::Isometry3d::Identity();
      table_pose.translation() = Eigen::Vector3d(pile.center.x(), pile.center.y(), -0.025);
      handles.push_back(renderer.add_mesh(pilekit_sim::make_box({0.4f, 0.4f, 0.025f}), 0,
                                          {0.55f, 0.5f, 0.45f}, table_pose));
      for (size_t i = 0; i < pile.models.size(); ++i)
        handles.push_back(renderer.add_mesh(pile.models[i].visual, static_cast<uint16_t>(i + 1),
                                            pile.models[i].color, pile.poses[i]));
      set_robot_scene(robot.collision, pile, pile.poses, -1);  // (views: before perception)
      const Eigen::Vector3d look(pile.center.x(), pile.center.y(), 0.05);
      std::vector<Eigen::Isometry3d> T_W_Cs;
      std::vector<Eigen::VectorXd> view_q;
      clock.start("decision: view IK");
      for (int v = 0; v < 3; ++v) {
        const double a = M_PI + (v - 1) * 0.6;  // viewpoints on the robot's side of the pile
        const Eigen::Vector3d eye =
            look + Eigen::Vector3d(0.25 * std::cos(a), 0.25 * std::sin(a), 0.45);
        const Eigen::Isometry3d T_W_C = pilekit_sim::look_at(eye, look);
        const auto q = solve_ik(robot, T_W_C * T_tcp_cam().inverse(), &robot.home, true, 11 + v);
        if (!q) continue;
        view_q.push_back(*q);
        T_W_Cs.push_back(robot.chain.fk(*q) * T_tcp_cam());  // the pose actually reached
      }
      clock.stop();
      if (T_W_Cs.empty()) {
        progress(p, o.piles, "no viewpoint is reachable; pile skipped");
        summary["piles"].push_back({{"skipped", "no viewpoint is reachable"}});
        continue;
      }
      std::vector<RgbdFrame> views;
      clock.start("sensing: render");
      for (const auto& T : T_W_Cs)
        views.push_back(renderer.render(kCamera, T, o.width, o.height, o.noise, &rng));
      clock.stop();
      save_views(views, prefix);
      // Perception: fusion of the views per object, then ICC + ICP from perturbed poses. The
      // planner's picture of the scene (robot scene, obstacles of the held object) uses the
      // refined estimates; Bullet executes against the true poses.
      progress(p, o.piles,
               "fusing " + std::to_string(views.size()) +
                   " views per object, refining poses (ICC + ICP)");
      const Perception perception = perceive(pile, views, T_W_Cs, o.pixel_stride, rng, clock);
      const double perception_ms = perception.pipeline_ms;
      {
        char line[200];
        std::snprintf(line, sizeof line,
                      "%d instances for %zu objects%s; mean ADD-S %.1f mm initial -> %.1f mm ICC "
                      "-> %.1f mm ICC+ICP",
                      perception.instances, pile.models.size(),
                      perception.one_id_per_object ? " (one id each)" : " (ids changed!)",
                      1000 * mean(perception.add_s_initial), 1000 * mean(perception.add_s_icc),
                      1000 * mean(perception.add_s_refined));
        progress(p, o.piles, line);
      }
      const std::vector<Eigen::Isometry3d>& estimate = perception.refined;
      // The scene as a TSDF (5 mm, block-sparse) fused from the same views with their colours
      // and instance labels, written as one coloured mesh and as one mesh per object (the
      // triangles whose vertices all carry the object's label). Output only: nothing downstream
      // uses it, so it is timed as its own stage, outside the per-pick figure.
      {
        clock.start("output: scene TSDF + meshes (PLY only)");
        pilekit::TsdfConfig tc;
        tc.voxel_size = 0.005;
        tc.truncation = 0.02;
        tc.with_color = true;
        tc.with_labels = true;
        tc.num_labels = static_cast<int>(pile.models.size()) + 1;  // 0 = table
        pilekit::TsdfVolume tsdf(tc);
        for (size_t k = 0; k < views.size(); ++k) {
          pilekit::TsdfFrame tf;
          const RgbdFrame& f = views[k];
          tf.depth = pilekit::DepthImage(
              pilekit::image_view<const float>(f.depth.data(), f.height, f.width));
          tf.color = pilekit::TensorView<const std::uint8_t, 3>(
              f.rgb.data(), {f.height, f.width, 3}, {static_cast<std::int64_t>(f.width) * 3, 3, 1});
          tf.labels = pilekit::image_view<const std::uint16_t>(f.label.data(), f.height, f.width);
          tf.intrinsics = kCamera;
          tf.T_W_C = T_W_Cs[k];
          tsdf.integrate(tf);
        }
        const pilekit::TsdfMesh mesh = tsdf.extract_mesh();
        clock.stop();
        std::vector<Eigen::Vector3f> V(mesh.vertex_count()), N(mesh.vertex_count());
        std::vector<Eigen::Matrix<unsigned char, 3, 1>> C(mesh.vertex_count());
        std::vector<Eigen::Vector3i> F(mesh.triangle_count());
        for (size_t i = 0; i < V.size(); ++i) {
          V[i] = Eigen::Vector3f(mesh.vertices[3 * i], mesh.vertices[3 * i + 1],
                                 mesh.vertices[3 * i + 2]);
          N[i] = Eigen::Vector3f(mesh.normals[3 * i], mesh.normals[3 * i + 1],
                                 mesh.normals[3 * i + 2]);
          C[i] << mesh.colors[3 * i], mesh.colors[3 * i + 1], mesh.colors[3 * i + 2];
        }
        for (size_t i = 0; i < F.size(); ++i)
          F[i] = Eigen::Vector3i(mesh.triangles[3 * i], mesh.triangles[3 * i + 1],
                                 mesh.triangles[3 * i + 2]);
        pilekit_sim::write_ply(prefix + "_fused_tsdf.ply", V, F, C, N);
        // One pass over the triangles: each one whose vertices carry the same object label goes
        // to that object's mesh (a vertex has one label, so one index map serves every object).
        struct Part {
          std::vector<Eigen::Vector3f> V, N;
          std::vector<Eigen::Matrix<unsigned char, 3, 1>> C;
          std::vector<Eigen::Vector3i> F;
        };
        std::vector<Part> parts(pile.models.size());
        std::vector<int> remap(V.size(), -1);
        for (const auto& t : F) {
          const std::uint16_t l = mesh.labels[t[0]];
          if (l == 0 || l > parts.size() || mesh.labels[t[1]] != l || mesh.labels[t[2]] != l)
            continue;
          Part& o = parts[l - 1];
          Eigen::Vector3i u;
          for (int c = 0; c < 3; ++c) {
            if (remap[t[c]] < 0) {
              remap[t[c]] = static_cast<int>(o.V.size());
              o.V.push_back(V[t[c]]);
              o.N.push_back(N[t[c]]);
              o.C.push_back(C[t[c]]);
            }
            u[c] = remap[t[c]];
          }
          o.F.push_back(u);
        }
        for (size_t obj = 0; obj < parts.size(); ++obj) {
          if (parts[obj].F.empty()) continue;  // never seen
          pilekit_sim::write_ply(prefix + "_fused_object" + std::to_string(obj + 1) + "_" +
                                     pile.models[obj].name + ".ply",
                                 parts[obj].V, parts[obj].F, parts[obj].C, parts[obj].N);
        }
      }

      // 3. Decision: target, grasp, heightmap at the grasp point.
      const auto t_decision = std::chrono::steady_clock::now();
      clock.start("decision: target (occlusion at the estimates)");
      const std::vector<int> candidates =
          rank_targets(pile, estimate, views, renderer, handles, T_W_Cs[0], o.target_class);
      clock.stop();
      // The first candidate whose grasp, pre-grasp (10 cm back along the normal) and straight
      // approach are reachable without touching anything but the target.
      int target = -1;
      Grasp grasp;
      std::optional<JointPath> approach;
      for (int c : candidates) {
        clock.start("decision: grasp");
        grasp = grasp_from_views(views, T_W_Cs, c);
        clock.stop();
        clock.start("decision: grasp IK");
        set_robot_scene(robot.collision, pile, estimate, c);
        Eigen::Isometry3d T_pre = suction_pose(grasp.point, grasp.normal);
        T_pre.translation() += 0.1 * grasp.normal;
        const auto q_pre = solve_ik(robot, T_pre, &view_q[0], true, 3);
        approach.reset();
        if (q_pre) approach = cartesian_line(robot, *q_pre, -0.1 * grasp.normal);
        bool free = approach.has_value();
        for (size_t k = 0; free && k < approach->size(); ++k)
          free = !robot.collision.self_collision((*approach)[k]) &&
                 !robot.collision.scene_collision((*approach)[k]);
        clock.stop();
        if (free) {
          target = c;
          break;
        }
      }
      nlohmann::json pj;
      if (target < 0) {
        progress(p, o.piles, "no candidate target has a collision-free grasp; pile skipped");
        pj["skipped"] = "no reachable target";
        summary["piles"].push_back(pj);
        continue;
      }
      clock.start("perception: heightmap");
      const pilekit::HeightmapSpec hspec =
          pilekit::HeightmapSpec::safepicking(grasp.point.x(), grasp.point.y());
      std::vector<pilekit::DepthFrame> dframes;
      std::vector<std::vector<uint8_t>> masks(views.size());
      for (size_t k = 0; k < views.size(); ++k) {
        masks[k].resize(views[k].label.size());
        for (size_t i = 0; i < masks[k].size(); ++i) masks[k][i] = views[k].label[i] == target + 1;
        dframes.push_back(
            {pilekit::DepthImage(pilekit::image_view<const float>(views[k].depth.data(),
                                                                  views[k].height, views[k].width)),
             pilekit::image_view<const uint8_t>(masks[k].data(), views[k].height, views[k].width),
             kCamera, T_W_Cs[k]});
      }
      const pilekit::Heightmap hm = pilekit::make_heightmap(dframes, hspec);
      clock.stop();
      decision_ms.push_back(perception_ms + std::chrono::duration<double, std::milli>(
                                                std::chrono::steady_clock::now() - t_decision)
                                                .count());
      save_heightmap(prefix + "_heightmap.png", hm.height, hm.spec.rows, hm.spec.cols, 0.0f, 0.25f);
      char line[256];
      std::snprintf(line, sizeof line,
                    "target %d (%s), grasp at (%.3f, %.3f, %.3f) normal (%.2f, %.2f, %.2f) from "
                    "%d points",
                    target + 1, pile.models[target].name.c_str(), grasp.point.x(), grasp.point.y(),
                    grasp.point.z(), grasp.normal.x(), grasp.normal.y(), grasp.normal.z(),
                    grasp.pixels);
      progress(p, o.piles, line);
      pj["target"] = {{"index", target + 1}, {"class", pile.models[target].name}};
      pj["perception"] = {{"instances", perception.instances},
                          {"objects", pile.models.size()},
                          {"one_id_per_object", perception.one_id_per_object},
                          {"mean_add_s_initial_m", mean(perception.add_s_initial)},
                          {"mean_add_s_icc_m", mean(perception.add_s_icc)},
                          {"mean_add_s_icc_icp_m", mean(perception.add_s_refined)}};
      pj["grasp_point"] = {grasp.point.x(), grasp.point.y(), grasp.point.z()};
      const Eigen::VectorXd q_grasp = approach->back();

      // 4. Extraction methods, each executed in a fresh copy of the pile.
      JointPlanner planner(robot.chain, robot.collision);
      std::vector<std::pair<TriMesh, Eigen::Isometry3d>> obstacles;
      for (size_t i = 0; i < pile.models.size(); ++i)
        if (static_cast<int>(i) != target)
          for (const TriMesh* part : collision_meshes(pile.models[i]))
            obstacles.emplace_back(*part, estimate[i]);
      planner.set_object_obstacles(obstacles);
      planner.attach(pile.models[target].visual,
                     robot.chain.fk(q_grasp).inverse() * estimate[target]);
      const pilekit::Heightmap before =
          heightmap_of(renderer, handles, pile.poses, target, T_W_Cs, hspec, o.width, o.height);
      save_heightmap(prefix + "_before.png", before.height, 128, 128, 0.0f, 0.25f);
      for (const std::string& method : methods) {
        progress(p, o.piles, "extraction: " + method);
        std::optional<JointPath> path;
        std::string plan_failure = "no path";
        clock.start("planning: " + method);
        if (method == "naive") {
          path = JointPath{q_grasp, robot.home};
        } else if (method == "heuristic") {
          path = cartesian_line(robot, q_grasp, Eigen::Vector3d(0, 0, 0.3));
          if (!path) plan_failure = "no IK along the straight-up line";
        } else if (method == "qnet") {
          path = qnet_extraction(*qnet, robot, pile, estimate, target, q_grasp, hm, &plan_failure);
        } else {
          // RRT-Connect to the heuristic's end pose. It starts from the shortest retreat along
          // the grasp normal (2, 4, ... 10 cm) whose end is collision-free: at the grasp itself
          // the object still touches its neighbours.
          std::optional<JointPath> out;
          for (double d = 0.02; d <= 0.1001; d += 0.02) {
            out = cartesian_line(robot, q_grasp, d * grasp.normal);
            if (out && planner.valid(out->back())) break;
            out.reset();
          }
          Eigen::Isometry3d T_up = robot.chain.fk(q_grasp);
          T_up.translation().z() += 0.3;
          const auto q_up = out ? solve_ik(robot, T_up, &out->back(), true, 5) : std::nullopt;
          if (!out) {
            plan_failure = "no collision-free retreat within 10 cm";
          } else if (!q_up) {
            plan_failure = "no IK for the lifted pose";
          } else if (!planner.valid(*q_up)) {
            plan_failure = "goal (lifted pose) in collision";
          } else {
            const auto rrt = planner.plan(out->back(), *q_up, 1.0);
            if (rrt) {
              path = *out;
              path->insert(path->end(), rrt->begin() + 1, rrt->end());
            } else {
              plan_failure = "RRT-Connect found no path in 1 s";
            }
          }
        }
        clock.stop();
        ExecResult r;
        if (!path) {
          r.failure = plan_failure;
          progress(p, o.piles, method + ": " + plan_failure);
        } else {
          clock.start("physics: execution");
          r = execute(robot, pile, target, *path);
          clock.stop();
          std::vector<RgbdFrame> after_frames;
          const pilekit::Heightmap after =
              heightmap_of(renderer, handles, r.final_poses, target, T_W_Cs, hspec, o.width,
                           o.height, &after_frames);
          std::vector<uint8_t> changed(128 * 128);
          const auto d = pilekit::heightmap_difference(
              pilekit::image_view<const float>(before.height.data(), 128, 128),
              pilekit::image_view<const float>(after.height.data(), 128, 128),
              pilekit::image_view<const uint8_t>(hm.mask.data(), 128, 128), {}, 0.004, 0.01,
              pilekit::image_view<uint8_t>(changed.data(), 128, 128));
          save_heightmap(prefix + "_after_" + method + ".png", after.height, 128, 128, 0.0f, 0.25f);
          std::vector<float> diff(128 * 128);
          for (size_t i = 0; i < diff.size(); ++i)
            diff[i] = std::abs(after.height[i] - before.height[i]) * (changed[i] ? 1.0f : 0.0f);
          save_heightmap(prefix + "_difference_" + method + ".png", diff, 128, 128, 0.0f, 0.1f);
          r.heightmap_changed_percent = d.changed_fraction_percent;
          r.heightmap_changed_litres = d.volume_litres;
          // Scene at the end of the method: objects and the robot (grey, its collision meshes
          // at the path's last configuration; world = robot base frame) as one coloured PLY.
          std::vector<Eigen::Vector3f> V;
          std::vector<Eigen::Vector3i> F;
          std::vector<Eigen::Matrix<unsigned char, 3, 1>> C;
          for (size_t i = 0; i < pile.models.size(); ++i) {
            const int base = static_cast<int>(V.size());
            for (const auto& v : pile.models[i].visual.vertices) {
              V.push_back((r.final_poses[i].cast<float>() * v));
              C.push_back((pile.models[i].color * 255.0f).cast<unsigned char>());
            }
            for (const auto& t : pile.models[i].visual.triangles)
              F.push_back(t + Eigen::Vector3i::Constant(base));
          }
          for (const auto& lm : robot.collision.link_meshes(path->back())) {
            const int base = static_cast<int>(V.size());
            for (Eigen::Index c = 0; c < lm.vertices.cols(); ++c) {
              V.push_back(lm.vertices.col(c).cast<float>());
              C.emplace_back(150, 150, 150);
            }
            for (Eigen::Index c = 0; c < lm.triangles.cols(); ++c)
              F.push_back(lm.triangles.col(c) + Eigen::Vector3i::Constant(base));
          }
          pilekit_sim::write_ply(prefix + "_end_" + method + ".ply", V, F, C);
        }
        pj["methods"][method]["success"] = r.success;
        pj["methods"][method]["executed"] = path.has_value();
        if (!r.failure.empty()) pj["methods"][method]["failure"] = r.failure;
        if (path) {  // (a run with no plan never moved: no motion figures, not zeros)
          pj["methods"][method]["translation_sum_m"] = r.translation_sum;
          pj["methods"][method]["max_velocity_sum_mps"] = r.max_velocity_sum;
          pj["methods"][method]["path_length_rad"] = r.path_length;
          pj["methods"][method]["heightmap_changed_percent"] = r.heightmap_changed_percent;
          pj["methods"][method]["heightmap_changed_litres"] = r.heightmap_changed_litres;
        }
        r.executed = path.has_value();
        results[method].push_back(r);
      }
      summary["piles"].push_back(pj);
    }

    // Table and summary.
    // Means over the executed runs only: a run without a plan never moved, and its zeros made a
    // failing method look safer (found by a review).
    std::printf("\n%-12s %8s %8s %14s %16s %12s %12s %10s\n", "method", "success", "executed",
                "translation[m]", "max velocity[m/s]", "path [rad]", "hm changed%", "hm litres");
    for (const std::string& m : methods) {
      const auto& rs = results[m];
      int ok = 0, executed = 0;
      double tr = 0, vel = 0, len = 0, hmc = 0, hml = 0;
      for (const auto& r : rs) {
        ok += r.success;
        if (!r.executed) continue;
        ++executed;
        tr += r.translation_sum;
        vel += r.max_velocity_sum;
        len += r.path_length;
        hmc += r.heightmap_changed_percent;
        hml += r.heightmap_changed_litres;
      }
      const double n = executed;
      if (executed > 0)
        std::printf("%-12s %5d/%-2zu %5d/%-2zu %14.4f %16.4f %12.3f %12.2f %10.3f\n", m.c_str(), ok,
                    rs.size(), executed, rs.size(), tr / n, vel / n, len / n, hmc / n, hml / n);
      else
        std::printf("%-12s %5d/%-2zu %5d/%-2zu %14s %16s %12s %12s %10s\n", m.c_str(), ok,
                    rs.size(), executed, rs.size(), "-", "-", "-", "-", "-");
      const auto mean = [&](double sum) {
        return executed > 0 ? nlohmann::json(sum / n) : nlohmann::json(nullptr);
      };
      summary["methods"][m] = {{"success", ok},
                               {"runs", rs.size()},
                               {"executed", executed},
                               {"mean_translation_sum_m", mean(tr)},
                               {"mean_max_velocity_sum_mps", mean(vel)},
                               {"mean_path_length_rad", mean(len)},
                               {"mean_heightmap_changed_percent", mean(hmc)},
                               {"mean_heightmap_changed_litres", mean(hml)}};
    }
    std::printf("\nwall time per stage (all piles):\n");
    for (const auto& [name, ms] : clock.totals()) {
      std::printf("  %-28s %10.1f ms\n", name.c_str(), ms);
      summary["stage_ms"][name] = ms;
    }
    double mean_decision = 0;
    for (double d : decision_ms) mean_decision += d / decision_ms.size();
    std::printf(
        "perception (fusion, ICC + ICP) + decision (target, grasp, IK, heightmap) per pick, no "
        "physics, no planning: %.1f ms (mean of %zu)\n",
        mean_decision, decision_ms.size());
    summary["decision_ms_mean"] = mean_decision;
    // The scope is everything but physics: with the plan of the method that is executed
    // (simulated sensing, i.e. the Embree renders, and the output-only TSDF mesh stay out).
    if (!decision_ms.empty()) {
      std::printf("  with the extraction plan of one method, per pick:");
      const auto& totals = clock.totals();
      for (const std::string& method : methods) {
        const auto it = totals.find("planning: " + method);
        if (it == totals.end()) continue;
        const double ms = mean_decision + it->second / decision_ms.size();
        std::printf(" %s %.1f ms", method.c_str(), ms);
        summary["decision_and_plan_ms_mean"][method] = ms;
      }
      std::printf("\n");
    }
    summary["not_included"] = {
        "no trained Q-network weights ship with pilekit: the Q-network method runs with "
        "--qnet-weights FILE, or with --qnet-random SEED as a plumbing check only",
        "initial object poses are ground truth plus noise, standing in for a pose estimator",
        "instance masks are rendered ground truth: there is no learned detector"};
    {
      // Dumped before the file is opened (invalid UTF-8 in a path is replaced, not thrown: an
      // empty summary.json was left before), written to a temporary file and renamed.
      const std::string text =
          summary.dump(2, ' ', false, nlohmann::json::error_handler_t::replace) + "\n";
      const std::string path = o.out + "/summary.json", tmp = path + ".tmp";
      std::ofstream js(tmp);
      js << text;
      js.close();
      if (!js) throw std::runtime_error("cannot write '" + tmp + "'");
      std::error_code ec;
      fs::rename(tmp, path, ec);
      if (ec)
        throw std::runtime_error("cannot rename '" + tmp + "' to '" + path + "': " + ec.message());
    }
    std::printf("wrote %s/summary.json\n", o.out.c_str());
    return 0;
  } catch (const MissingData& e) {
    std::cerr << "error: " << e.what() << "\n";
    return kExitMissingData;
  } catch (const std::exception& e) {
    std::cerr << "error: " << e.what() << "\n";
    return 1;
  }
}
