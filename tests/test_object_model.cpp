// Model points from meshes, ICP and pose metrics.

#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "api/src/point_grid.hpp"
#include "pilekit/pose_refinement.hpp"
#include "support/data.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;
using pilekit::testdata::ThrowsError;

namespace {

// Axis-aligned box [0,a]x[0,b]x[0,c] as 12 outward-wound triangles.
void box_mesh(double a, double b, double c, std::vector<float>& v, std::vector<std::int32_t>& f) {
  v.clear();
  for (int i = 0; i < 8; ++i)
    v.insert(v.end(), {float(i & 1 ? a : 0), float(i & 2 ? b : 0), float(i & 4 ? c : 0)});
  f = {0, 2, 1, 1, 2, 3, 4, 5, 6, 5, 7, 6, 0, 1, 4, 1, 5, 4,
       2, 6, 3, 3, 6, 7, 0, 4, 2, 2, 4, 6, 1, 3, 5, 3, 7, 5};
}

Eigen::Vector4d quat(const Eigen::AngleAxisd& aa) {
  Eigen::Quaterniond q(aa);
  return Eigen::Vector4d(q.x(), q.y(), q.z(), q.w());
}

}  // namespace

TEST(ModelPoints, BoxIsFilledWithExactSignedDistance) {
  std::vector<float> v;
  std::vector<std::int32_t> f;
  const double a = 0.04, b = 0.06, c = 0.08, pitch = 0.01;
  box_mesh(a, b, c, v, f);
  const ModelPoints m = model_points_from_triangles(v, f, pitch);
  ASSERT_EQ(m.size(), 4 * 6 * 8);
  for (std::int64_t i = 0; i < m.size(); ++i) {
    const double x = m.points[3 * i], y = m.points[3 * i + 1], z = m.points[3 * i + 2];
    const double d = std::min({x, a - x, y, b - y, z, c - z});
    EXPECT_NEAR(m.sdf[i], d, 1e-6);
    EXPECT_GT(m.sdf[i], 0);
  }
}

TEST(ModelPoints, YcbCrackerBoxVolume) {
  const std::string path = testdata::data_dir() + "/ycb/003_cracker_box/textured.obj";
  if (!std::ifstream(path).good()) GTEST_SKIP() << "YCB data not found at " << path;
  const double pitch = 0.005;
  const ModelPoints m = model_points_from_mesh(path, pitch);
  const double volume = m.size() * pitch * pitch * pitch;
  EXPECT_NEAR(volume, 2.173e-3, 0.1 * 2.173e-3);  // mesh volume from ../shared/data/README.md
  for (float s : m.sdf) ASSERT_GE(s, 0.0f);
}

TEST(ModelPoints, BadInput) {
  EXPECT_TRUE(ThrowsError([] { model_points_from_mesh("/nonexistent/mesh.obj", 0.01); },
                          ErrorCode::kIoError, "/nonexistent/mesh.obj"));
  std::vector<float> v;
  std::vector<std::int32_t> f;
  box_mesh(0.1, 0.1, 0.1, v, f);
  EXPECT_TRUE(ThrowsError([&] { model_points_from_triangles(v, f, 0.0); },
                          ErrorCode::kInvalidArgument, "pitch"));
  f[4] = 99;
  EXPECT_TRUE(ThrowsError([&] { model_points_from_triangles(v, f, 0.01); },
                          ErrorCode::kInvalidArgument, "triangles"));
  // a pitch giving more points than the collision loss takes (833^3 > 2^28) is refused before the
  // points' memory is taken (it once listed them all, 24 bytes each, then failed elsewhere)
  box_mesh(1.0, 1.0, 1.0, v, f);
  EXPECT_TRUE(ThrowsError([&] { model_points_from_triangles(v, f, 0.0012); },
                          ErrorCode::kResourceLimit, "2^28"));
  EXPECT_EQ(model_points_from_triangles(v, f, 0.05).size(), 20 * 20 * 20);
  // a hollow box (1 mm walls: an inner box 1 mm in from each face) holds no voxel centre at
  // 3 cm (4 per axis, at 5, 35, 65 and 95 mm: all in the cavity): refused, not zero points
  box_mesh(0.1, 0.1, 0.1, v, f);
  std::vector<float> vi;
  std::vector<std::int32_t> fi;
  box_mesh(0.098, 0.098, 0.098, vi, fi);
  for (std::size_t i = 0; i < vi.size(); ++i) vi[i] += 0.001f;
  for (std::int32_t& k : fi) k += 8;
  v.insert(v.end(), vi.begin(), vi.end());
  f.insert(f.end(), fi.begin(), fi.end());
  EXPECT_TRUE(ThrowsError([&] { model_points_from_triangles(v, f, 0.03); },
                          ErrorCode::kInvalidArgument, "no voxel centre"));
  EXPECT_GT(model_points_from_triangles(v, f, 0.0008).size(), 0);  // finer than the walls
}

// Found by a review: a quaternion whose norm overflows to inf passed the check and normalised to
// all zeros (the identity); a NaN or negative convergence_translation silently disabled the stop.
TEST(Icp, HugeQuaternionsAndBadConvergenceAreRefused) {
  std::vector<float> v;
  std::vector<std::int32_t> f;
  box_mesh(0.04, 0.05, 0.06, v, f);
  const ModelPoints m = model_points_from_triangles(v, f, 0.01);
  const auto P = points_view(m.points.data(), m.size());
  const Eigen::Vector3d t(0.1, 0.2, 0.3);
  const Eigen::Vector4d id(0, 0, 0, 1), huge(1e200, 0, 0, 0);
  EXPECT_TRUE(
      ThrowsError([&] { pose_add(P, huge, t, id, t); }, ErrorCode::kInvalidArgument, "quaternion"));
  EXPECT_TRUE(ThrowsError([&] { pose_add_s(P, id, t, huge, t); }, ErrorCode::kInvalidArgument,
                          "quaternion"));
  EXPECT_TRUE(ThrowsError([&] { icp(P, P, huge, t); }, ErrorCode::kInvalidArgument, "quaternion"));
  EXPECT_NEAR(pose_add(P, Eigen::Vector4d(1e6, 0, 0, 0), t, Eigen::Vector4d(1, 0, 0, 0), t), 0.0,
              1e-9);  // large but representable: the same rotation
  for (const double c : {std::nan(""), -1.0, double(INFINITY)}) {
    IcpOptions o;
    o.convergence_translation = c;
    EXPECT_TRUE(ThrowsError([&] { icp(P, P, id, t, o); }, ErrorCode::kInvalidArgument,
                            "options.convergence_translation"));
  }
}

// Mesh files the fuzzer (tests/fuzz/fuzz_mesh_load) found to take the whole process down inside
// assimp 5.2.5 before the import was hardened (api/src/mesh_import.cpp): an ai_assert abort()
// in the triangulation step, and a SEGV in the scene preprocessor. Each must now give a result
// or a pilekit::Error (all three have no usable triangles: kParseError), through both the memory
// and the file entry points.
TEST(ModelPoints, MalformedMeshFilesRaiseErrors) {
  // OFF whose last vertex line swallows the face list: polygons claimed, none present (abort)
  const std::string off_truncated =
      "OFF\n"
      "8 6 0\n"
      "0 0 0\n"
      "0 0 0.2\n"
      "0 0.2 0\n"
      "0 0.2 0.2\n"
      "0.2 0 0\n"
      "0.2 0 0.2\n"
      "0.2 0.2 0\n"
      "0.2 0.2 0. 5 7 3\n"
      "";
  // OFF whose first face line runs into the vertex lines: faces without an index array (SEGV)
  const std::string off_faces_without_indices =
      "OFF\n"
      "8 6 0\n"
      "0 0 2\n"
      "0 0.2 0\n"
      "0 0.2 0.2\n"
      "0.2 0 0\n"
      "0.2 0 0.2\n"
      "0.2 0.2 0\n"
      "0.2 0.2 0.2\n"
      "4 0 1 3 20\n"
      "0 0 0.2\n"
      "0 0.2 0\n"
      "0 0.2 0.2\n"
      "0.2 0 0\n"
      "0.2 0 0.2\n"
      "0.2 0.2 0\n"
      "0.2 0.2 0.2\n"
      "4 0 1 3 2\n"
      "4 4 6 7 5\n"
      "4 0 4 5 1\n"
      "4 2 3 7 6\n"
      "4 0 2 6 '4\n"
      "4 1 5 7 3\n"
      "";
  // binary PLY whose six faces have 0 indices each (abort in the triangulation step)
  std::string ply =
      "ply\nformat binary_little_endian 1.0\nelement vertex 8\nproperty float x\nproperty float "
      "y\nproperty float z\nelement face 6\nproperty list uchar int vertex_indices\nend_header\n";
  for (int i = 0; i < 8; ++i)
    for (int a = 0; a < 3; ++a) {
      const float x = (i >> (2 - a) & 1) ? 0.2f : 0.0f;
      ply.append(reinterpret_cast<const char*>(&x), sizeof x);
    }
  ply.append(6, '\0');
  const std::pair<std::string, std::string> cases[] = {
      {off_truncated, "off"}, {off_faces_without_indices, "off"}, {ply, "ply"}};
  for (const auto& c : cases) {
    EXPECT_TRUE(ThrowsError(
        [&] { model_points_from_mesh_memory(c.first.data(), c.first.size(), c.second, 0.05); },
        ErrorCode::kParseError, "mesh in memory"))
        << c.second;
    const std::string path =
        testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_malformed." + c.second;
    std::ofstream(path, std::ios::binary).write(c.first.data(), c.first.size());
    EXPECT_TRUE(
        ThrowsError([&] { model_points_from_mesh(path, 0.05); }, ErrorCode::kParseError, path))
        << c.second;
  }
}

TEST(ModelPoints, FromMemoryMatchesTriangles) {
  std::vector<float> v;
  std::vector<std::int32_t> f;
  box_mesh(0.04, 0.06, 0.08, v, f);
  std::string obj;
  for (std::size_t i = 0; i < v.size(); i += 3)
    obj += "v " + std::to_string(v[i]) + " " + std::to_string(v[i + 1]) + " " +
           std::to_string(v[i + 2]) + "\n";
  for (std::size_t i = 0; i < f.size(); i += 3)
    obj += "f " + std::to_string(f[i] + 1) + " " + std::to_string(f[i + 1] + 1) + " " +
           std::to_string(f[i + 2] + 1) + "\n";
  const ModelPoints expect = model_points_from_triangles(v, f, 0.01);
  for (const char* hint : {"obj", ""}) {
    const ModelPoints m = model_points_from_mesh_memory(obj.data(), obj.size(), hint, 0.01);
    ASSERT_EQ(m.size(), expect.size()) << hint;
    for (std::int64_t i = 0; i < m.size(); ++i) {
      EXPECT_NEAR(m.sdf[i], expect.sdf[i], 1e-6);
      for (int a = 0; a < 3; ++a) EXPECT_NEAR(m.points[3 * i + a], expect.points[3 * i + a], 1e-6);
    }
  }
  EXPECT_TRUE(ThrowsError([&] { model_points_from_mesh_memory(nullptr, 10, "obj", 0.01); },
                          ErrorCode::kInvalidArgument, "data"));
  EXPECT_TRUE(ThrowsError([&] { model_points_from_mesh_memory(obj.data(), 0, "obj", 0.01); },
                          ErrorCode::kInvalidArgument, "data"));
  EXPECT_TRUE(
      ThrowsError([&] { model_points_from_mesh_memory(obj.data(), obj.size(), "../obj", 0.01); },
                  ErrorCode::kInvalidArgument, "format_hint"));
  EXPECT_TRUE(ThrowsError([&] { model_points_from_mesh_memory(obj.data(), obj.size(), "obj", -1); },
                          ErrorCode::kInvalidArgument, "pitch"));
  const std::string junk = "not a mesh at all";
  EXPECT_TRUE(
      ThrowsError([&] { model_points_from_mesh_memory(junk.data(), junk.size(), "obj", 0.01); },
                  ErrorCode::kParseError, "mesh in memory"));
}

// A COLLADA file whose asset says Z_UP loads with its coordinates as authored: assimp's loader
// turned it Y-up with a root rotation ((x, y, z) -> (x, z, -y)), so a box 0.06 m along y and
// 0.08 m along z came out 0.08 along y and 0.06 along z below the xz plane (a review finding;
// URDF meshes are commonly Blender-exported Z_UP .dae). A directory is kIoError, as a missing
// file (it "opened" as an ifstream and failed later as kParseError).
TEST(ObjectModel, ColladaZUpKeepsTheAuthoredAxesAndADirectoryIsAnIoError) {
  std::vector<float> v;
  std::vector<std::int32_t> f;
  box_mesh(0.04, 0.06, 0.08, v, f);
  std::string pos, idx;
  for (float x : v) pos += std::to_string(x) + " ";
  for (std::int32_t i : f) idx += std::to_string(i) + " ";
  const std::string dae =
      "<?xml version=\"1.0\" encoding=\"utf-8\"?>\n"
      "<COLLADA xmlns=\"http://www.collada.org/2005/11/COLLADASchema\" version=\"1.4.1\">\n"
      "<asset><unit name=\"meter\" meter=\"1\"/><up_axis>Z_UP</up_axis></asset>\n"
      "<library_geometries><geometry id=\"g\" name=\"g\"><mesh>\n"
      "<source id=\"p\"><float_array id=\"pa\" count=\"" +
      std::to_string(v.size()) + "\">" + pos +
      "</float_array><technique_common><accessor source=\"#pa\" count=\"" +
      std::to_string(v.size() / 3) +
      "\" stride=\"3\"><param name=\"X\" type=\"float\"/><param name=\"Y\" type=\"float\"/>"
      "<param name=\"Z\" type=\"float\"/></accessor></technique_common></source>\n"
      "<vertices id=\"v\"><input semantic=\"POSITION\" source=\"#p\"/></vertices>\n"
      "<triangles count=\"" +
      std::to_string(f.size() / 3) +
      "\"><input semantic=\"VERTEX\" source=\"#v\" offset=\"0\"/><p>" + idx +
      "</p></triangles>\n</mesh></geometry></library_geometries>\n"
      "<library_visual_scenes><visual_scene id=\"s\"><node id=\"n\"><instance_geometry "
      "url=\"#g\"/></node></visual_scene></library_visual_scenes>\n"
      "<scene><instance_visual_scene url=\"#s\"/></scene></COLLADA>\n";
  const ModelPoints expect = model_points_from_triangles(v, f, 0.01);
  const ModelPoints m = model_points_from_mesh_memory(dae.data(), dae.size(), "dae", 0.01);
  ASSERT_GT(expect.size(), 10);
  ASSERT_EQ(m.size(), expect.size());
  float hi[3] = {-1e9f, -1e9f, -1e9f}, ehi[3] = {-1e9f, -1e9f, -1e9f};
  for (std::int64_t i = 0; i < m.size(); ++i) {
    EXPECT_NEAR(m.sdf[i], expect.sdf[i], 1e-6);
    for (int a = 0; a < 3; ++a) {
      EXPECT_NEAR(m.points[3 * i + a], expect.points[3 * i + a], 1e-6);
      hi[a] = std::max(hi[a], m.points[3 * i + a]);
      ehi[a] = std::max(ehi[a], expect.points[3 * i + a]);
    }
  }
  for (int a = 0; a < 3; ++a) EXPECT_NEAR(hi[a], ehi[a], 1e-6) << a;
  EXPECT_TRUE(ThrowsError([&] { model_points_from_mesh(testing::TempDir(), 0.01); },
                          ErrorCode::kIoError, "cannot open mesh"));
}

namespace {

std::string base64(const std::string& in) {
  static const char* k = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  std::string out;
  std::size_t i = 0;
  for (; i + 2 < in.size(); i += 3) {
    const unsigned v = (static_cast<unsigned char>(in[i]) << 16) |
                       (static_cast<unsigned char>(in[i + 1]) << 8) |
                       static_cast<unsigned char>(in[i + 2]);
    for (int s = 18; s >= 0; s -= 6) out += k[(v >> s) & 63];
  }
  if (i < in.size()) {
    unsigned v = static_cast<unsigned char>(in[i]) << 16;
    if (i + 1 < in.size()) v |= static_cast<unsigned char>(in[i + 1]) << 8;
    out += k[(v >> 18) & 63];
    out += k[(v >> 12) & 63];
    out += i + 1 < in.size() ? k[(v >> 6) & 63] : '=';
    out += '=';
  }
  return out;
}

// A glTF 2.0 scene whose `nodes` nodes all instance one mesh of `vertices` distinct vertices
// (unindexed triangles), in one JSON string with the buffer as a data URI.
std::string instanced_gltf(int nodes, int vertices) {
  std::string buf(static_cast<std::size_t>(vertices) * 12, '\0');
  for (int i = 0; i < vertices; ++i) {
    const float p[3] = {1e-4f * i, i % 3 == 1 ? 0.01f : 0.0f, i % 3 == 2 ? 0.01f : 0.0f};
    std::memcpy(&buf[static_cast<std::size_t>(i) * 12], p, 12);
  }
  std::string j = R"({"asset":{"version":"2.0"},"scene":0,"scenes":[{"nodes":[)";
  for (int n = 0; n < nodes; ++n) j += (n ? "," : "") + std::to_string(n);
  j += R"(]}],"nodes":[)";
  for (int n = 0; n < nodes; ++n) j += n ? R"(,{"mesh":0})" : R"({"mesh":0})";
  j += R"(],"meshes":[{"primitives":[{"attributes":{"POSITION":0},"mode":4}]}],)";
  j += R"("accessors":[{"bufferView":0,"componentType":5126,"count":)" + std::to_string(vertices) +
       R"(,"type":"VEC3","min":[0,0,0],"max":[)" + std::to_string(1e-4 * vertices) +
       R"(,0.01,0.01]}],"bufferViews":[{"buffer":0,"byteLength":)" + std::to_string(buf.size()) +
       R"(}],"buffers":[{"byteLength":)" + std::to_string(buf.size()) +
       R"(,"uri":"data:application/octet-stream;base64,)" + base64(buf) + R"("}]})";
  return j;
}

}  // namespace

// A small file whose nodes instance one mesh thousands of times is refused before its triangles
// are collected (they held 2^26+ vertices: about 0.8 GB, then int32 indices past 2^31 on bigger
// trees; found by a review). The same mesh instanced twice is read and collected: its flat strip
// then holds no voxel centre, which is the voxelization's error, not the bound's.
TEST(ModelPoints, InstancedMeshBeyondTheVertexBoundIsRefused) {
  const std::string few = instanced_gltf(2, 16386);
  EXPECT_TRUE(
      ThrowsError([&] { model_points_from_mesh_memory(few.data(), few.size(), "gltf", 0.002); },
                  ErrorCode::kInvalidArgument, "no voxel centre"));
  const std::string many = instanced_gltf(4096, 16386);  // 67,117,056 vertices > 2^26
  EXPECT_LT(many.size(), 400000u);
  EXPECT_TRUE(
      ThrowsError([&] { model_points_from_mesh_memory(many.data(), many.size(), "gltf", 0.002); },
                  ErrorCode::kResourceLimit, std::vector<std::string>{"mesh in memory", "2^26"}));
}

// The SDF's ring search over the triangle buckets visits only each ring's shell; distances up to
// several rings away must still be exact (box faces are the nearest triangles).
TEST(ModelPoints, BoxSdfExactAcrossManyRings) {
  std::vector<float> v;
  std::vector<std::int32_t> f;
  const double a = 0.375, b = 0.5, c = 0.625, pitch = 0.03125;  // exact in float
  box_mesh(a, b, c, v, f);
  const ModelPoints m = model_points_from_triangles(v, f, pitch);
  ASSERT_EQ(m.size(), 12 * 16 * 20);
  double deepest = 0;
  for (std::int64_t i = 0; i < m.size(); ++i) {
    const double x = m.points[3 * i], y = m.points[3 * i + 1], z = m.points[3 * i + 2];
    const double d = std::min({x, a - x, y, b - y, z, c - z});
    ASSERT_NEAR(m.sdf[i], d, 1e-6) << i;
    deepest = std::max(deepest, d);
  }
  EXPECT_GT(deepest, 0.15);  // beyond 2 bucket cells (2 pitch = 6.25 cm each) from every face
}

TEST(Icp, RecoversAPerturbedPose) {
  // surface samples of a box (6 x 8 x 10 cm): model at 4 mm spacing, observation at 2 mm
  auto samples = [](double s) {
    std::vector<float> pts;
    const double e[3] = {0.06, 0.08, 0.10};
    for (int ax = 0; ax < 3; ++ax)
      for (int side = 0; side < 2; ++side) {
        const int u = (ax + 1) % 3, w = (ax + 2) % 3;
        for (double p = 0; p <= e[u] + 1e-9; p += s)
          for (double q = 0; q <= e[w] + 1e-9; q += s) {
            double x[3];
            x[ax] = side ? e[ax] : 0;
            x[u] = p;
            x[w] = q;
            pts.insert(pts.end(), {float(x[0] - 0.03), float(x[1] - 0.04), float(x[2] - 0.05)});
          }
      }
    return pts;
  };
  std::vector<float> pts = samples(0.004);
  const std::vector<float> dense = samples(0.002);
  const std::int64_t n = static_cast<std::int64_t>(pts.size() / 3);
  const Eigen::Vector4d q_true =
      quat(Eigen::AngleAxisd(0.4, Eigen::Vector3d(1, 2, 3).normalized()));
  // Also far from the world origin: point-to-plane was linearised about the origin and stopped
  // converging at 10 m (found by a review); the updates are now taken about the points' centroid.
  std::vector<float> obs;
  std::int64_t nobs = 0;
  Eigen::Vector4d q_init;
  Eigen::Vector3d t_init;
  for (double offset : {0.0, 10.0, 30.0}) {
    const Eigen::Vector3d t_true =
        Eigen::Vector3d(0.3, -0.1, 0.5) + offset * Eigen::Vector3d(1, 1, 0);
    const Eigen::Matrix3d R =
        Eigen::Quaterniond(q_true[3], q_true[0], q_true[1], q_true[2]).toRotationMatrix();
    nobs = static_cast<std::int64_t>(dense.size() / 3);
    obs.assign(dense.size(), 0.0f);
    for (std::int64_t i = 0; i < nobs; ++i) {
      const Eigen::Vector3d y =
          R * Eigen::Vector3d(dense[3 * i], dense[3 * i + 1], dense[3 * i + 2]) + t_true;
      for (int a = 0; a < 3; ++a) obs[3 * i + a] = float(y[a]);
    }
    const Eigen::Quaterniond dq(Eigen::AngleAxisd(0.08, Eigen::Vector3d(0, 1, 1).normalized()));
    const Eigen::Quaterniond q0 =
        dq * Eigen::Quaterniond(q_true[3], q_true[0], q_true[1], q_true[2]);
    q_init = Eigen::Vector4d(q0.x(), q0.y(), q0.z(), q0.w());
    t_init = t_true + Eigen::Vector3d(0.008, -0.006, 0.005);
    for (bool plane : {true, false}) {
      IcpOptions o;
      o.point_to_plane = plane;
      o.max_iterations = plane ? 50 : 300;  // point-to-point slides slowly along faces
      o.max_correspondence_distance = 0.03;
      const IcpResult r =
          icp(points_view(pts.data(), n), points_view(obs.data(), nobs), q_init, t_init, o);
      const double before = pose_add(points_view(pts.data(), n), q_init, t_init, q_true, t_true);
      const double after =
          pose_add(points_view(pts.data(), n), r.quaternion_xyzw, r.translation, q_true, t_true);
      EXPECT_GT(before, 0.01);
      EXPECT_LT(after, plane ? 1e-3 : 2e-3)
          << (plane ? "point-to-plane" : "point-to-point") << " at " << offset << " m";
      EXPECT_LT(r.rmse, 1.5e-3) << offset;
      if (plane)
        EXPECT_LT(r.iterations, o.max_iterations) << "no convergence at " << offset << " m";
    }
  }
  EXPECT_TRUE(ThrowsError(
      [&] {
        icp(points_view(pts.data(), n), points_view(obs.data(), nobs), Eigen::Vector4d::Zero(),
            t_init);
      },
      ErrorCode::kInvalidArgument, "quaternion"));
}

// One point-to-point step is the least-squares rigid motion of the brute-force correspondences
// (within the distance cap): Eigen::umeyama without scale, independently of icp()'s
// chunked sums and its own SVD.
TEST(Icp, PointToPointStepEqualsUmeyamaOfBruteForceMatches) {
  std::mt19937 rng(11);
  std::uniform_real_distribution<double> U(-0.05, 0.05);
  std::normal_distribution<double> N(0.0, 0.003);
  for (int trial = 0; trial < 3; ++trial) {
    std::vector<float> model, obs;
    std::vector<Eigen::Vector3d> Y;
    for (int i = 0; i < 1500; ++i) {  // a curved surface patch (trial 2: a plane)
      const double x = U(rng), y = U(rng), z = trial == 2 ? 0.0 : 8.0 * (x * x - 0.5 * y * y);
      Y.emplace_back(x + 0.02, y - 0.01, z);
      obs.insert(obs.end(), {float(Y.back().x()), float(Y.back().y()), float(Y.back().z())});
    }
    for (int i = 0; i < 700; ++i) {
      const Eigen::Vector3d& y = Y[(i * 13) % Y.size()];
      model.insert(model.end(),
                   {float(y.x() + N(rng)), float(y.y() + N(rng)), float(y.z() + N(rng))});
    }
    const Eigen::Quaterniond q0(
        Eigen::AngleAxisd(0.02 * (trial + 1), Eigen::Vector3d(1, -2, 0.5).normalized()));
    const Eigen::Vector3d t0(0.004, -0.003, 0.002 * trial);
    IcpOptions o;
    o.point_to_plane = false;
    o.max_iterations = 1;
    o.max_correspondence_distance = 0.01;
    const IcpResult r = icp(points_view(model.data(), 700), points_view(obs.data(), 1500),
                            Eigen::Vector4d(q0.x(), q0.y(), q0.z(), q0.w()), t0, o);
    ASSERT_EQ(r.iterations, 1);
    // the expected step
    const Eigen::Matrix3d R0 = q0.toRotationMatrix();
    std::vector<Eigen::Vector3d> src, dst;
    for (int i = 0; i < 700; ++i) {
      const Eigen::Vector3d p =
          R0 * Eigen::Vector3d(model[3 * i], model[3 * i + 1], model[3 * i + 2]) + t0;
      double best = std::numeric_limits<double>::infinity();
      int arg = -1;
      for (std::size_t j = 0; j < Y.size(); ++j) {
        const Eigen::Vector3d y(obs[3 * j], obs[3 * j + 1], obs[3 * j + 2]);
        const double d = (y - p).squaredNorm();
        if (d < best) best = d, arg = static_cast<int>(j);
      }
      if (best > 0.01 * 0.01) continue;
      src.push_back(p);
      dst.emplace_back(obs[3 * arg], obs[3 * arg + 1], obs[3 * arg + 2]);
    }
    ASSERT_GT(src.size(), 100u);
    ASSERT_LT(src.size(), 700u);  // the cap matters
    Eigen::Matrix<double, 3, Eigen::Dynamic> S(3, src.size()), D(3, src.size());
    for (std::size_t i = 0; i < src.size(); ++i) S.col(i) = src[i], D.col(i) = dst[i];
    const Eigen::Matrix4d T = Eigen::umeyama(S, D, false);
    const Eigen::Matrix3d R1 = T.topLeftCorner<3, 3>() * R0;
    const Eigen::Vector3d t1 = T.topLeftCorner<3, 3>() * t0 + T.topRightCorner<3, 1>();
    const Eigen::Quaterniond qr(r.quaternion_xyzw[3], r.quaternion_xyzw[0], r.quaternion_xyzw[1],
                                r.quaternion_xyzw[2]);
    EXPECT_LT((qr.toRotationMatrix() - R1).norm(), 1e-9) << trial;
    EXPECT_LT((r.translation - t1).norm(), 1e-9) << trial;
    EXPECT_GT(Eigen::AngleAxisd(T.topLeftCorner<3, 3>()).angle(), 1e-3);  // a real step
  }
}

// The reflection case of the point-to-point step: observed points that are the model's mirror
// image (a thin slab mirrored across its own plane) make the best orthogonal map a reflection;
// the step must be the best proper rotation, as Eigen::umeyama's, with det +1.
TEST(Icp, PointToPointStepTurnsAReflectionIntoARotation) {
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> U(-0.05, 0.05), T(0.0005, 0.0015);
  std::vector<float> model, obs;
  for (int i = 0; i < 400; ++i) {
    const double x = T(rng), y = U(rng), z = U(rng);
    model.insert(model.end(), {float(x), float(y), float(z)});
    obs.insert(obs.end(), {float(-x), float(y), float(z)});  // mirrored across x = 0
  }
  IcpOptions o;
  o.point_to_plane = false;
  o.max_iterations = 1;
  o.max_correspondence_distance = 0.05;
  const IcpResult r = icp(points_view(model.data(), 400), points_view(obs.data(), 400),
                          Eigen::Vector4d(0, 0, 0, 1), Eigen::Vector3d::Zero(), o);
  ASSERT_EQ(r.iterations, 1);
  // brute-force matches and their cross-covariance: its determinant is negative here
  Eigen::Matrix<double, 3, Eigen::Dynamic> S(3, 400), D(3, 400);
  for (int i = 0; i < 400; ++i) {
    const Eigen::Vector3d p(model[3 * i], model[3 * i + 1], model[3 * i + 2]);
    double best = std::numeric_limits<double>::infinity();
    int arg = -1;
    for (int j = 0; j < 400; ++j) {
      const double d =
          (Eigen::Vector3d(obs[3 * j], obs[3 * j + 1], obs[3 * j + 2]) - p).squaredNorm();
      if (d < best) best = d, arg = j;
    }
    S.col(i) = p;
    D.col(i) = Eigen::Vector3d(obs[3 * arg], obs[3 * arg + 1], obs[3 * arg + 2]);
  }
  const Eigen::Matrix3d sigma =
      (D.colwise() - D.rowwise().mean()) * (S.colwise() - S.rowwise().mean()).transpose();
  ASSERT_LT(sigma.determinant(), 0.0);  // the case under test
  const Eigen::Matrix4d Tu = Eigen::umeyama(S, D, false);
  const Eigen::Quaterniond q(r.quaternion_xyzw[3], r.quaternion_xyzw[0], r.quaternion_xyzw[1],
                             r.quaternion_xyzw[2]);
  const Eigen::Matrix3d Ru = Tu.topLeftCorner<3, 3>();
  EXPECT_NEAR(Ru.determinant(), 1.0, 1e-12);
  EXPECT_LT((q.toRotationMatrix() - Ru).norm(), 1e-9);
  EXPECT_LT((r.translation - Tu.topRightCorner<3, 1>()).norm(), 1e-9);
}

// Collinear matches (a thin rod) fix the rod's line but not the turn about it. The SVD's
// rotation took an arbitrary turn about the line there (its other singular vectors are
// arbitrary); the step is now the least rotation that aligns the lines.
TEST(Icp, CollinearPointToPointMatchesTakeTheLeastTurn) {
  const Eigen::Vector3d dir = Eigen::Vector3d(1, 2, -0.5).normalized();
  const Eigen::Matrix3d R_true =
      Eigen::AngleAxisd(0.03, Eigen::Vector3d(0.3, -1, 2).normalized()).toRotationMatrix();
  const Eigen::Vector3d t_true(0.001, -0.002, 0.0015);
  std::vector<float> model, obs;
  for (int i = 0; i <= 60; ++i) {
    const Eigen::Vector3d y =
        R_true * Eigen::Vector3d(0.1, 0.1, 0.1) + 0.001 * i * (R_true * dir) + t_true;
    const Eigen::Vector3d m = Eigen::Vector3d(0.1, 0.1, 0.1) + 0.001 * i * dir;
    model.insert(model.end(), {float(m.x()), float(m.y()), float(m.z())});
    obs.insert(obs.end(), {float(y.x()), float(y.y()), float(y.z())});
  }
  IcpOptions o;
  o.point_to_plane = false;
  o.max_correspondence_distance = 0.01;
  for (const int iterations : {1, 30}) {
    o.max_iterations = iterations;
    const IcpResult r = icp(points_view(model.data(), 61), points_view(obs.data(), 61),
                            Eigen::Vector4d(0, 0, 0, 1), Eigen::Vector3d::Zero(), o);
    ASSERT_GE(r.iterations, 1);
    const Eigen::Quaterniond q(r.quaternion_xyzw[3], r.quaternion_xyzw[0], r.quaternion_xyzw[1],
                               r.quaternion_xyzw[2]);
    const Eigen::Matrix3d R = q.toRotationMatrix();
    // the rod's direction is aligned (up to the matching's own error) ...
    EXPECT_GT((R * dir).dot(R_true * dir), std::cos(0.01)) << iterations;
    // ... and the turn is no larger than needed: at most the true rotation's angle (0.03 rad),
    // not a turn about the rod
    EXPECT_LT(Eigen::AngleAxisd(R).angle(), 0.0301) << iterations;
  }
}

// Observed points whose neighbours lie on a line (a wire) have no normal: point-to-plane gets
// no constraint from them and leaves the pose where it is. Arbitrary PCA normals (some vector
// of the null space) moved it.
TEST(Icp, PointToPlaneTakesNoConstraintFromPointsWithoutANormal) {
  const Eigen::Vector3d dir = Eigen::Vector3d(1, 2, -0.5).normalized();
  std::vector<float> model, obs;
  for (int i = 0; i <= 60; ++i) {
    const Eigen::Vector3d m = Eigen::Vector3d(0.1, 0.1, 0.1) + 0.001 * i * dir;
    const Eigen::Vector3d y = m + Eigen::Vector3d(0.002, -0.001, 0.001);
    model.insert(model.end(), {float(m.x()), float(m.y()), float(m.z())});
    obs.insert(obs.end(), {float(y.x()), float(y.y()), float(y.z())});
  }
  const IcpResult r = icp(points_view(model.data(), 61), points_view(obs.data(), 61),
                          Eigen::Vector4d(0, 0, 0, 1), Eigen::Vector3d::Zero(), IcpOptions{});
  EXPECT_EQ(r.iterations, 0);
  EXPECT_EQ(r.translation, Eigen::Vector3d::Zero());
  EXPECT_EQ(r.quaternion_xyzw, Eigen::Vector4d(0, 0, 0, 1));
  EXPECT_EQ(r.inliers, 61);  // the matches are still counted for the rmse
}

TEST(PoseMetrics, AddAddsAucAccuracy) {
  std::vector<float> p;
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> U(-0.05f, 0.05f);
  for (int i = 0; i < 300; ++i) p.insert(p.end(), {U(rng), U(rng), U(rng)});
  const auto P = points_view(p.data(), 300);
  const Eigen::Vector4d id(0, 0, 0, 1);
  const Eigen::Vector3d z = Eigen::Vector3d::Zero(), d(0.003, 0.004, 0);
  EXPECT_NEAR(pose_add(P, id, z, id, z), 0.0, 1e-12);
  EXPECT_NEAR(pose_add(P, id, z, id, d), 0.005, 1e-9);
  const Eigen::Vector4d r = quat(Eigen::AngleAxisd(0.3, Eigen::Vector3d::UnitZ()));
  EXPECT_LE(pose_add_s(P, r, d, id, z), pose_add(P, r, d, id, z) + 1e-12);
  EXPECT_NEAR(pose_add_s(P, id, z, id, z), 0.0, 1e-12);
  // VOCap (MoreFusion's ycb_video_add_auc): kept errors 0 and 0.05 of 3, accuracies 1/3, 2/3;
  // steps (0, 0.05] at 2/3 and (0.05, 0.1] at 2/3: (0.05 * 2/3 + 0.05 * 2/3) / 0.1 = 2/3 (the
  // exact integral of P(error < th) is 0.5)
  EXPECT_NEAR(pose_auc({0.0, 0.05, 0.2}), 2.0 / 3.0, 1e-12);
  EXPECT_NEAR(pose_auc({0.05}), 1.0, 1e-12);  // one error: 1 from its left end on
  EXPECT_NEAR(pose_auc({0.2, 0.3}), 0.0, 1e-12);
  EXPECT_NEAR(pose_auc({0.02, 0.06}, 0.1), (0.02 * 0.5 + 0.04 * 1.0 + 0.04 * 1.0) / 0.1, 1e-12);
  EXPECT_NEAR(pose_auc({0.06, 0.02}, 0.1), pose_auc({0.02, 0.06}, 0.1), 0.0);  // order-free
  EXPECT_TRUE(ThrowsError(
      [] {
        pose_auc({0.01, -0.001});
      },
      ErrorCode::kInvalidArgument, "negative"));
  EXPECT_NEAR(pose_accuracy({0.0, 0.01, 0.03, 0.019}), 0.75, 1e-12);
  EXPECT_TRUE(ThrowsError([] { pose_auc({}); }, ErrorCode::kInvalidArgument, "errors"));
}

// The grid behind icp() and pose_add_s() must give exactly what a brute-force scan gives,
// ties (equidistant lattice points) and queries far outside the points' box included.
TEST(PointGrid, EqualsBruteForce) {
  using pilekit::detail::PointGrid;
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> U(-0.1, 0.1);
  for (int trial = 0; trial < 5; ++trial) {
    std::vector<Eigen::Vector3d> pts;
    if (trial == 4) {  // one point, three times: a zero extent (cells of 1e-9 m)
      pts.assign(3, Eigen::Vector3d(0.01, 0.02, 0.03));
    } else if (trial == 0) {  // lattice: many exact ties
      for (int i = 0; i < 12; ++i)
        for (int j = 0; j < 12; ++j)
          for (int k = 0; k < 3; ++k) pts.emplace_back(0.01 * i, 0.01 * j, 0.01 * k);
    } else if (trial == 1) {  // duplicates
      for (int i = 0; i < 200; ++i) pts.emplace_back(0.001 * (i % 7), 0.0, 0.002 * (i % 3));
    } else {
      for (int i = 0; i < 1500 * trial; ++i) pts.emplace_back(U(rng), U(rng), 0.2 * U(rng));
    }
    const PointGrid grid(pts, trial == 3 ? 0.05 : 0.0);
    std::vector<std::pair<double, std::uint32_t>> got;
    for (int qi = 0; qi < 300; ++qi) {
      Eigen::Vector3d q(U(rng), U(rng), U(rng));
      if (qi % 10 == 0) q *= 100.0;  // far outside (cells beyond the int range for trial 4)
      if (qi % 10 == 1) q = pts[qi % pts.size()] + Eigen::Vector3d(0.005, 0, 0);  // on ties
      if (qi % 10 >= 2 && qi % 10 <= 5)  // near a point, as ICP's queries (a cell or less away)
        q = pts[(qi * 7919) % pts.size()] +
            0.02 * (qi % 10 - 1) * Eigen::Vector3d(U(rng), U(rng), U(rng));
      std::vector<std::pair<double, std::uint32_t>> all;
      for (std::size_t j = 0; j < pts.size(); ++j)
        all.emplace_back((pts[j] - q).squaredNorm(), static_cast<std::uint32_t>(j));
      std::sort(all.begin(), all.end());
      const auto nn = grid.nearest(q);
      ASSERT_EQ(nn.first, static_cast<std::int64_t>(all[0].second)) << trial << " " << qi;
      ASSERT_EQ(nn.second, all[0].first);
      const double r2 = 0.015 * 0.015;
      const auto within = grid.nearest(q, r2);
      ASSERT_EQ(within.first, all[0].first <= r2 ? static_cast<std::int64_t>(all[0].second) : -1);
      // With a search hint (ICP passes the previous match): the same answer for any hint, the
      // nearest point itself, a point tied with it, a far one, none, and with the radius cap.
      for (std::int64_t hint :
           {std::int64_t{-1}, static_cast<std::int64_t>(all[0].second),
            static_cast<std::int64_t>(all[std::min<std::size_t>(1, all.size() - 1)].second),
            static_cast<std::int64_t>(all[all.size() / 2].second),
            static_cast<std::int64_t>(all.back().second),
            // the match of a query 1 mm away (ICP's previous iteration)
            grid.nearest(q + Eigen::Vector3d(0.001, -0.0005, 0.0002)).first}) {
        const auto h = grid.nearest(q, hint);
        ASSERT_EQ(h.first, nn.first) << trial << " " << qi << " hint " << hint;
        ASSERT_EQ(h.second, nn.second);
        const auto hw = grid.nearest(q, hint, r2);
        ASSERT_EQ(hw.first, within.first) << trial << " " << qi << " hint " << hint;
      }
      for (int k : {1, 10, 37}) {
        grid.knn(q, k, got);
        ASSERT_EQ(got.size(), std::min<std::size_t>(k, all.size()));
        for (std::size_t m = 0; m < got.size(); ++m) ASSERT_EQ(got[m], all[m]) << k << " " << m;
      }
    }
  }
}
