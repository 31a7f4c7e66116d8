// Bullet world for the simulated pick: a table, a pile of objects dropped at random poses and
// simulated until at rest, kinematic bodies (robot links, suction tool) driven along trajectories,
// and suction as a constraint at the contact point.
#pragma once

#include <Eigen/Geometry>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "examples/sim/mesh.hpp"

namespace pilekit_sim {

/// What a pile object is: its render mesh, its collision shape (primitive or convex parts), class.
struct ObjectModel {
  enum class Shape { kBox, kCylinder, kConvexParts };
  std::string name;
  int class_id = 0;  ///< 0..6 (the networks' class one-hot has 7 entries)
  Shape shape = Shape::kBox;
  Eigen::Vector3f half_extents = Eigen::Vector3f::Constant(0.03f);  ///< kBox
  float radius = 0.03f, height = 0.1f;                              ///< kCylinder (along z)
  std::vector<TriMesh> convex_parts;                                ///< kConvexParts
  TriMesh visual;     ///< rendered / fused mesh, object frame
  float mass = 0.2f;  ///< kg
  Eigen::Vector3f color{0.8f, 0.3f, 0.2f};
  /// Bounding-box diagonal of the visual mesh (m): the pitch of its 32^3 grids is diagonal / 32.
  float diagonal() const { return visual.bounds().diagonal().norm(); }
};

/// The built-in procedural models (boxes, cylinders, bowls) used when no YCB folder is given.
std::vector<ObjectModel> procedural_models();
/// The YCB models found in `dir` (each subfolder with textured.obj + textured_vhacd.obj). Throws
/// std::runtime_error naming the folder when none can be read.
std::vector<ObjectModel> ycb_models(const std::string& dir);

/// Pile parameters (KERNEL_SPEC section 7: spawn random pose, simulate until at rest).
struct PileOptions {
  int num_objects = 8;
  Eigen::Vector2d center{0.5, 0.0};  ///< on the table (robot base frame = world)
  double spawn_radius = 0.05;        ///< xy spread of spawn points (m)
  double max_settle_seconds = 6.0;   ///< simulated time budget; a pile that does not settle
                                     ///< within it is regenerated
  double table_half_size = 0.4;      ///< objects that fall off are a failed pile
};

/// One Bullet world (not thread-safe; one per thread).
class World {
 public:
  World();
  ~World();
  World(const World&) = delete;
  World& operator=(const World&) = delete;

  /// Removes every body (table, objects, kinematic bodies) and the suction: an empty world.
  /// Indices and references obtained before (object_model, ...) are invalid afterwards.
  void clear();
  /// Table top at z = 0, centred at `center` (x, y), of the given half size.
  void add_table(const Eigen::Vector2d& center, double half_size);
  /// A dynamic object; returns its index.
  int add_object(const ObjectModel& model, const Eigen::Isometry3d& pose);
  /// A kinematic body (e.g. a robot link) from convex parts; returns its index in the kinematic
  /// list. It pushes objects but is not pushed.
  int add_kinematic(const std::vector<TriMesh>& convex_parts, const Eigen::Isometry3d& pose);
  void set_kinematic_pose(int index, const Eigen::Isometry3d& pose);

  /// Steps the simulation by `seconds` in fixed 1/240 s steps.
  void step(double seconds);
  /// Steps until every object has |v| < lin_tol and |w| < ang_tol for 0.25 s, or `max_seconds`
  /// pass. True when at rest.
  bool settle(double max_seconds, double lin_tol = 0.01, double ang_tol = 0.1);

  int num_objects() const;
  /// Highest point of any object (axis-aligned bounds, m), 0 for none.
  double top_z() const;
  Eigen::Isometry3d object_pose(int i) const;
  Eigen::Vector3d object_linear_velocity(int i) const;
  const ObjectModel& object_model(int i) const;

  /// The first object (not the table, not a kinematic body) on the segment from `from` to `to`:
  /// its index, with the distance of the hit from `from` in `distance`; -1 when none.
  int first_object_hit(const Eigen::Vector3d& from, const Eigen::Vector3d& to,
                       double* distance) const;

  /// Suction: holds object `i` rigidly to kinematic body `k` in their current relative pose; the
  /// held object then has no contacts with the kinematic bodies that exist at this call (the
  /// robot holding it).
  void attach(int i, int k);
  void detach();
  int attached_object() const;  ///< -1 when nothing is held

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// Builds a settled pile in `world` (which must be empty): objects drawn from `models` with `rng`,
/// dropped one after another above the pile centre, then simulated until at rest. Retries with new
/// draws (at most `max_attempts`) when the pile does not settle or an object leaves the table;
/// returns the number of attempts used, or 0 when every attempt failed (the world is then empty).
int build_pile(World& world, const std::vector<ObjectModel>& models, const PileOptions& options,
               std::mt19937& rng, int max_attempts = 5);

}  // namespace pilekit_sim
