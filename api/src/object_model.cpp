// Model points from meshes (solid voxelization by ray parity + exact signed distance), rigid ICP
// against observed points, and pose metrics (ADD, ADD-S, AUC). Host code; threads via the CPU
// backend's parallel_for.

#include <assimp/postprocess.h>
#include <assimp/scene.h>

#include <Eigen/Dense>
#include <Eigen/Geometry>
#include <algorithm>
#include <assimp/Importer.hpp>
#include <cctype>
#include <cmath>
#include <limits>

#include "api/src/file_io.hpp"
#include "api/src/mesh_import.hpp"
#include "api/src/point_grid.hpp"
#include "api/src/validate.hpp"
#include "backends/cpu/parallel_for.hpp"
#include "pilekit/pose_refinement.hpp"

namespace pilekit {

using detail::fail;
using detail::str;

namespace {

using Vec3 = Eigen::Vector3d;

// Closest point of triangle abc to p (Ericson, Real-Time Collision Detection, 5.1.5), returns the
// squared distance.
double point_triangle_d2(const Vec3& p, const Vec3& a, const Vec3& b, const Vec3& c) {
  const Vec3 ab = b - a, ac = c - a, ap = p - a;
  const double d1 = ab.dot(ap), d2 = ac.dot(ap);
  if (d1 <= 0 && d2 <= 0) return ap.squaredNorm();
  const Vec3 bp = p - b;
  const double d3 = ab.dot(bp), d4 = ac.dot(bp);
  if (d3 >= 0 && d4 <= d3) return bp.squaredNorm();
  const double vc = d1 * d4 - d3 * d2;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) {
    const double v = d1 / (d1 - d3);
    return (p - (a + v * ab)).squaredNorm();
  }
  const Vec3 cp = p - c;
  const double d5 = ab.dot(cp), d6 = ac.dot(cp);
  if (d6 >= 0 && d5 <= d6) return cp.squaredNorm();
  const double vb = d5 * d2 - d1 * d6;
  if (vb <= 0 && d2 >= 0 && d6 <= 0) {
    const double w = d2 / (d2 - d6);
    return (p - (a + w * ac)).squaredNorm();
  }
  const double va = d3 * d6 - d5 * d4;
  if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
    const double w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
    return (p - (b + w * (c - b))).squaredNorm();
  }
  const double denom = 1.0 / (va + vb + vc);
  const double v = vb * denom, w = vc * denom;
  return (p - (a + ab * v + ac * w)).squaredNorm();
}

// At most 2^26 vertices and triangles per imported mesh (as collision meshes): a node tree can
// instance one mesh many times, and a small file then held billions (std::bad_alloc, or int32
// indices past 2^31; found by a review). count_instances bounds the totals before collect.
constexpr std::size_t kMaxMeshElements = std::size_t{1} << 26;

// Vertices and faces of every mesh instance under `node` (saturating at 2^62: a tree of shared
// subtrees is counted per path, as collect appends).
void count_instances(const aiScene* scene, const aiNode* node, std::size_t* nv, std::size_t* nf) {
  constexpr std::size_t kCap = std::size_t{1} << 62;
  for (unsigned i = 0; i < node->mNumMeshes && *nv < kCap && *nf < kCap; ++i) {
    const aiMesh* m = scene->mMeshes[node->mMeshes[i]];
    *nv += m->mNumVertices;
    *nf += m->mNumFaces;
  }
  for (unsigned i = 0; i < node->mNumChildren && *nv < kCap && *nf < kCap; ++i)
    count_instances(scene, node->mChildren[i], nv, nf);
}

void collect(const aiScene* scene, const aiNode* node, const aiMatrix4x4& parent,
             std::vector<float>& v, std::vector<std::int32_t>& f) {
  const aiMatrix4x4 T = parent * node->mTransformation;
  for (unsigned i = 0; i < node->mNumMeshes; ++i) {
    const aiMesh* m = scene->mMeshes[node->mMeshes[i]];
    const std::int32_t base = static_cast<std::int32_t>(v.size() / 3);
    for (unsigned k = 0; k < m->mNumVertices; ++k) {
      const aiVector3D p = T * m->mVertices[k];
      v.insert(v.end(), {p.x, p.y, p.z});
    }
    for (unsigned k = 0; k < m->mNumFaces; ++k) {
      const aiFace& face = m->mFaces[k];
      if (face.mNumIndices != 3) continue;
      for (int j = 0; j < 3; ++j) f.push_back(base + static_cast<std::int32_t>(face.mIndices[j]));
    }
  }
  for (unsigned i = 0; i < node->mNumChildren; ++i) collect(scene, node->mChildren[i], T, v, f);
}

Eigen::Matrix3d rot(const Eigen::Vector4d& q) {
  return Eigen::Quaterniond(q[3], q[0], q[1], q[2]).normalized().toRotationMatrix();
}

void check_quat(const Eigen::Vector4d& q, const Eigen::Vector3d& t, const std::string& name) {
  // (a norm beyond 1e12 is refused too: one past ~1e154 overflows to inf, and the normalised
  // quaternion would then be all zeros, i.e. the identity)
  const double n = q.norm();
  if (!q.allFinite() || !(n > 1e-12) || !(n < 1e12))
    fail(ErrorCode::kInvalidArgument,
         name + " quaternion must be finite with norm in (1e-12, 1e12), got norm " + str(n));
  if (!t.allFinite()) fail(ErrorCode::kInvalidArgument, name + " translation must be finite");
  // (finite translations near 1e308 made pose_add return inf; found by a review)
  if (t.cwiseAbs().maxCoeff() > detail::kMaxPositionMetres)
    fail(ErrorCode::kInvalidArgument, name + " translation is larger than 1e9 m");
}

std::vector<Vec3> to_vec3(PointsView<const float> p, const std::string& name) {
  // the nearest-neighbour grid indexes points with 32 bits; 2^26 points is 1.5 GiB as doubles
  if (p.shape[0] > (std::int64_t(1) << 26))
    fail(ErrorCode::kResourceLimit, name + " has " + str(p.shape[0]) + " points (limit 2^26)");
  detail::check_view(p, name);
  detail::check_device(p, Device::cpu(), name);
  if (p.shape[1] != 3) fail(ErrorCode::kShapeMismatch, name + " must be n x 3");
  std::vector<Vec3> out(p.shape[0]);
  for (std::int64_t i = 0; i < p.shape[0]; ++i) {
    for (int a = 0; a < 3; ++a) out[i][a] = p.data[i * p.strides[0] + a * p.strides[1]];
    if (!out[i].allFinite())
      fail(ErrorCode::kInvalidArgument, name + " has a non-finite point at " + str(i));
  }
  return out;
}

}  // namespace

namespace {

constexpr std::size_t kMaxModelPoints = std::size_t{1} << 28;

ModelPoints solid_model_points(const std::vector<float>& vertices,
                               const std::vector<std::int32_t>& triangles, double pitch);

}  // namespace

ModelPoints model_points_from_triangles(const std::vector<float>& vertices,
                                        const std::vector<std::int32_t>& triangles, double pitch) {
  try {
    return solid_model_points(vertices, triangles, pitch);
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory,
         "model_points_from_triangles: out of memory voxelizing the mesh at pitch " + str(pitch) +
             "; use a coarser pitch");
  }
}

namespace {

ModelPoints solid_model_points(const std::vector<float>& vertices,
                               const std::vector<std::int32_t>& triangles, double pitch) {
  detail::check_positive(pitch, "pitch");
  if (vertices.empty() || vertices.size() % 3 != 0)
    fail(ErrorCode::kInvalidArgument, "vertices must be a non-empty multiple of 3 floats");
  if (triangles.empty() || triangles.size() % 3 != 0)
    fail(ErrorCode::kInvalidArgument, "triangles must be a non-empty multiple of 3 indices");
  const std::int64_t nvert = static_cast<std::int64_t>(vertices.size() / 3);
  for (float x : vertices)
    if (!std::isfinite(x)) fail(ErrorCode::kInvalidArgument, "vertices has a non-finite value");
  for (std::int32_t i : triangles)
    if (i < 0 || i >= nvert)
      fail(ErrorCode::kInvalidArgument, "triangles has index " + str(i) + " out of range");
  std::vector<Vec3> V(nvert);
  for (std::int64_t i = 0; i < nvert; ++i)
    V[i] = Vec3(vertices[3 * i], vertices[3 * i + 1], vertices[3 * i + 2]);
  Vec3 lo = V[0], hi = V[0];
  for (const Vec3& v : V) lo = lo.cwiseMin(v), hi = hi.cwiseMax(v);
  int dims[3];
  for (int a = 0; a < 3; ++a) {
    const double cells = std::ceil((hi[a] - lo[a]) / pitch);
    if (!(cells <= 1024))
      fail(ErrorCode::kResourceLimit,
           "pitch " + str(pitch) + " gives more than 1024 voxels along an axis of the mesh");
    dims[a] = std::max(1, static_cast<int>(cells));
  }
  // centre the lattice on the bounding box
  Vec3 origin;
  for (int a = 0; a < 3; ++a) origin[a] = 0.5 * (lo[a] + hi[a]) - 0.5 * dims[a] * pitch;
  // Ray parity along +z per (x, y) column. The ray is shifted by a tiny irrational fraction of
  // the pitch so it does not pass exactly through mesh vertices or edges of the lattice-aligned
  // meshes tests build.
  const double jx = 1.234567e-5 * pitch, jy = 2.345678e-5 * pitch;
  const int nx = dims[0], ny = dims[1], nz = dims[2];
  std::vector<std::vector<double>> crossings(static_cast<std::size_t>(nx) * ny);
  const std::size_t F = triangles.size() / 3;
  for (std::size_t f = 0; f < F; ++f) {
    const Vec3& a = V[triangles[3 * f]];
    const Vec3& b = V[triangles[3 * f + 1]];
    const Vec3& c = V[triangles[3 * f + 2]];
    const double minx = std::min({a.x(), b.x(), c.x()}), maxx = std::max({a.x(), b.x(), c.x()});
    const double miny = std::min({a.y(), b.y(), c.y()}), maxy = std::max({a.y(), b.y(), c.y()});
    const int i0 = std::max(0, int(std::floor((minx - origin.x() - jx) / pitch - 0.5)));
    const int i1 = std::min(nx - 1, int(std::ceil((maxx - origin.x() - jx) / pitch - 0.5)));
    const int j0 = std::max(0, int(std::floor((miny - origin.y() - jy) / pitch - 0.5)));
    const int j1 = std::min(ny - 1, int(std::ceil((maxy - origin.y() - jy) / pitch - 0.5)));
    const double det = (b.x() - a.x()) * (c.y() - a.y()) - (c.x() - a.x()) * (b.y() - a.y());
    if (det == 0) continue;  // parallel to the ray
    for (int i = i0; i <= i1; ++i)
      for (int j = j0; j <= j1; ++j) {
        const double px = origin.x() + (i + 0.5) * pitch + jx;
        const double py = origin.y() + (j + 0.5) * pitch + jy;
        const double u = ((b.x() - px) * (c.y() - py) - (c.x() - px) * (b.y() - py)) / det;
        const double v = ((c.x() - px) * (a.y() - py) - (a.x() - px) * (c.y() - py)) / det;
        const double w = 1 - u - v;
        if (u < 0 || v < 0 || w < 0) continue;
        crossings[static_cast<std::size_t>(i) * ny + j].push_back(u * a.z() + v * b.z() +
                                                                  w * c.z());
      }
  }
  // Inside voxels counted first (a pitch can give up to 2^30; more than 2^28 points are refused
  // before their memory is taken), then listed.
  const auto inside_at = [&](const std::vector<double>& z, int k) {
    const double pz = origin.z() + (k + 0.5) * pitch;
    return (z.end() - std::upper_bound(z.begin(), z.end(), pz)) % 2 == 1;
  };
  // per column from its crossings (between two consecutive crossings every voxel is on the same
  // side), so the count costs no pass over all nx ny nz voxels; bounds rounded outwards by one
  // voxel, an upper bound for the limit (the list below is exact)
  std::size_t count = 0;
  for (std::vector<double>& z : crossings) {
    std::sort(z.begin(), z.end());
    if (z.size() % 2 == 1)  // (an open mesh) below the first crossing: z.size() above, odd
      count += static_cast<std::size_t>(
          std::min(double(nz), std::max(0.0, std::ceil((z[0] - origin.z()) / pitch - 0.5) + 2)));
    for (std::size_t m = 0; m + 1 < z.size(); ++m) {
      if ((z.size() - 1 - m) % 2 == 0) continue;  // voxels in [z_m, z_m+1) have z.size()-1-m above
      // k with z_m <= origin + (k + 0.5) pitch < z_m+1, one voxel of margin each side for the
      // rounding of that expression (at most 2 voxels over the exact count per interval)
      const double k0 = std::ceil((z[m] - origin.z()) / pitch - 0.5) - 1;
      const double k1 = std::floor((z[m + 1] - origin.z()) / pitch - 0.5) + 1;
      const double lo = std::max(0.0, k0), hi = std::min(double(nz - 1), k1);
      if (hi >= lo) count += static_cast<std::size_t>(hi - lo + 1);
    }
  }
  if (count > kMaxModelPoints)
    fail(ErrorCode::kResourceLimit, "pitch " + str(pitch) + " gives about " + str(count) +
                                        " model points, more than 2^28 (the collision loss's "
                                        "limit); use a coarser pitch");
  std::vector<Vec3> inside;
  inside.reserve(count);  // (at least the exact count)
  for (int i = 0; i < nx; ++i)
    for (int j = 0; j < ny; ++j) {
      const std::vector<double>& z = crossings[static_cast<std::size_t>(i) * ny + j];
      if (z.empty()) continue;
      for (int k = 0; k < nz; ++k)
        if (inside_at(z, k))
          inside.emplace_back(origin.x() + (i + 0.5) * pitch, origin.y() + (j + 0.5) * pitch,
                              origin.z() + (k + 0.5) * pitch);
    }
  if (inside.empty())  // the collision loss would refuse the object later, for a reason less clear
    fail(ErrorCode::kInvalidArgument,
         "no voxel centre at pitch " + str(pitch) +
             " lies inside the mesh (a part or shell thinner than the pitch, or an open mesh); "
             "use a finer pitch");
  // Exact distance to the nearest triangle, through a uniform bucket grid of the triangles'
  // bounding boxes searched in growing rings until no closer triangle can exist.
  const double cell = std::max(2.0 * pitch, (hi - lo).norm() / 64.0);
  int bd[3];
  for (int a = 0; a < 3; ++a)
    bd[a] = std::max(1, static_cast<int>(std::ceil((hi[a] - lo[a]) / cell)) + 1);
  std::vector<std::vector<std::int32_t>> buckets(static_cast<std::size_t>(bd[0]) * bd[1] * bd[2]);
  auto cell_of = [&](double x, int a) {
    return std::min(bd[a] - 1, std::max(0, static_cast<int>(std::floor((x - lo[a]) / cell))));
  };
  for (std::size_t f = 0; f < F; ++f) {
    Vec3 tlo = V[triangles[3 * f]], thi = tlo;
    for (int j = 1; j < 3; ++j)
      tlo = tlo.cwiseMin(V[triangles[3 * f + j]]), thi = thi.cwiseMax(V[triangles[3 * f + j]]);
    for (int i = cell_of(tlo.x(), 0); i <= cell_of(thi.x(), 0); ++i)
      for (int j = cell_of(tlo.y(), 1); j <= cell_of(thi.y(), 1); ++j)
        for (int k = cell_of(tlo.z(), 2); k <= cell_of(thi.z(), 2); ++k)
          buckets[(static_cast<std::size_t>(i) * bd[1] + j) * bd[2] + k].push_back(
              static_cast<std::int32_t>(f));
  }
  ModelPoints out;
  out.points.resize(3 * inside.size());
  out.sdf.resize(inside.size());
  const int max_ring = std::max({bd[0], bd[1], bd[2]});
  cpu::parallel_for(
      static_cast<std::int64_t>(inside.size()),
      [&](std::int64_t q) {
        const Vec3& p = inside[q];
        const int c[3] = {cell_of(p.x(), 0), cell_of(p.y(), 1), cell_of(p.z(), 2)};
        double best = std::numeric_limits<double>::infinity();
        for (int r = 0; r <= max_ring; ++r) {
          // ring r only (the surface of the (2r+1)^3 cube), clipped to the bucket grid: rows
          // i, j inside the cube's sides visit only its two k faces, so a ring costs O(r^2)
          const int i0 = std::max(0, c[0] - r), i1 = std::min(bd[0] - 1, c[0] + r);
          const int j0 = std::max(0, c[1] - r), j1 = std::min(bd[1] - 1, c[1] + r);
          for (int i = i0; i <= i1; ++i)
            for (int j = j0; j <= j1; ++j) {
              const bool side = std::abs(i - c[0]) == r || std::abs(j - c[1]) == r;
              const int step = side || r == 0 ? 1 : 2 * r;
              for (int k = c[2] - r; k <= c[2] + r; k += step) {
                if (k < 0 || k >= bd[2]) continue;
                for (std::int32_t f :
                     buckets[(static_cast<std::size_t>(i) * bd[1] + j) * bd[2] + k])
                  best = std::min(best,
                                  point_triangle_d2(p, V[triangles[3 * f]], V[triangles[3 * f + 1]],
                                                    V[triangles[3 * f + 2]]));
              }
            }
          // any triangle not yet seen lies in ring r + 1 or beyond, at least r * cell away
          if (best <= (r * cell) * (r * cell)) break;
          if (i0 == 0 && j0 == 0 && c[2] - r <= 0 && i1 == bd[0] - 1 && j1 == bd[1] - 1 &&
              c[2] + r >= bd[2] - 1)
            break;  // the whole bucket grid has been searched
        }
        out.sdf[q] = static_cast<float>(std::sqrt(best));  // inside: positive
        for (int a = 0; a < 3; ++a) out.points[3 * q + a] = static_cast<float>(p[a]);
      },
      16);
  return out;
}

}  // namespace

namespace {

/// Triangles of an imported scene (every mesh, node transforms applied) voxelized at `pitch`;
/// `what` names the source in errors.
ModelPoints model_points_from_scene(const Assimp::Importer& importer, const aiScene* scene,
                                    const std::string& what, double pitch) {
  if (scene == nullptr || scene->mRootNode == nullptr) {
    // assimp catches an allocation failure itself and reports it as its error text: out of
    // memory, not a malformed file (found by a review)
    const std::string why = importer.GetErrorString();
    const std::string prefix =
        "std::exception: ";  // (matched exactly: file names can say anything)
    const std::string bare = why.rfind(prefix, 0) == 0 ? why.substr(prefix.size()) : why;
    if (bare == "std::bad_alloc")
      fail(ErrorCode::kOutOfMemory, "out of memory reading " + what + ": " + why);
    fail(ErrorCode::kParseError, "cannot load " + what + ": " + why);
  }
  // the totals over every node's mesh instances, bounded before anything is collected
  std::size_t nv = 0, nf = 0;
  count_instances(scene, scene->mRootNode, &nv, &nf);
  if (nv > kMaxMeshElements || nf > kMaxMeshElements)
    fail(ErrorCode::kResourceLimit, what + " has " + str(nv) + " vertices and " + str(nf) +
                                        " faces over its node instances, more than 2^26");
  std::vector<float> v;
  std::vector<std::int32_t> f;
  try {
    collect(scene, scene->mRootNode, aiMatrix4x4(), v, f);
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory, what + ": out of memory collecting its triangles");
  }
  if (f.empty()) fail(ErrorCode::kParseError, what + " has no triangles");
  try {
    return model_points_from_triangles(v, f, pitch);
  } catch (const Error& e) {  // the voxelization's errors name the mesh too
    if (e.code() != ErrorCode::kInvalidArgument && e.code() != ErrorCode::kResourceLimit &&
        e.code() != ErrorCode::kOutOfMemory)
      throw;
    fail(e.code(), what + ": " + e.message());
  }
}

}  // namespace

ModelPoints model_points_from_mesh(const std::string& mesh_path, double pitch) {
  detail::check_positive(pitch, "pitch");
  if (!detail::readable_regular_file(mesh_path))  // (a directory "opens" as an ifstream)
    fail(ErrorCode::kIoError, "cannot open mesh '" + mesh_path + "'");
  // (the importer's own construction allocates: a raw std::bad_alloc escaped; found by a review)
  return detail::out_of_memory_as_error("model_points_from_mesh", [&] {
    Assimp::Importer importer;
    const aiScene* scene = detail::import_mesh_file(importer, mesh_path);
    return model_points_from_scene(importer, scene, "mesh '" + mesh_path + "'", pitch);
  });
}

ModelPoints model_points_from_mesh_memory(const void* data, std::size_t size,
                                          const std::string& format_hint, double pitch) {
  detail::check_positive(pitch, "pitch");
  if (data == nullptr || size == 0)
    fail(ErrorCode::kInvalidArgument, "data must be a non-empty buffer (size " + str(size) + ")");
  if (format_hint.size() > 16 || !std::all_of(format_hint.begin(), format_hint.end(), [](char c) {
        return std::isalnum(static_cast<unsigned char>(c)) != 0;
      }))
    fail(ErrorCode::kInvalidArgument,
         "format_hint must be a file extension of at most 16 letters or digits, got '" +
             format_hint + "'");
  return detail::out_of_memory_as_error("model_points_from_mesh_memory", [&] {
    Assimp::Importer importer;
    const aiScene* scene = detail::import_mesh_memory(importer, data, size, format_hint);
    return model_points_from_scene(importer, scene,
                                   "mesh in memory (format hint '" + format_hint + "')", pitch);
  });
}

IcpResult icp(PointsView<const float> model_points, PointsView<const float> observed,
              const Eigen::Vector4d& quaternion_xyzw, const Eigen::Vector3d& translation,
              const IcpOptions& o) {
  return detail::out_of_memory_as_error("icp", [&] {
    check_quat(quaternion_xyzw, translation, "initial pose (quaternion_xyzw, translation):");
    if (o.max_iterations < 0 || o.max_iterations > 10000)
      fail(ErrorCode::kInvalidArgument, "options.max_iterations must be in [0, 10000]");
    detail::check_positive(o.max_correspondence_distance, "options.max_correspondence_distance");
    if (!(o.convergence_translation >= 0) || !std::isfinite(o.convergence_translation))
      fail(ErrorCode::kInvalidArgument,
           "options.convergence_translation must be finite and >= 0, got " +
               str(o.convergence_translation));
    if (o.point_to_plane && (o.normal_neighbours < 3 || o.normal_neighbours > 100))
      fail(ErrorCode::kInvalidArgument, "options.normal_neighbours must be in [3, 100]");
    const std::vector<Vec3> X = to_vec3(model_points, "model_points");
    const std::vector<Vec3> Y = to_vec3(observed, "observed");
    // exact nearest neighbours through a uniform grid (same results and ties as a brute-force scan)
    const detail::PointGrid grid(Y);
    // normals of the observed points: PCA of the k nearest neighbours
    std::vector<Vec3> normals;
    if (o.point_to_plane) {
      normals.resize(Y.size());
      const int k = std::min<int>(o.normal_neighbours, static_cast<int>(Y.size()));
      cpu::parallel_for(
          static_cast<std::int64_t>(Y.size()),
          [&](std::int64_t i) {
            thread_local std::vector<std::pair<double, std::uint32_t>> d;
            grid.knn(Y[i], k, d);
            Vec3 mean = Vec3::Zero();
            for (int j = 0; j < k; ++j) mean += Y[d[j].second];
            mean /= k;
            Eigen::Matrix3d C = Eigen::Matrix3d::Zero();
            for (int j = 0; j < k; ++j) {
              const Vec3 e = Y[d[j].second] - mean;
              C += e * e.transpose();
            }
            Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es(C);
            // Neighbours that coincide or lie on a line leave the normal undefined (the solver
            // returns some vector of a 2- or 3-D null space): no normal, so the point gives no
            // constraint (a review found arbitrary normals steering the update).
            const Eigen::Vector3d ev = es.eigenvalues();  // ascending
            const bool defined = ev[2] > 0 && ev[1] > 1e-8 * ev[2];
            normals[i] = defined ? Vec3(es.eigenvectors().col(0)) : Vec3::Zero();
          },
          16);
    }
    Eigen::Matrix3d R = rot(quaternion_xyzw);
    Vec3 t = translation;
    IcpResult r;
    const double max_d2 = o.max_correspondence_distance * o.max_correspondence_distance;
    // Exact nearest neighbours each iteration; the previous iteration's match is the search hint
    // (same result, ties included, but only the few cells around the hint's distance are read).
    // The sums of the update (point-to-plane normal equations, or the point-to-point centroids and
    // cross-covariance) are formed in the same parallel pass, per fixed chunk of points in point
    // order, then added in chunk order: the same result for any number of threads.
    std::vector<std::int64_t> match(X.size(), -1);
    std::vector<double> dist2(X.size());
    constexpr std::int64_t kChunk = 128;
    const std::int64_t n_x = static_cast<std::int64_t>(X.size());
    const std::int64_t chunks = (n_x + kChunk - 1) / kChunk;
    struct Partial {
      std::int64_t m = 0;
      Vec3 sp = Vec3::Zero(), sy = Vec3::Zero();    // sums of p - c and y - c
      Eigen::Matrix3d H = Eigen::Matrix3d::Zero();  // sum of (y - c)(p - c)^T
      Eigen::Matrix<double, 6, 6> A = Eigen::Matrix<double, 6, 6>::Zero();
      Eigen::Matrix<double, 6, 1> b = Eigen::Matrix<double, 6, 1>::Zero();
    };
    std::vector<Partial> part(static_cast<std::size_t>(chunks));
    // Point-to-point sums are taken about c, the moved points' centroid at the iteration's start
    // (matches lie within the correspondence distance of them), so that the one-pass
    // cross-covariance does not cancel digits when the object sits far from the origin.
    Vec3 x_mean = Vec3::Zero();
    for (const Vec3& x : X) x_mean += x;
    if (!X.empty()) x_mean /= static_cast<double>(X.size());
    Vec3 c = Vec3::Zero();
    auto correspond = [&](bool accumulate) {
      cpu::parallel_for(
          chunks,
          [&](std::int64_t k) {
            Partial P;
            const std::int64_t e = std::min(n_x, (k + 1) * kChunk);
            for (std::int64_t i = k * kChunk; i < e; ++i) {
              const Vec3 p = R * X[i] + t;
              const auto nn = grid.nearest(p, match[i], max_d2);
              match[i] = nn.first;
              dist2[i] = nn.second;
              if (!accumulate || nn.first < 0 || nn.second > max_d2) continue;
              const Vec3& y = Y[nn.first];
              if (o.point_to_plane) {
                const Vec3& n = normals[nn.first];
                // linearised about c (p' = dR (p - c) + c + dt): about the world origin, the
                // damping below grew with |p|^2 and swamped the turn of an object far away (at
                // 10 m ICP no longer converged in 50 iterations; found by a review)
                Eigen::Matrix<double, 6, 1> J;
                J << (p - c).cross(n), n;
                const double res = (p - y).dot(n);
                P.A += J * J.transpose();
                P.b -= J * res;
              } else {
                const Vec3 dp = p - c, dy = y - c;
                ++P.m;
                P.sp += dp;
                P.sy += dy;
                P.H += dy * dp.transpose();
              }
            }
            part[k] = P;
          },
          1);
    };
    for (int it = 0; it < o.max_iterations; ++it) {
      c = R * x_mean + t;
      correspond(true);
      Partial S;
      for (const Partial& P : part) {
        S.m += P.m;
        S.sp += P.sp;
        S.sy += P.sy;
        S.H += P.H;
        S.A += P.A;
        S.b += P.b;
      }
      Eigen::Matrix3d dR = Eigen::Matrix3d::Identity();
      Vec3 dt = Vec3::Zero();
      if (o.point_to_plane) {
        Eigen::Matrix<double, 6, 6>& A = S.A;
        if (A.trace() == 0) break;
        // Light damping: a partial view (e.g. one planar face) leaves directions unconstrained,
        // where the undamped normal equations are singular and a step can run away.
        A.diagonal().array() += 1e-6 * A.trace() / 6;
        const Eigen::Matrix<double, 6, 1> x = A.ldlt().solve(S.b);
        if (!x.allFinite()) break;
        const Vec3 w = x.head<3>();
        if (w.norm() > 0) dR = Eigen::AngleAxisd(w.norm(), w.normalized()).toRotationMatrix();
        dt = c + x.tail<3>() - dR * c;  // the motion about c as dR p + dt
      } else {
        if (S.m < 3) break;
        // Least-squares rigid motion (Kabsch / Umeyama without scale): the SVD of the
        // cross-covariance, with the reflection case flipped to a rotation.
        const double m = static_cast<double>(S.m);
        const Vec3 mp = S.sp / m, my = S.sy / m;  // centroids, about c
        const Eigen::Matrix3d sigma = S.H / m - my * mp.transpose();
        const Eigen::JacobiSVD<Eigen::Matrix3d> svd(sigma,
                                                    Eigen::ComputeFullU | Eigen::ComputeFullV);
        const Vec3 sv = svd.singularValues();  // descending
        if (!(sv[0] > 0)) {
          dR.setIdentity();  // all matches at one point: a translation only
        } else if (sv[1] <= 1e-9 * sv[0]) {
          // Collinear matches fix the line, not the turn about it: U and V's other columns are
          // arbitrary there, and the SVD's rotation carried an arbitrary twist (up to pi with the
          // reflection fix). The least turn that takes the line's direction v1 onto u1 (ours).
          dR = Eigen::Quaterniond::FromTwoVectors(Vec3(svd.matrixV().col(0)),
                                                  Vec3(svd.matrixU().col(0)))
                   .toRotationMatrix();
        } else {
          Eigen::Vector3d d = Eigen::Vector3d::Ones();
          if (svd.matrixU().determinant() * svd.matrixV().determinant() < 0) d[2] = -1;
          dR = svd.matrixU() * d.asDiagonal() * svd.matrixV().transpose();
        }
        dt = (my + c) - dR * (mp + c);
        if (!dR.allFinite() || !dt.allFinite()) break;
      }
      const Vec3 t_new = dR * t + dt;
      R = dR * R;
      // how far the points' centroid moved (|t_new - t| also held t's turn about the origin)
      const double moved = (dR * c + dt - c).norm();
      t = t_new;
      ++r.iterations;
      if (moved < o.convergence_translation && Eigen::AngleAxisd(dR).angle() < 1e-6) break;
    }
    correspond(false);
    double sum = 0;
    for (std::size_t i = 0; i < X.size(); ++i)
      if (match[i] >= 0 && dist2[i] <= max_d2) sum += dist2[i], ++r.inliers;
    r.rmse = r.inliers ? std::sqrt(sum / r.inliers) : 0.0;
    Eigen::Quaterniond q(R);
    q.normalize();
    if (q.w() < 0) q.coeffs() = -q.coeffs();
    r.quaternion_xyzw = Eigen::Vector4d(q.x(), q.y(), q.z(), q.w());
    r.translation = t;
    return r;
  });
}

double pose_add(PointsView<const float> model_points, const Eigen::Vector4d& q1,
                const Eigen::Vector3d& t1, const Eigen::Vector4d& q2, const Eigen::Vector3d& t2) {
  return detail::out_of_memory_as_error("pose_add", [&] {
    check_quat(q1, t1, "pose 1 (q1, t1):");
    check_quat(q2, t2, "pose 2 (q2, t2):");
    const std::vector<Vec3> X = to_vec3(model_points, "model_points");
    const Eigen::Matrix3d R1 = rot(q1), R2 = rot(q2);
    double s = 0;
    for (const Vec3& x : X) s += ((R1 * x + t1) - (R2 * x + t2)).norm();
    return s / X.size();
  });
}

double pose_add_s(PointsView<const float> model_points, const Eigen::Vector4d& q1,
                  const Eigen::Vector3d& t1, const Eigen::Vector4d& q2, const Eigen::Vector3d& t2) {
  return detail::out_of_memory_as_error("pose_add_s", [&] {
    check_quat(q1, t1, "pose 1 (q1, t1):");
    check_quat(q2, t2, "pose 2 (q2, t2):");
    const std::vector<Vec3> X = to_vec3(model_points, "model_points");
    const Eigen::Matrix3d R1 = rot(q1), R2 = rot(q2);
    std::vector<Vec3> B(X.size());
    for (std::size_t i = 0; i < X.size(); ++i) B[i] = R2 * X[i] + t2;
    const detail::PointGrid grid(B);
    std::vector<double> d(X.size());
    cpu::parallel_for(
        static_cast<std::int64_t>(X.size()),
        [&](std::int64_t i) { d[i] = std::sqrt(grid.nearest(R1 * X[i] + t1).second); }, 64);
    double s = 0;
    for (double v : d) s += v;  // fixed order
    return s / X.size();
  });
}

double pose_auc(const std::vector<double>& errors, double max_threshold) {
  detail::check_positive(max_threshold, "max_threshold");
  if (errors.empty()) fail(ErrorCode::kInvalidArgument, "errors is empty");
  for (double e : errors) {
    if (std::isnan(e)) fail(ErrorCode::kInvalidArgument, "errors has a NaN");
    if (e < 0) fail(ErrorCode::kInvalidArgument, "errors has a negative value");
  }
  // YCB-Video's VOCap, as MoreFusion's ycb_video_add_auc calls it: the errors <= max, sorted,
  // d_1..d_k, with accuracies i / n (n all errors); the area of the step curve that is i / n on
  // (d_{i-1}, d_i] (d_0 = 0) and k / n on (d_k, max], over max. (It exceeds the exact integral of
  // P(error < th) by d_k / (n max): each step is credited from its left end.)
  return detail::out_of_memory_as_error("pose_auc", [&] {
    std::vector<double> d;
    for (double e : errors)
      if (e <= max_threshold) d.push_back(e);
    std::sort(d.begin(), d.end());
    const double n = static_cast<double>(errors.size());
    double area = 0, prev = 0;
    for (std::size_t i = 0; i < d.size(); ++i) {
      area += (d[i] - prev) * ((i + 1) / n);
      prev = d[i];
    }
    area += (max_threshold - prev) * (d.size() / n);
    return area / max_threshold;
  });
}

double pose_accuracy(const std::vector<double>& errors, double threshold) {
  detail::check_positive(threshold, "threshold");
  if (errors.empty()) fail(ErrorCode::kInvalidArgument, "errors is empty");
  std::size_t k = 0;
  for (double e : errors) {
    if (std::isnan(e)) fail(ErrorCode::kInvalidArgument, "errors has a NaN");
    // (as pose_auc: a negative error counted as accurate before; found by a review)
    if (e < 0) fail(ErrorCode::kInvalidArgument, "errors has a negative value");
    k += e < threshold;
  }
  return double(k) / errors.size();
}

}  // namespace pilekit
