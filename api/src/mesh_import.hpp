#pragma once
// Mesh import through assimp for model points and collision meshes, hardened against malformed
// files: Debian's assimp is built with ai_assert enabled, and some importers (e.g. OFF on a
// truncated face list) leave mPrimitiveTypes claiming polygons that are not there, which makes
// the triangulation step abort() the process. The file is read with validation only, the
// primitive types are recomputed from the faces, and only then are the triangulation and vertex
// joining steps applied.

#include <assimp/scene.h>

#include <assimp/Importer.hpp>
#include <cstddef>
#include <string>

namespace pilekit {
namespace detail {

/// Reads `path`; nullptr (see importer.GetErrorString()) when assimp cannot read it. Throws
/// kOutOfMemory / kParseError when assimp throws (std::bad_alloc / another exception).
const aiScene* import_mesh_file(Assimp::Importer& importer, const std::string& path);
/// Reads `size` bytes at `data`, `hint` = file extension (may be empty).
const aiScene* import_mesh_memory(Assimp::Importer& importer, const void* data, std::size_t size,
                                  const std::string& hint);

}  // namespace detail
}  // namespace pilekit
