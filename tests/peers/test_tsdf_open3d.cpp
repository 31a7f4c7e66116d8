// TsdfVolume vs Open3D 0.16's legacy UniformTSDFVolume on the real 7-Scenes frames: tsdf values
// on voxels both observe, and mesh-to-mesh distances (mean, 95th percentile) <= 0.5 voxel.
// Open3D's legacy volume measures the sdf along the pixel's ray (as SdfMode::kAlongRay, with the
// pixel-centre ray length instead of the voxel's), has no weight cap, and updates every voxel of
// its box (not only those of blocks near the surface), so only voxels both observe are compared.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <numeric>

#include "pilekit/pilekit.hpp"
#include "support/data.hpp"

#ifdef PILEKIT_HAVE_OPEN3D
#include <open3d/Open3D.h>
#endif

namespace pilekit {
namespace {

#ifdef PILEKIT_HAVE_OPEN3D
double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[static_cast<std::size_t>(q * (v.size() - 1))];
}

// distances from each point of `a` to the surface sampled densely from mesh `b`
std::vector<double> to_surface(const std::vector<Eigen::Vector3d>& a,
                               open3d::geometry::TriangleMesh& b) {
  auto samples = b.SamplePointsUniformly(std::max<std::size_t>(20 * b.vertices_.size(), 1000));
  open3d::geometry::KDTreeFlann tree(*samples);
  std::vector<double> d;
  d.reserve(a.size());
  std::vector<int> idx(1);
  std::vector<double> d2(1);
  for (const Eigen::Vector3d& p : a)
    if (tree.SearchKNN(p, 1, idx, d2) == 1) d.push_back(std::sqrt(d2[0]));
  return d;
}
#endif

TEST(TsdfOpen3D, SevenScenesSdfAndMesh) {
#ifndef PILEKIT_HAVE_OPEN3D
  GTEST_SKIP() << "Open3D not found at configure time";
#else
  const std::string dir = testdata::sevenscenes_dir();
  if (dir.empty()) GTEST_SKIP() << "7-Scenes frames not found under " << testdata::data_dir();
  const auto frames = testdata::load_rgbd_folder(dir, 12);
  const CameraIntrinsics K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
  const double voxel = 0.01, trunc = 0.04, depth_max = 3.0;
  const int res = 320;
  // box around the first camera, extended along its view
  const Eigen::Vector3d c0 = frames[0].T_W_C * Eigen::Vector3d(0, 0, 1.5);
  const Eigen::Vector3d origin = c0 - Eigen::Vector3d::Constant(res * voxel / 2);

  open3d::pipelines::integration::UniformTSDFVolume o3d(
      res * voxel, res, trunc, open3d::pipelines::integration::TSDFVolumeColorType::NoColor,
      origin);
  TsdfConfig c;
  c.storage = TsdfStorage::kBlockSparse;
  c.voxel_size = voxel;
  c.truncation = trunc;
  c.max_weight = 65535;
  c.sdf_mode = SdfMode::kAlongRay;
  c.origin = origin;
  c.max_depth = depth_max;
  TsdfVolume vol(c);
  const open3d::camera::PinholeCameraIntrinsic intr(640, 480, K.fx, K.fy, K.cx, K.cy);
  for (const auto& f : frames) {
    open3d::geometry::Image depth, color;
    depth.Prepare(f.cols, f.rows, 1, 2);
    std::memcpy(depth.data_.data(), f.depth.data(), f.depth.size() * 2);
    color.Prepare(f.cols, f.rows, 3, 1);
    auto rgbd = open3d::geometry::RGBDImage::CreateFromColorAndDepth(color, depth, 1000.0,
                                                                     depth_max, false);
    o3d.Integrate(*rgbd, intr, f.T_W_C.inverse().matrix());
    TsdfFrame tf;
    tf.depth = DepthImage(f.view(), 0.001);
    tf.intrinsics = K;
    tf.T_W_C = f.T_W_C;
    vol.integrate(tf);
  }
  // tsdf on voxels both observe
  const std::vector<Eigen::Vector2d> o3d_tsdf = o3d.ExtractVolumeTSDF();
  std::vector<double> diff;
  std::int64_t ours = 0, both = 0, weight_equal = 0;
  TsdfVoxelValue v;
  for (int x = 0; x < res; ++x)
    for (int y = 0; y < res; ++y)
      for (int z = 0; z < res; ++z) {
        if (!vol.voxel(Eigen::Vector3i(x, y, z), &v) || v.weight == 0) continue;
        ++ours;
        const Eigen::Vector2d& o = o3d_tsdf[o3d.IndexOf(x, y, z)];
        if (o[1] == 0) continue;
        ++both;
        weight_equal += o[1] == v.weight;
        diff.push_back(std::fabs(o[0] - v.tsdf));
      }
  const double mean_diff = std::accumulate(diff.begin(), diff.end(), 0.0) / diff.size();
  RecordProperty("tsdf_mean_abs_diff", std::to_string(mean_diff));
  std::printf(
      "voxels: ours %lld, both %lld, equal weight %.2f %%; |tsdf diff| mean %.4f, p95 "
      "%.4f, p99 %.4f (normalised units)\n",
      static_cast<long long>(ours), static_cast<long long>(both), 100.0 * weight_equal / both,
      mean_diff, percentile(diff, 0.95), percentile(diff, 0.99));
  ASSERT_GT(both, 100000);
  EXPECT_GT(both, ours * 95 / 100);
  EXPECT_LT(mean_diff, 0.02);
  EXPECT_LT(percentile(diff, 0.95), 0.05);

  // meshes
  const TsdfMesh m = vol.extract_mesh();
  auto om = o3d.ExtractTriangleMesh();
  ASSERT_GT(m.vertex_count(), 10000u);
  ASSERT_GT(om->vertices_.size(), 10000u);
  open3d::geometry::TriangleMesh mine;
  for (std::size_t i = 0; i < m.vertex_count(); ++i)
    mine.vertices_.emplace_back(m.vertices[3 * i], m.vertices[3 * i + 1], m.vertices[3 * i + 2]);
  for (std::size_t t = 0; t < m.triangle_count(); ++t)
    mine.triangles_.emplace_back(m.triangles[3 * t], m.triangles[3 * t + 1],
                                 m.triangles[3 * t + 2]);
  // ours -> Open3D everywhere; Open3D -> ours where our volume observed the vertex's voxel (Open3D
  // also meshes its far-from-surface voxels, which we never touch)
  const std::vector<double> d1 = to_surface(mine.vertices_, *om);
  std::vector<Eigen::Vector3d> theirs;
  for (const Eigen::Vector3d& p : om->vertices_) {
    const Eigen::Vector3i i = ((p - origin) / voxel).array().floor().cast<int>();
    if (vol.voxel(i, &v) && v.weight > 0) theirs.push_back(p);
  }
  const std::vector<double> d2 = to_surface(theirs, mine);
  const double m1 = std::accumulate(d1.begin(), d1.end(), 0.0) / d1.size();
  const double m2 = std::accumulate(d2.begin(), d2.end(), 0.0) / d2.size();
  std::printf(
      "mesh: ours %zu vertices, Open3D %zu (%zu in our observed voxels); ours->O3D mean "
      "%.4f p95 %.4f voxel; O3D->ours mean %.4f p95 %.4f voxel\n",
      m.vertex_count(), om->vertices_.size(), theirs.size(), m1 / voxel,
      percentile(d1, 0.95) / voxel, m2 / voxel, percentile(d2, 0.95) / voxel);
  EXPECT_LE(m1, 0.5 * voxel);
  EXPECT_LE(percentile(d1, 0.95), 0.5 * voxel);
  EXPECT_LE(m2, 0.5 * voxel);
  EXPECT_LE(percentile(d2, 0.95), 0.5 * voxel);
#endif
}

}  // namespace
}  // namespace pilekit
