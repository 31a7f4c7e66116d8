// Robot collision model: the URDF's collision geometry (meshes loaded with assimp, primitives as
// FCL shapes), posed by a KinematicChain, checked for self-collision and against scene obstacles
// with FCL. Geometry is built once at construction and never mutated by the checks, so the const
// member functions may run concurrently (every FCL call gets its transforms passed in).

#include "pilekit/collision.hpp"

#include <assimp/postprocess.h>
#include <assimp/scene.h>
#include <fcl/fcl.h>

#include <Eigen/SVD>
#include <algorithm>
#include <assimp/Importer.hpp>
#include <cmath>
#include <map>
#include <new>
#include <set>
#include <string>
#include <tuple>
#include <unordered_map>
#include <utility>
#include <vector>

#include "api/src/file_io.hpp"
#include "api/src/mesh_import.hpp"
#include "api/src/urdf_model.hpp"
#include "api/src/validate.hpp"
#include "backends/cpu/parallel_for.hpp"

namespace pilekit {

using detail::fail;
using detail::str;

namespace {

using GeometryPtr = std::shared_ptr<fcl::CollisionGeometryd>;

/// Joint values the checks take (rad or m): finite and within 1e9.
constexpr double kMaxJointValue = 1e9;
/// Vertices and triangles of one collision mesh file, all its nodes' instances together.
constexpr std::size_t kMaxMeshElements = std::size_t{1} << 26;

/// One collision element of a link, rigidly attached to an "anchor" frame that the chain poses.
struct LinkGeometry {
  GeometryPtr geometry;
  int link = 0;    ///< index into Impl::link_names
  int anchor = 0;  ///< 0: chain base (identity), 1..dof: link_poses[anchor - 1], dof + 1: tip
  Transform T_anchor_geometry = Transform::Identity();
};

/// A scene obstacle in the chain's base frame.
struct Obstacle {
  GeometryPtr geometry;
  Transform T_base_obstacle = Transform::Identity();
};

Transform to_transform(const urdf::Pose& p) {
  Transform T = Transform::Identity();
  T.linear() = Eigen::Quaterniond(p.rotation.w, p.rotation.x, p.rotation.y, p.rotation.z)
                   .normalized()
                   .toRotationMatrix();
  T.translation() = Eigen::Vector3d(p.position.x, p.position.y, p.position.z);
  return T;
}

/// The nearest exactly rigid transform (rotation re-orthonormalized by SVD); inputs passed
/// detail::check_rigid, so this only removes rounding noise before FCL sees the transform.
Transform orthonormalized(const Transform& T) {
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(T.linear(), Eigen::ComputeFullU | Eigen::ComputeFullV);
  Transform out = Transform::Identity();
  out.linear() = svd.matrixU() * svd.matrixV().transpose();
  out.translation() = T.translation();
  return out;
}

bool file_exists(const std::string& path) { return detail::readable_regular_file(path); }

std::string parent_dir(const std::string& path) {
  const std::size_t slash = path.find_last_of('/');
  if (slash == std::string::npos) return ".";
  if (slash == 0) return "/";
  return path.substr(0, slash);
}

/// Resolves a URDF mesh filename: absolute paths and file:// URIs as they are, relative paths
/// against the URDF's folder, package://<pkg>/<rest> against the URDF's folder and its ancestors
/// (<dir>/<rest>, then <dir>/<pkg>/<rest>, walking up). Returns the first existing candidate, or
/// the plain guess when none exists (the loader then reports it).
std::string resolve_mesh_path(const std::string& filename, const std::string& urdf_dir) {
  const std::string kFile = "file://", kPackage = "package://";
  if (filename.compare(0, kFile.size(), kFile) == 0) return filename.substr(kFile.size());
  if (filename.compare(0, kPackage.size(), kPackage) == 0) {
    const std::string rest_with_pkg = filename.substr(kPackage.size());
    const std::size_t slash = rest_with_pkg.find('/');
    const std::string rest =
        slash == std::string::npos ? rest_with_pkg : rest_with_pkg.substr(slash + 1);
    std::string dir = urdf_dir;
    for (int depth = 0; depth < 16; ++depth) {
      for (const std::string& cand : {dir + "/" + rest, dir + "/" + rest_with_pkg})
        if (file_exists(cand)) return cand;
      const std::string up = parent_dir(dir);
      if (up == dir || dir == ".") break;
      dir = up;
    }
    return urdf_dir + "/" + rest;
  }
  if (!filename.empty() && filename[0] == '/') return filename;
  return urdf_dir + "/" + filename;
}

void collect_triangles(const aiScene* scene, const aiNode* node, const aiMatrix4x4& parent,
                       const Eigen::Vector3d& scale, std::vector<fcl::Vector3d>& vertices,
                       std::vector<fcl::Triangle>& triangles, const std::string& path) {
  const aiMatrix4x4 T = parent * node->mTransformation;
  for (unsigned m = 0; m < node->mNumMeshes; ++m) {
    const aiMesh* mesh = scene->mMeshes[node->mMeshes[m]];
    // a node tree can instance one mesh many times: the totals are bounded before appending
    // (FCL counts in int)
    if (vertices.size() + mesh->mNumVertices > kMaxMeshElements ||
        triangles.size() + mesh->mNumFaces > kMaxMeshElements)
      fail(ErrorCode::kResourceLimit,
           "collision mesh '" + path + "' has more than 2^26 vertices or triangles");
    const std::size_t first = vertices.size();
    for (unsigned v = 0; v < mesh->mNumVertices; ++v) {
      const aiVector3D p = T * mesh->mVertices[v];
      vertices.emplace_back(p.x * scale.x(), p.y * scale.y(), p.z * scale.z());
    }
    for (unsigned f = 0; f < mesh->mNumFaces; ++f) {
      const aiFace& face = mesh->mFaces[f];
      if (face.mNumIndices != 3) continue;  // points and lines carry no volume
      triangles.emplace_back(first + face.mIndices[0], first + face.mIndices[1],
                             first + face.mIndices[2]);
    }
  }
  for (unsigned c = 0; c < node->mNumChildren; ++c)
    collect_triangles(scene, node->mChildren[c], T, scale, vertices, triangles, path);
}

/// An OBBRSS BVH over the triangles, with its local AABB (used for the bounding-sphere cull).
GeometryPtr make_bvh(const std::vector<fcl::Vector3d>& vertices,
                     const std::vector<fcl::Triangle>& triangles, const std::string& what) {
  auto bvh = std::make_shared<fcl::BVHModel<fcl::OBBRSSd>>();
  if (bvh->beginModel(static_cast<int>(triangles.size()), static_cast<int>(vertices.size())) !=
          fcl::BVH_OK ||
      bvh->addSubModel(vertices, triangles) != fcl::BVH_OK || bvh->endModel() != fcl::BVH_OK)
    fail(ErrorCode::kBackendError, "FCL could not build the BVH of " + what);
  bvh->computeLocalAABB();
  return bvh;
}

GeometryPtr load_mesh(const std::string& path, const Eigen::Vector3d& scale) {
  if (!file_exists(path)) fail(ErrorCode::kIoError, "cannot open collision mesh '" + path + "'");
  Assimp::Importer importer;
  const aiScene* scene = detail::import_mesh_file(importer, path);
  if (scene == nullptr || scene->mRootNode == nullptr)
    fail(ErrorCode::kParseError,  // the file exists (checked above): its contents are bad
         "cannot load collision mesh '" + path + "': " + std::string(importer.GetErrorString()));
  std::vector<fcl::Vector3d> vertices;
  std::vector<fcl::Triangle> triangles;
  collect_triangles(scene, scene->mRootNode, aiMatrix4x4(), scale, vertices, triangles, path);
  if (triangles.empty())
    fail(ErrorCode::kParseError, "collision mesh '" + path + "' has no triangles");
  for (const fcl::Vector3d& v : vertices)
    if (!(v.allFinite() && v.cwiseAbs().maxCoeff() <= detail::kMaxPositionMetres))
      fail(ErrorCode::kParseError,
           "collision mesh '" + path + "' has a non-finite vertex or one beyond 1e9 m");
  return make_bvh(vertices, triangles, "mesh '" + path + "'");
}

void check_positive_dim(double v, const std::string& what) {
  if (!(std::isfinite(v) && v > 0 && v <= detail::kMaxPositionMetres))
    fail(ErrorCode::kParseError, what + " must be in (0, 1e9] m, got " + str(v));
}

/// A URDF pose or held joint value the checks can use: finite and within 1e9 (m or rad).
void check_urdf_value(double v, const std::string& what) {
  if (!(std::isfinite(v) && std::fabs(v) <= detail::kMaxPositionMetres))
    fail(ErrorCode::kParseError, what + " must be finite and within 1e9, got " + str(v));
}

/// Motion of a joint outside the chain, held at its lower limit (0 when it has none, e.g.
/// continuous joints). Mimic joints are held the same way.
Transform held_joint_motion(const urdf::Joint& j) {
  Transform M = Transform::Identity();
  if (j.type != urdf::Joint::REVOLUTE && j.type != urdf::Joint::CONTINUOUS &&
      j.type != urdf::Joint::PRISMATIC)
    return M;  // fixed; floating / planar at their zero pose
  const double value = (j.type != urdf::Joint::CONTINUOUS && j.limits) ? j.limits->lower : 0.0;
  Eigen::Vector3d axis(j.axis.x, j.axis.y, j.axis.z);
  if (!(axis.norm() > 0) || value == 0.0) return M;
  axis.normalize();
  if (j.type == urdf::Joint::PRISMATIC) {
    // (a revolute joint's angle may be anything finite; a held slide moves its links that far)
    check_urdf_value(value, "the lower limit of held prismatic joint '" + j.name + "'");
    M.translation() = value * axis;
  } else
    M.linear() = Eigen::AngleAxisd(value, axis).toRotationMatrix();
  return M;
}

/// True when the bounding spheres of two posed geometries overlap (a conservative cull).
inline bool spheres_overlap(const fcl::CollisionGeometryd& a, const Transform& Ta,
                            const fcl::CollisionGeometryd& b, const Transform& Tb) {
  const double r = a.aabb_radius + b.aabb_radius;
  // written so that a NaN distance keeps the pair (conservative: joint values, URDF and scene
  // sizes and positions are bounded by 1e9, so it should not arise)
  return !(((Ta * a.aabb_center) - (Tb * b.aabb_center)).squaredNorm() > r * r);
}

inline bool intersects(const fcl::CollisionGeometryd& a, const Transform& Ta,
                       const fcl::CollisionGeometryd& b, const Transform& Tb) {
  if (!spheres_overlap(a, Ta, b, Tb)) return false;
  fcl::CollisionRequestd request;  // one contact, no contact details: a yes/no query
  fcl::CollisionResultd result;
  return fcl::collide(&a, Ta, &b, Tb, request, result) > 0;
}

}  // namespace

struct RobotCollisionModel::Impl {
  KinematicChain chain;
  std::vector<std::string> link_names;       ///< links with geometry, in model order
  std::vector<std::vector<int>> link_geoms;  ///< per link: indices into geoms
  std::vector<LinkGeometry> geoms;
  std::vector<std::pair<int, int>> pairs;  ///< checked self pairs (i < j), sorted
  std::vector<Obstacle> scene;

  explicit Impl(KinematicChain c) : chain(std::move(c)) {}

  void check_q(const Eigen::VectorXd& q) const {
    if (q.size() != chain.dof())
      fail(ErrorCode::kShapeMismatch,
           "q has " + str(q.size()) + " values for a chain of " + str(chain.dof()) + " joints");
    if (!q.allFinite()) fail(ErrorCode::kInvalidArgument, "q has a non-finite value");
    // prismatic values of 1e300 made link positions inf, and inf - inf a NaN distance
    if (q.size() > 0 && !(q.cwiseAbs().maxCoeff() <= kMaxJointValue))
      fail(ErrorCode::kInvalidArgument, "q has a value beyond 1e9 (rad or m)");
  }

  /// T_base_geometry of every geometry at q (q already validated).
  std::vector<Transform> geometry_poses(const Eigen::VectorXd& q) const {
    const std::vector<Transform> poses = chain.link_poses(q);
    std::vector<Transform> out(geoms.size());
    for (std::size_t g = 0; g < geoms.size(); ++g) {
      const int a = geoms[g].anchor;
      out[g] = a == 0 ? geoms[g].T_anchor_geometry : poses[a - 1] * geoms[g].T_anchor_geometry;
    }
    return out;
  }

  bool links_intersect(int la, int lb, const std::vector<Transform>& P) const {
    for (int ga : link_geoms[la])
      for (int gb : link_geoms[lb])
        if (intersects(*geoms[ga].geometry, P[ga], *geoms[gb].geometry, P[gb])) return true;
    return false;
  }

  bool link_hits_obstacle(int l, const Obstacle& o, const std::vector<Transform>& P) const {
    for (int g : link_geoms[l])
      if (intersects(*geoms[g].geometry, P[g], *o.geometry, o.T_base_obstacle)) return true;
    return false;
  }

  /// Self pairs of `candidates` that intersect at poses P; stops at the first when `all` is false.
  std::vector<std::pair<int, int>> self_hits(const std::vector<std::pair<int, int>>& candidates,
                                             const std::vector<Transform>& P, bool all) const {
    std::vector<std::pair<int, int>> hits;
    for (const auto& p : candidates) {
      if (links_intersect(p.first, p.second, P)) {
        hits.push_back(p);
        if (!all) break;
      }
    }
    return hits;
  }

  bool scene_hit(const std::vector<Transform>& P) const {
    for (const Obstacle& o : scene)
      for (int l = 0; l < static_cast<int>(link_names.size()); ++l)
        if (link_hits_obstacle(l, o, P)) return true;
    return false;
  }

  bool in_collision(const Eigen::VectorXd& q, bool self, bool with_scene) const {
    if (!(self && !pairs.empty()) && !(with_scene && !scene.empty())) return false;
    const std::vector<Transform> P = geometry_poses(q);
    if (self && !self_hits(pairs, P, false).empty()) return true;
    return with_scene && scene_hit(P);
  }

  int link_index(const std::string& name) const {
    for (int i = 0; i < static_cast<int>(link_names.size()); ++i)
      if (link_names[i] == name) return i;
    return -1;
  }

  void add_obstacle(GeometryPtr geometry, const Transform& T) {
    scene.push_back(Obstacle{std::move(geometry), orthonormalized(T)});
  }
};

RobotCollisionModel::RobotCollisionModel(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
RobotCollisionModel::RobotCollisionModel(RobotCollisionModel&&) noexcept = default;
RobotCollisionModel& RobotCollisionModel::operator=(RobotCollisionModel&&) noexcept = default;
RobotCollisionModel::~RobotCollisionModel() = default;

namespace {

/// The Impl of a model, or kInvalidArgument for a moved-from one.
template <typename P>
auto& checked(const P& impl) {
  if (!impl) fail(ErrorCode::kInvalidArgument, "RobotCollisionModel was moved from");
  return *impl;
}

}  // namespace

RobotCollisionModel RobotCollisionModel::from_urdf_file(const std::string& urdf_path,
                                                        const KinematicChain& chain) {
  return detail::out_of_memory_as_error("RobotCollisionModel::from_urdf_file", [&] {
    if (!file_exists(urdf_path))
      fail(ErrorCode::kIoError, "cannot open URDF file '" + urdf_path + "'");
    // owned so that a model with a link loop is freed too
    const detail::UrdfModel model =
        detail::UrdfModel::parse(urdf_path, true, "URDF '" + urdf_path + "'");
    const std::string robot =
        "' is not a link of robot '" + model->getName() + "' (" + urdf_path + ")";
    if (!model->getLink(chain.base_link()))
      fail(ErrorCode::kInvalidArgument, "the chain's base link '" + chain.base_link() + robot);
    if (!model->getLink(chain.tip_link()))
      fail(ErrorCode::kInvalidArgument, "the chain's tip link '" + chain.tip_link() + robot);
    for (const ChainJoint& j : chain.joints())
      if (!model->getLink(j.child_link))
        fail(ErrorCode::kInvalidArgument, "the chain's link '" + j.child_link + robot);

    auto impl = std::make_unique<Impl>(chain);
    const int dof = chain.dof();

    // Anchors: links whose pose the chain gives (base, each joint's child, tip).
    std::vector<std::string> anchor_links = {chain.base_link()};
    for (const ChainJoint& j : chain.joints()) anchor_links.push_back(j.child_link);
    anchor_links.push_back(chain.tip_link());
    std::unordered_map<std::string, int> anchor_of;
    for (int a = 0; a < static_cast<int>(anchor_links.size()); ++a)
      anchor_of.emplace(anchor_links[a], a);  // first wins (tip == last child: same pose)

    // Every link below an anchor that is reached without passing another anchor is attached to it
    // by joints outside the chain (fixed ones, or moving ones held at their lower limit).
    const std::string urdf_dir = parent_dir(urdf_path);
    std::map<std::tuple<std::string, double, double, double>, GeometryPtr> mesh_cache;
    std::set<std::string> visited;
    struct Pending {
      urdf::LinkConstSharedPtr link;
      Transform T_anchor_link;
    };
    for (int a = 0; a < static_cast<int>(anchor_links.size()); ++a) {
      if (anchor_of.at(anchor_links[a]) != a) continue;
      std::vector<Pending> stack = {{model->getLink(anchor_links[a]), Transform::Identity()}};
      while (!stack.empty()) {
        const Pending cur = stack.back();
        stack.pop_back();
        const urdf::Link& link = *cur.link;
        if (!visited.insert(link.name).second) continue;
        std::vector<urdf::CollisionSharedPtr> collisions = link.collision_array;
        if (collisions.empty() && link.collision) collisions.push_back(link.collision);
        int link_index = -1;
        for (const urdf::CollisionSharedPtr& c : collisions) {
          if (!c || !c->geometry) continue;
          const std::string what = "collision geometry of link '" + link.name + "'";
          GeometryPtr geometry;
          switch (c->geometry->type) {
            case urdf::Geometry::MESH: {
              const auto& mesh = static_cast<const urdf::Mesh&>(*c->geometry);
              const Eigen::Vector3d scale(mesh.scale.x, mesh.scale.y, mesh.scale.z);
              for (int k = 0; k < 3; ++k)
                if (!(std::isfinite(scale[k]) && scale[k] != 0))
                  fail(ErrorCode::kParseError, "mesh scale of " + what +
                                                   " must be finite and "
                                                   "non-zero, got " +
                                                   str(scale[k]));
              const std::string path = resolve_mesh_path(mesh.filename, urdf_dir);
              GeometryPtr& cached =
                  mesh_cache[std::make_tuple(path, scale.x(), scale.y(), scale.z())];
              if (!cached) cached = load_mesh(path, scale);
              geometry = cached;
              break;
            }
            case urdf::Geometry::BOX: {
              const auto& box = static_cast<const urdf::Box&>(*c->geometry);
              check_positive_dim(box.dim.x, "box size x of " + what);
              check_positive_dim(box.dim.y, "box size y of " + what);
              check_positive_dim(box.dim.z, "box size z of " + what);
              geometry = std::make_shared<fcl::Boxd>(box.dim.x, box.dim.y, box.dim.z);
              break;
            }
            case urdf::Geometry::CYLINDER: {
              const auto& cyl = static_cast<const urdf::Cylinder&>(*c->geometry);
              check_positive_dim(cyl.radius, "cylinder radius of " + what);
              check_positive_dim(cyl.length, "cylinder length of " + what);
              geometry = std::make_shared<fcl::Cylinderd>(cyl.radius, cyl.length);
              break;
            }
            case urdf::Geometry::SPHERE: {
              const auto& sphere = static_cast<const urdf::Sphere&>(*c->geometry);
              check_positive_dim(sphere.radius, "sphere radius of " + what);
              geometry = std::make_shared<fcl::Sphered>(sphere.radius);
              break;
            }
            default:
              fail(ErrorCode::kParseError, what + " has an unknown type");
          }
          geometry->computeLocalAABB();
          const urdf::Vector3& cp = c->origin.position;
          check_urdf_value(cp.x, "collision origin x of " + what);
          check_urdf_value(cp.y, "collision origin y of " + what);
          check_urdf_value(cp.z, "collision origin z of " + what);
          if (link_index < 0) {
            link_index = static_cast<int>(impl->link_names.size());
            impl->link_names.push_back(link.name);
            impl->link_geoms.emplace_back();
          }
          impl->link_geoms[link_index].push_back(static_cast<int>(impl->geoms.size()));
          impl->geoms.push_back(
              LinkGeometry{geometry, link_index, a, cur.T_anchor_link * to_transform(c->origin)});
        }
        // Children in reverse so that the stack visits them in the URDF's order.
        for (auto it = link.child_joints.rbegin(); it != link.child_joints.rend(); ++it) {
          const urdf::Joint& j = **it;
          if (anchor_of.count(j.child_link_name)) continue;  // posed by the chain itself
          const urdf::LinkConstSharedPtr child = model->getLink(j.child_link_name);
          if (!child) continue;
          const urdf::Vector3& jp = j.parent_to_joint_origin_transform.position;
          check_urdf_value(jp.x, "origin x of held joint '" + j.name + "'");
          check_urdf_value(jp.y, "origin y of held joint '" + j.name + "'");
          check_urdf_value(jp.z, "origin z of held joint '" + j.name + "'");
          stack.push_back(
              {child, cur.T_anchor_link * to_transform(j.parent_to_joint_origin_transform) *
                          held_joint_motion(j)});
        }
      }
    }

    // Adjacent pairs: parent and child in the URDF tree, where links without collision geometry
    // are seen through (as MoveIt's setup assistant does): two links with geometry are adjacent
    // when the tree path between them passes only through links without geometry. For the Panda,
    // panda_link7 and panda_hand are adjacent through the geometry-less panda_link8.
    const int n = static_cast<int>(impl->link_names.size());
    std::set<std::pair<int, int>> adjacent;
    {
      auto has_geometry = [&](const urdf::Link& l) {
        return !l.collision_array.empty() || static_cast<bool>(l.collision);
      };
      for (int i = 0; i < n; ++i) {
        std::vector<urdf::LinkConstSharedPtr> frontier = {model->getLink(impl->link_names[i])};
        std::set<std::string> seen = {impl->link_names[i]};
        while (!frontier.empty()) {
          const urdf::LinkConstSharedPtr l = frontier.back();
          frontier.pop_back();
          std::vector<urdf::LinkConstSharedPtr> neighbours;
          if (l->getParent()) neighbours.push_back(l->getParent());
          for (const urdf::LinkSharedPtr& c : l->child_links) neighbours.push_back(c);
          for (const urdf::LinkConstSharedPtr& nb : neighbours) {
            if (!seen.insert(nb->name).second) continue;
            if (has_geometry(*nb)) {
              const int k = impl->link_index(nb->name);
              if (k >= 0) adjacent.emplace(std::min(i, k), std::max(i, k));
            } else {
              frontier.push_back(nb);
            }
          }
        }
      }
    }
    std::vector<std::pair<int, int>> candidates;
    for (int i = 0; i < n; ++i)
      for (int k = i + 1; k < n; ++k)
        if (!adjacent.count({i, k})) candidates.emplace_back(i, k);

    // Default disabled pairs (like MoveIt's "Default" reason): the coarse hulls of some
    // non-adjacent links touch in ordinary poses, so every candidate pair that intersects BOTH at
    // the chain's mid-limits configuration AND at the zero configuration clamped into the limits is
    // never checked. Pairs rigidly attached to each other (e.g. the two fingers) intersect either
    // always or never, so this also drops those that always do.
    const Eigen::VectorXd mid = chain.mid_limits();
    const Eigen::VectorXd zero =
        Eigen::VectorXd::Zero(dof).cwiseMax(chain.lower()).cwiseMin(chain.upper());
    const auto at_mid = impl->self_hits(candidates, impl->geometry_poses(mid), true);
    const auto at_zero = impl->self_hits(candidates, impl->geometry_poses(zero), true);
    const std::set<std::pair<int, int>> zero_set(at_zero.begin(), at_zero.end());
    std::set<std::pair<int, int>> disabled;
    for (const auto& p : at_mid)
      if (zero_set.count(p)) disabled.insert(p);
    for (const auto& p : candidates)
      if (!disabled.count(p)) impl->pairs.push_back(p);
    return RobotCollisionModel(std::move(impl));
  });
}

void RobotCollisionModel::add_box(const Transform& T_base_box, const Eigen::Vector3d& size) {
  return detail::out_of_memory_as_error("RobotCollisionModel::add_box", [&] {
    Impl& m = checked(impl_);
    detail::check_rigid(T_base_box, "T_base_box");
    for (int k = 0; k < 3; ++k)
      if (!(std::isfinite(size[k]) && size[k] > 0 && size[k] <= detail::kMaxPositionMetres))
        fail(ErrorCode::kInvalidArgument,
             "box size[" + str(k) + "] must be in (0, 1e9] m, got " + str(size[k]));
    GeometryPtr box = std::make_shared<fcl::Boxd>(size.x(), size.y(), size.z());
    box->computeLocalAABB();
    m.add_obstacle(std::move(box), T_base_box);
  });
}

void RobotCollisionModel::add_mesh(const Eigen::Matrix3Xd& vertices,
                                   const Eigen::Matrix3Xi& triangles,
                                   const Transform& T_base_mesh) {
  return detail::out_of_memory_as_error("RobotCollisionModel::add_mesh", [&] {
    Impl& m = checked(impl_);
    if (vertices.cols() < 3)
      fail(ErrorCode::kInvalidArgument,
           "vertices has " + str(vertices.cols()) + " columns (a mesh needs >= 3 vertices)");
    if (triangles.cols() < 1)
      fail(ErrorCode::kInvalidArgument, "triangles has no columns (a mesh needs >= 1 triangle)");
    if (!vertices.allFinite()) fail(ErrorCode::kInvalidArgument, "vertices has a non-finite value");
    if (!(vertices.cwiseAbs().maxCoeff() <= detail::kMaxPositionMetres))
      fail(ErrorCode::kInvalidArgument, "vertices has a coordinate beyond 1e9 m");
    const int lo = triangles.minCoeff(), hi = triangles.maxCoeff();
    if (lo < 0 || hi >= vertices.cols())
      fail(ErrorCode::kInvalidArgument, "triangles has an index outside [0, " +
                                            str(vertices.cols() - 1) +
                                            "]: " + str(lo < 0 ? lo : hi));
    detail::check_rigid(T_base_mesh, "T_base_mesh");
    std::vector<fcl::Vector3d> v(vertices.cols());
    for (Eigen::Index i = 0; i < vertices.cols(); ++i) v[i] = vertices.col(i);
    std::vector<fcl::Triangle> t;
    t.reserve(triangles.cols());
    for (Eigen::Index i = 0; i < triangles.cols(); ++i)
      t.emplace_back(triangles(0, i), triangles(1, i), triangles(2, i));
    m.add_obstacle(make_bvh(v, t, "an obstacle mesh"), T_base_mesh);
  });
}

void RobotCollisionModel::clear_scene() { checked(impl_).scene.clear(); }

int RobotCollisionModel::scene_size() const {
  return static_cast<int>(checked(impl_).scene.size());
}

void RobotCollisionModel::disable_pair(const std::string& link_a, const std::string& link_b) {
  return detail::out_of_memory_as_error("RobotCollisionModel::disable_pair", [&] {
    Impl& m = checked(impl_);
    const int a = m.link_index(link_a), b = m.link_index(link_b);
    if (a < 0)
      fail(ErrorCode::kInvalidArgument, "link_a '" + link_a + "' has no collision geometry");
    if (b < 0)
      fail(ErrorCode::kInvalidArgument, "link_b '" + link_b + "' has no collision geometry");
    if (a == b) fail(ErrorCode::kInvalidArgument, "link_a and link_b are both '" + link_a + "'");
    const std::pair<int, int> p(std::min(a, b), std::max(a, b));
    m.pairs.erase(std::remove(m.pairs.begin(), m.pairs.end(), p), m.pairs.end());
  });
}

std::vector<std::string> RobotCollisionModel::links() const { return checked(impl_).link_names; }

std::vector<std::pair<std::string, std::string>> RobotCollisionModel::checked_pairs() const {
  return detail::out_of_memory_as_error("RobotCollisionModel::checked_pairs", [&] {
    const Impl& m = checked(impl_);
    std::vector<std::pair<std::string, std::string>> out;
    for (const auto& p : m.pairs) out.emplace_back(m.link_names[p.first], m.link_names[p.second]);
    return out;
  });
}

bool RobotCollisionModel::self_collision(const Eigen::VectorXd& q) const {
  return detail::out_of_memory_as_error("RobotCollisionModel::self_collision", [&] {
    const Impl& m = checked(impl_);
    m.check_q(q);
    return m.in_collision(q, true, false);
  });
}

bool RobotCollisionModel::scene_collision(const Eigen::VectorXd& q) const {
  return detail::out_of_memory_as_error("RobotCollisionModel::scene_collision", [&] {
    const Impl& m = checked(impl_);
    m.check_q(q);
    return m.in_collision(q, false, true);
  });
}

std::vector<std::pair<std::string, std::string>> RobotCollisionModel::colliding_pairs(
    const Eigen::VectorXd& q) const {
  return detail::out_of_memory_as_error("RobotCollisionModel::colliding_pairs", [&] {
    const Impl& m = checked(impl_);
    m.check_q(q);
    const std::vector<Transform> P = m.geometry_poses(q);
    std::vector<std::pair<std::string, std::string>> out;
    for (const auto& p : m.self_hits(m.pairs, P, true))
      out.emplace_back(m.link_names[p.first], m.link_names[p.second]);
    for (int l = 0; l < static_cast<int>(m.link_names.size()); ++l)
      for (int o = 0; o < static_cast<int>(m.scene.size()); ++o)
        if (m.link_hits_obstacle(l, m.scene[o], P))
          out.emplace_back(m.link_names[l], "scene:" + str(o));
    return out;
  });
}

namespace {
/// Geometries link_meshes returns as meshes (FCL meshes and boxes; spheres and cylinders not).
bool has_link_mesh(const fcl::CollisionGeometryd* geom) {
  return dynamic_cast<const fcl::BVHModel<fcl::OBBRSSd>*>(geom) != nullptr ||
         dynamic_cast<const fcl::Boxd*>(geom) != nullptr;
}
}  // namespace

std::vector<Transform> RobotCollisionModel::link_mesh_poses(const Eigen::VectorXd& q) const {
  return detail::out_of_memory_as_error("RobotCollisionModel::link_mesh_poses", [&] {
    const Impl& m = checked(impl_);
    m.check_q(q);
    const std::vector<Transform> P = m.geometry_poses(q);
    std::vector<Transform> out;
    for (std::size_t g = 0; g < m.geoms.size(); ++g)
      if (has_link_mesh(m.geoms[g].geometry.get())) out.push_back(P[g]);
    return out;
  });
}

std::vector<RobotCollisionModel::LinkMesh> RobotCollisionModel::link_meshes(
    const Eigen::VectorXd& q) const {
  return detail::out_of_memory_as_error("RobotCollisionModel::link_meshes", [&] {
    const Impl& m = checked(impl_);
    m.check_q(q);
    const std::vector<Transform> P = m.geometry_poses(q);
    std::vector<LinkMesh> out;
    for (std::size_t g = 0; g < m.geoms.size(); ++g) {
      const fcl::CollisionGeometryd* geom = m.geoms[g].geometry.get();
      std::vector<Eigen::Vector3d> v;
      std::vector<Eigen::Vector3i> f;
      if (const auto* bvh = dynamic_cast<const fcl::BVHModel<fcl::OBBRSSd>*>(geom)) {
        for (int i = 0; i < bvh->num_vertices; ++i) v.push_back(bvh->vertices[i]);
        for (int i = 0; i < bvh->num_tris; ++i) {
          const fcl::Triangle& t = bvh->tri_indices[i];
          f.emplace_back(int(t[0]), int(t[1]), int(t[2]));
        }
      } else if (const auto* box = dynamic_cast<const fcl::Boxd*>(geom)) {
        for (int c = 0; c < 8; ++c)
          v.emplace_back((c & 1 ? 0.5 : -0.5) * box->side[0], (c & 2 ? 0.5 : -0.5) * box->side[1],
                         (c & 4 ? 0.5 : -0.5) * box->side[2]);
        // two triangles per face, wound outwards
        // (they were wound inwards before; found by a review)
        const int faces[6][4] = {{0, 4, 6, 2}, {1, 3, 7, 5}, {0, 1, 5, 4},
                                 {2, 6, 7, 3}, {0, 2, 3, 1}, {4, 5, 7, 6}};
        for (const auto& q4 : faces) {
          f.emplace_back(q4[0], q4[1], q4[2]);
          f.emplace_back(q4[0], q4[2], q4[3]);
        }
      } else {
        continue;
      }
      LinkMesh lm;
      lm.link = m.link_names[m.geoms[g].link];
      lm.pose = P[g];
      lm.vertices.resize(3, static_cast<Eigen::Index>(v.size()));
      for (std::size_t i = 0; i < v.size(); ++i) lm.vertices.col(i) = P[g] * v[i];
      lm.triangles.resize(3, static_cast<Eigen::Index>(f.size()));
      for (std::size_t i = 0; i < f.size(); ++i) lm.triangles.col(i) = f[i];
      out.push_back(std::move(lm));
    }
    return out;
  });
}

std::vector<std::uint8_t> RobotCollisionModel::check(const Eigen::MatrixXd& qs, bool self,
                                                     bool scene) const {
  return detail::out_of_memory_as_error("RobotCollisionModel::check", [&] {
    const Impl& m = checked(impl_);
    if (qs.rows() != m.chain.dof())
      fail(ErrorCode::kShapeMismatch,
           "qs has " + str(qs.rows()) + " rows for a chain of " + str(m.chain.dof()) + " joints");
    if (!qs.allFinite()) fail(ErrorCode::kInvalidArgument, "qs has a non-finite value");
    if (qs.size() > 0 && !(qs.cwiseAbs().maxCoeff() <= kMaxJointValue))
      fail(ErrorCode::kInvalidArgument, "qs has a value beyond 1e9 (rad or m)");
    std::vector<std::uint8_t> out(static_cast<std::size_t>(qs.cols()), 0);
    cpu::parallel_for(
        qs.cols(), [&](std::int64_t b) { out[b] = m.in_collision(qs.col(b), self, scene) ? 1 : 0; },
        8);
    return out;
  });
}

}  // namespace pilekit
