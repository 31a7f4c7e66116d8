// Fuzz target: mesh file bytes -> assimp (from memory, with a format hint) -> model points
// (solid voxelization + SDF), and the same bytes as the collision mesh of a one-link URDF ->
// RobotCollisionModel (assimp from a file, FCL BVH) -> a self/scene collision query.
// Input layout: byte 0 picks the format hint (OBJ, STL, OFF) and whether the collision path runs,
// byte 1 the pitch, the rest is the file body. Any outcome other than a result or a pilekit::Error
// (a crash, a sanitizer report, another exception type) is a finding, and so is a result that
// breaks the documented shape (3 floats per point, finite, SDF >= 0).

#include <assimp/postprocess.h>
#include <assimp/scene.h>
#include <unistd.h>

#include <algorithm>
#include <assimp/Importer.hpp>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <string>

#include "pilekit/pilekit.hpp"

namespace {

// The importers fuzzed: assimp picks the importer by the hint's extension alone, so these three
// are the only ones reached. PLY, COLLADA and content sniffing (empty hint) are left out after
// the first runs: assimp 5.2.5's PLY reader SEGVs on a malformed binary header and loops on a
// malformed ASCII one, and its COLLADA reader allocates whatever a count attribute says (3 GiB);
// none of that is fixable here (upstream bugs, RESULTS.md), and each stopped every run within
// a minute.
const char* const kHints[] = {"obj", "stl", "off", "obj", "stl", "off", "obj", "stl"};

// The same one-joint arm the kinematics fuzzer starts from, with `mesh` as link1's collision.
std::string urdf_with_mesh(const std::string& mesh) {
  return "<robot name=\"r\"><link name=\"base\"/><link name=\"link1\"><collision><geometry>"
         "<mesh filename=\"" +
         mesh +
         "\"/></geometry></collision></link><link name=\"tip\"/>"
         "<joint name=\"j1\" type=\"revolute\"><parent link=\"base\"/><child link=\"link1\"/>"
         "<axis xyz=\"0 0 1\"/><limit lower=\"-1\" upper=\"1\" effort=\"1\" velocity=\"1\"/>"
         "</joint><joint name=\"j2\" type=\"fixed\"><parent link=\"link1\"/><child link=\"tip\"/>"
         "<origin xyz=\"0 0 0.1\"/></joint></robot>";
}

// Largest extent of the meshes' vertices (node transforms ignored), read by a plain assimp
// import (validation only, as the library reads first: without it the scene preprocessor
// crashes on faces with no index array); 0 when it does not load.
double extent(const std::uint8_t* data, std::size_t n, const std::string& hint) {
  Assimp::Importer importer;
  const aiScene* s =
      importer.ReadFileFromMemory(data, n, aiProcess_ValidateDataStructure, hint.c_str());
  if (s == nullptr) return 0;
  double e = 0;
  for (unsigned m = 0; m < s->mNumMeshes; ++m) {
    const aiMesh* mesh = s->mMeshes[m];
    if (mesh->mNumVertices == 0) continue;
    aiVector3D lo = mesh->mVertices[0], hi = lo;
    for (unsigned k = 0; k < mesh->mNumVertices; ++k) {
      const aiVector3D& v = mesh->mVertices[k];
      lo = aiVector3D(std::min(lo.x, v.x), std::min(lo.y, v.y), std::min(lo.z, v.z));
      hi = aiVector3D(std::max(hi.x, v.x), std::max(hi.y, v.y), std::max(hi.z, v.z));
    }
    e = std::max({e, double(hi.x) - lo.x, double(hi.y) - lo.y, double(hi.z) - lo.z});
  }
  return e;
}

void check(const pilekit::ModelPoints& m) {
  if (m.points.size() != 3 * m.sdf.size()) std::abort();
  for (float v : m.points)
    if (!std::isfinite(v)) std::abort();
  for (float v : m.sdf)
    if (!(v >= 0) || !std::isfinite(v)) std::abort();
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 2 || size > 1 << 16) return 0;
  const int mode = data[0];
  const std::string hint = kHints[mode & 7];
  const std::uint8_t* body = data + 2;
  const std::size_t n = size - 2;
  // 0.02 .. 0.64 m (the seeds are meshes of about 0.1 .. 1 m), but at most ~16 voxels along the
  // mesh's largest extent: mutated vertices spread a mesh over metres, and a fine lattice over a
  // mesh that is not closed costs seconds per input (not a crash; the library caps an axis at
  // 1024 voxels). Larger extents (1e30) are left to the library's cap.
  double pitch = 0.02 * std::pow(2.0, data[1] % 6);
  const double e = extent(body, n, hint);
  if (std::isfinite(e) && e < 1e6) pitch = std::max(pitch, e / 16);
  try {
    check(pilekit::model_points_from_mesh_memory(body, n, hint, pitch));
  } catch (const pilekit::Error&) {
  }
  if (mode & 8) {
    // The collision path reads files: write the mesh (extension = hint) and the URDF.
    static const std::string dir = [] {
      char t[] = "/tmp/fuzz_mesh_load.XXXXXX";
      if (mkdtemp(t) == nullptr) std::abort();
      return std::string(t);
    }();
    const std::string mesh = dir + "/m." + (hint.empty() ? "bin" : hint);
    const std::string urdf_path = dir + "/r.urdf";
    const std::string urdf = urdf_with_mesh(mesh);
    {
      std::ofstream(mesh, std::ios::binary).write(reinterpret_cast<const char*>(body), n);
      std::ofstream(urdf_path) << urdf;
    }
    try {
      const auto chain = pilekit::KinematicChain::from_urdf_string(urdf, "base", "tip");
      pilekit::RobotCollisionModel model =
          pilekit::RobotCollisionModel::from_urdf_file(urdf_path, chain);
      model.add_box(pilekit::Transform::Identity(), Eigen::Vector3d(0.1, 0.1, 0.1));
      Eigen::VectorXd q(1);
      q << 0.5;
      model.self_collision(q);
      model.scene_collision(q);
    } catch (const pilekit::Error&) {
    }
  }
  return 0;
}
