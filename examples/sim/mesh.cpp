#include "examples/sim/mesh.hpp"

#include <assimp/postprocess.h>
#include <assimp/scene.h>

#include <assimp/Importer.hpp>
#include <cmath>
#include <cstdint>
#include <fstream>
#include <stdexcept>

namespace pilekit_sim {

Eigen::AlignedBox3f TriMesh::bounds() const {
  Eigen::AlignedBox3f box;
  for (const auto& v : vertices) box.extend(v);
  if (box.isEmpty()) box = Eigen::AlignedBox3f(Eigen::Vector3f::Zero(), Eigen::Vector3f::Zero());
  return box;
}

void TriMesh::append(const TriMesh& other, const Eigen::Isometry3f& T) {
  const int base = static_cast<int>(vertices.size());
  for (const auto& v : other.vertices) vertices.push_back(T * v);
  for (const auto& t : other.triangles) triangles.push_back(t + Eigen::Vector3i::Constant(base));
}

double TriMesh::signed_volume() const {
  double vol = 0;
  for (const auto& t : triangles) {
    const Eigen::Vector3d a = vertices[t[0]].cast<double>(), b = vertices[t[1]].cast<double>(),
                          c = vertices[t[2]].cast<double>();
    vol += a.dot(b.cross(c)) / 6.0;
  }
  return vol;
}

TriMesh make_box(const Eigen::Vector3f& h) {
  TriMesh m;
  for (int i = 0; i < 8; ++i)
    m.vertices.emplace_back((i & 1) ? h.x() : -h.x(), (i & 2) ? h.y() : -h.y(),
                            (i & 4) ? h.z() : -h.z());
  // Two triangles per face, counter-clockwise seen from outside.
  const int faces[6][4] = {{0, 2, 3, 1}, {4, 5, 7, 6}, {0, 1, 5, 4},
                           {2, 6, 7, 3}, {0, 4, 6, 2}, {1, 3, 7, 5}};
  for (const auto& f : faces) {
    m.triangles.emplace_back(f[0], f[1], f[2]);
    m.triangles.emplace_back(f[0], f[2], f[3]);
  }
  return m;
}

namespace {

// Surface of revolution about z through a closed polyline profile of (r, z) points, ordered so
// that walking the profile keeps the solid on the left; profile points with r == 0 collapse to
// one vertex on the axis.
TriMesh revolve(const std::vector<Eigen::Vector2f>& profile, int segments) {
  TriMesh m;
  const int n = static_cast<int>(profile.size());
  std::vector<std::vector<int>> ring(n);
  for (int i = 0; i < n; ++i) {
    if (profile[i].x() <= 0.0f) {
      ring[i].assign(segments, static_cast<int>(m.vertices.size()));
      m.vertices.emplace_back(0.0f, 0.0f, profile[i].y());
      continue;
    }
    for (int s = 0; s < segments; ++s) {
      const float a = 2.0f * static_cast<float>(M_PI) * s / segments;
      ring[i].push_back(static_cast<int>(m.vertices.size()));
      m.vertices.emplace_back(profile[i].x() * std::cos(a), profile[i].x() * std::sin(a),
                              profile[i].y());
    }
  }
  for (int i = 0; i < n; ++i) {
    const int j = (i + 1) % n;
    for (int s = 0; s < segments; ++s) {
      const int t = (s + 1) % segments;
      const int a = ring[i][s], b = ring[i][t], c = ring[j][t], d = ring[j][s];
      if (a != b) m.triangles.emplace_back(a, d, b);
      if (c != d) m.triangles.emplace_back(b, d, c);
    }
  }
  return m;
}

}  // namespace

TriMesh make_cylinder(float radius, float height, int segments) {
  const float h = height / 2;
  return revolve({{0, -h}, {radius, -h}, {radius, h}, {0, h}}, segments);
}

TriMesh make_bowl(float radius, float height, float thickness, int segments) {
  const float h = height / 2;
  const float base_r = radius * 0.6f;
  return revolve({{0, -h},
                  {base_r, -h},
                  {radius, h},
                  {radius - thickness, h},
                  {base_r - thickness, -h + thickness},
                  {0, -h + thickness}},
                 segments);
}

namespace {

const aiScene* read_scene(Assimp::Importer& importer, const std::string& path) {
  const aiScene* scene = importer.ReadFile(
      path, aiProcess_Triangulate | aiProcess_JoinIdenticalVertices | aiProcess_SortByPType);
  if (scene == nullptr || scene->mNumMeshes == 0)
    throw std::runtime_error("cannot read mesh '" + path + "': " + importer.GetErrorString());
  return scene;
}

TriMesh from_ai(const aiMesh* mesh) {
  TriMesh m;
  for (unsigned v = 0; v < mesh->mNumVertices; ++v)
    m.vertices.emplace_back(mesh->mVertices[v].x, mesh->mVertices[v].y, mesh->mVertices[v].z);
  for (unsigned f = 0; f < mesh->mNumFaces; ++f) {
    const aiFace& face = mesh->mFaces[f];
    if (face.mNumIndices != 3) continue;
    m.triangles.emplace_back(face.mIndices[0], face.mIndices[1], face.mIndices[2]);
  }
  return m;
}

}  // namespace

TriMesh load_mesh(const std::string& path) {
  Assimp::Importer importer;
  const aiScene* scene = read_scene(importer, path);
  TriMesh all;
  for (unsigned i = 0; i < scene->mNumMeshes; ++i) all.append(from_ai(scene->mMeshes[i]));
  return all;
}

std::vector<TriMesh> load_mesh_parts(const std::string& path) {
  Assimp::Importer importer;
  const aiScene* scene = read_scene(importer, path);
  std::vector<TriMesh> parts;
  for (unsigned i = 0; i < scene->mNumMeshes; ++i) parts.push_back(from_ai(scene->mMeshes[i]));
  return parts;
}

void write_ply(const std::string& path, const std::vector<Eigen::Vector3f>& vertices,
               const std::vector<Eigen::Vector3i>& triangles,
               const std::vector<Eigen::Matrix<unsigned char, 3, 1>>& colors,
               const std::vector<Eigen::Vector3f>& normals) {
  const bool has_c = !colors.empty() && colors.size() == vertices.size();
  const bool has_n = !normals.empty() && normals.size() == vertices.size();
  std::ofstream out(path, std::ios::binary);
  if (!out) throw std::runtime_error("cannot write '" + path + "'");
  out << "ply\nformat binary_little_endian 1.0\nelement vertex " << vertices.size()
      << "\nproperty float x\nproperty float y\nproperty float z\n";
  if (has_n) out << "property float nx\nproperty float ny\nproperty float nz\n";
  if (has_c) out << "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  out << "element face " << triangles.size() << "\nproperty list uchar int vertex_indices\n"
      << "end_header\n";
  for (size_t i = 0; i < vertices.size(); ++i) {
    out.write(reinterpret_cast<const char*>(vertices[i].data()), 12);
    if (has_n) out.write(reinterpret_cast<const char*>(normals[i].data()), 12);
    if (has_c) out.write(reinterpret_cast<const char*>(colors[i].data()), 3);
  }
  for (const auto& t : triangles) {
    const unsigned char three = 3;
    out.write(reinterpret_cast<const char*>(&three), 1);
    out.write(reinterpret_cast<const char*>(t.data()), 12);
  }
  out.close();  // (the last buffered block is written here)
  if (!out) throw std::runtime_error("error writing '" + path + "'");
}

}  // namespace pilekit_sim
