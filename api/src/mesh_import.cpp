// Hardened assimp import shared by model points (object_model.cpp) and collision meshes
// (collision.cpp); see mesh_import.hpp.

#include "api/src/mesh_import.hpp"

#include <assimp/config.h>
#include <assimp/postprocess.h>

#include <exception>
#include <new>
#include <utility>

#include "api/src/validate.hpp"

namespace pilekit {
namespace detail {

namespace {

/// Validated scene -> empty faces dropped and primitive types recomputed from the faces (a
/// claim of polygons with no face of more than 3 indices is what trips the assertion) ->
/// triangulated, vertices joined. nullptr when validation or a step fails.
const aiScene* finish(Assimp::Importer& importer, const aiScene* read) {
  if (read == nullptr || read->mRootNode == nullptr) return nullptr;
  // The importer owns the scene and hands it out const; fixing the flags in place before the
  // post-processing steps is what keeps TriangulateProcess's assertion from firing.
  aiScene* scene = const_cast<aiScene*>(read);
  for (unsigned m = 0; m < scene->mNumMeshes; ++m) {
    aiMesh* mesh = scene->mMeshes[m];
    if (mesh == nullptr) return nullptr;
    // Empty faces pass validation but make the triangulation step count wrongly (and assert):
    // drop them, moving the index arrays down (each aiFace owns its mIndices).
    unsigned kept = 0, types = 0;
    for (unsigned f = 0; f < mesh->mNumFaces; ++f) {
      aiFace& face = mesh->mFaces[f];
      if (face.mNumIndices == 0) continue;
      if (kept != f) {
        std::swap(mesh->mFaces[kept].mNumIndices, face.mNumIndices);
        std::swap(mesh->mFaces[kept].mIndices, face.mIndices);
      }
      const unsigned n = mesh->mFaces[kept++].mNumIndices;
      types |= n == 1   ? aiPrimitiveType_POINT
               : n == 2 ? aiPrimitiveType_LINE
               : n == 3 ? aiPrimitiveType_TRIANGLE
                        : aiPrimitiveType_POLYGON;
    }
    mesh->mNumFaces = kept;
    mesh->mPrimitiveTypes = types;
  }
  return importer.ApplyPostProcessing(aiProcess_Triangulate | aiProcess_JoinIdenticalVertices);
}

}  // namespace

// assimp reports malformed files through a nullptr scene, but an allocation it cannot make (it
// trusts the counts in a file's header: a 200-byte OFF file can ask for 3 GiB) or an exception
// one of its importers lets escape must still reach the caller as a pilekit::Error.
template <typename Read>
const aiScene* guarded(Assimp::Importer& importer, const std::string& what, Read&& read) {
  try {
    // Coordinates as authored: assimp's COLLADA loader otherwise turns a Z_UP file into Y-up
    // with a rotation in the root node (every point (x, y, z) -> (x, z, -y)). URDF and ROS take
    // mesh coordinates as authored (MoveIt's geometric_shapes drops that rotation too), and so does
    // the library's z-up world (found by a review). Unit scaling is kept.
    importer.SetPropertyBool(AI_CONFIG_IMPORT_COLLADA_IGNORE_UP_DIRECTION, true);
    return finish(importer, read());
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory, "out of memory reading " + what);
  } catch (const Error&) {
    throw;
  } catch (const std::exception& e) {
    fail(ErrorCode::kParseError, "cannot load " + what + ": " + e.what());
  }
}

const aiScene* import_mesh_file(Assimp::Importer& importer, const std::string& path) {
  return guarded(importer, "mesh '" + path + "'",
                 [&] { return importer.ReadFile(path, aiProcess_ValidateDataStructure); });
}

const aiScene* import_mesh_memory(Assimp::Importer& importer, const void* data, std::size_t size,
                                  const std::string& hint) {
  return guarded(importer, "mesh in memory", [&] {
    return importer.ReadFileFromMemory(data, size, aiProcess_ValidateDataStructure, hint.c_str());
  });
}

}  // namespace detail
}  // namespace pilekit
