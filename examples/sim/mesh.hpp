// Triangle meshes for the simulated pick pipeline: procedural shapes (boxes, cylinders, bowls) so
// the demo needs no external files, YCB meshes and their convex decompositions through assimp,
// and binary PLY output.
#pragma once

#include <Eigen/Geometry>
#include <string>
#include <vector>

namespace pilekit_sim {

/// An indexed triangle mesh in its object frame (metres); triangles wind counter-clockwise seen
/// from outside.
struct TriMesh {
  std::vector<Eigen::Vector3f> vertices;
  std::vector<Eigen::Vector3i> triangles;

  /// Axis-aligned bounds of the vertices (zero box for an empty mesh).
  Eigen::AlignedBox3f bounds() const;
  /// Appends `other` transformed by `T`.
  void append(const TriMesh& other, const Eigen::Isometry3f& T = Eigen::Isometry3f::Identity());
  /// Signed volume (positive for a closed, outward-wound mesh).
  double signed_volume() const;
};

/// Box with the given half extents, centred at the origin.
TriMesh make_box(const Eigen::Vector3f& half_extents);
/// Closed cylinder along z, centred at the origin.
TriMesh make_cylinder(float radius, float height, int segments = 32);
/// Open bowl along z: a closed shell (outer wall, inner wall, rim, flat base) of `thickness`,
/// base at z = -height/2.
TriMesh make_bowl(float radius, float height, float thickness, int segments = 32);

/// Loads every mesh of a file through assimp (OBJ, STL, PLY...) and merges them into one. Throws
/// std::runtime_error naming the file when it cannot be read.
TriMesh load_mesh(const std::string& path);
/// Loads each object/group of a file as its own mesh (a V-HACD decomposition: one convex hull per
/// `o` group).
std::vector<TriMesh> load_mesh_parts(const std::string& path);

/// Writes a binary little-endian PLY with optional per-vertex colours (RGB 0-255, same count as
/// vertices) and normals. Throws std::runtime_error when the file cannot be written.
void write_ply(const std::string& path, const std::vector<Eigen::Vector3f>& vertices,
               const std::vector<Eigen::Vector3i>& triangles,
               const std::vector<Eigen::Matrix<unsigned char, 3, 1>>& colors = {},
               const std::vector<Eigen::Vector3f>& normals = {});

}  // namespace pilekit_sim
