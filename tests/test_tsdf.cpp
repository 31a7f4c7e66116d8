// TsdfVolume: analytic scenes (plane, sphere), the scalar reference, dense == sparse,
// de-integration, clearing, meshing, ray casting, save/load, crash safety, bad input.
#include <gtest/gtest.h>
#include <hwy/targets.h>
#include <signal.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <functional>
#include <map>
#include <random>
#include <thread>

#include "backends/cpu/cpu_info.hpp"
#include "kernels/tsdf.hpp"
#include "pilekit/pilekit.hpp"
#include "reference/tsdf_reference.hpp"
#include "support/data.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"
#include "support/simd_targets.hpp"

namespace pilekit {
namespace {

using testdata::ThrowsError;

constexpr int kRows = 120, kCols = 160;
const CameraIntrinsics kK{150.0, 150.0, 79.5, 59.5};

// Sphere (centre c, radius r) in front of a plane z = plane_z, seen from T_W_C: float depth.
std::vector<float> render_sphere(const Transform& T_W_C, const Eigen::Vector3d& c, double r,
                                 double plane_z = 1e9) {
  std::vector<float> depth(kRows * kCols, 0.0f);
  const Eigen::Vector3d o = T_W_C.translation();
  for (int v = 0; v < kRows; ++v)
    for (int u = 0; u < kCols; ++u) {
      const Eigen::Vector3d rc((u - kK.cx) / kK.fx, (v - kK.cy) / kK.fy, 1.0);
      const Eigen::Vector3d d = T_W_C.linear() * rc;  // t along d gives camera depth t
      double best = 1e18;
      const Eigen::Vector3d oc = o - c;
      const double a = d.dot(d), b = 2 * oc.dot(d), cc = oc.dot(oc) - r * r;
      const double disc = b * b - 4 * a * cc;
      if (disc >= 0) {
        const double t = (-b - std::sqrt(disc)) / (2 * a);
        if (t > 0) best = t;
      }
      if (std::fabs(d.z()) > 1e-9) {
        const double t = (plane_z - o.z()) / d.z();
        if (t > 0 && t < best) best = t;
      }
      if (best < 100) depth[v * kCols + u] = static_cast<float>(best);
    }
  return depth;
}

TsdfFrame frame_of(const std::vector<float>& depth, const Transform& T) {
  TsdfFrame f;
  f.depth = DepthImage(image_view<const float>(depth.data(), kRows, kCols));
  f.intrinsics = kK;
  f.T_W_C = T;
  return f;
}

TsdfConfig small_config(TsdfStorage storage) {
  TsdfConfig c;
  c.storage = storage;
  c.voxel_size = 0.01;
  c.truncation = 0.04;
  c.origin = Eigen::Vector3d(-0.4, -0.4, 0.2);
  c.dims = {80, 80, 80};
  return c;
}

std::vector<Transform> ring_views(const Eigen::Vector3d& c, int n, double dist) {
  std::vector<Transform> out;
  for (int i = 0; i < n; ++i) {
    const double a = 2 * M_PI * i / n;
    const Eigen::Vector3d eye =
        c + Eigen::Vector3d(dist * std::sin(a), 0.3 * dist * std::cos(3 * a), -dist * std::cos(a));
    out.push_back(testdata::look_at(eye, c));
  }
  return out;
}

// every voxel of the volume: index -> value (weight > 0 only)
std::map<std::tuple<int, int, int>, TsdfVoxelValue> observed_voxels(const TsdfVolume& vol,
                                                                    const TsdfConfig& c) {
  std::map<std::tuple<int, int, int>, TsdfVoxelValue> m;
  const int lo = -64, hi = 144;
  (void)c;
  TsdfVoxelValue v;
  for (int x = lo; x < hi; ++x)
    for (int y = lo; y < hi; ++y)
      for (int z = lo; z < hi; ++z)
        if (vol.voxel(Eigen::Vector3i(x, y, z), &v) && v.weight > 0) m[{x, y, z}] = v;
  return m;
}

TEST(Tsdf, BytesPerVoxel) {
  TsdfConfig c;
  EXPECT_EQ(TsdfVolume::bytes_per_voxel(c), 8u);
  c.with_color = true;
  EXPECT_EQ(TsdfVolume::bytes_per_voxel(c), 20u);
  c.with_labels = true;
  EXPECT_EQ(TsdfVolume::bytes_per_voxel(c), 24u);
  c.with_color = false;
  EXPECT_EQ(TsdfVolume::bytes_per_voxel(c), 12u);
}

TEST(Tsdf, PlaneSdfValuesAlongZ) {
  for (SdfMode mode : {SdfMode::kAlongZ, SdfMode::kAlongRay}) {
    TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
    c.sdf_mode = mode;
    TsdfVolume vol(c);
    const Transform T = Transform::Identity();
    const double plane = 0.6;
    std::vector<float> depth(kRows * kCols, static_cast<float>(plane));
    vol.integrate(frame_of(depth, T));
    int checked = 0;
    for (int x = 30; x < 50; ++x)
      for (int y = 30; y < 50; ++y)
        for (int z = 0; z < 80; ++z) {
          TsdfVoxelValue v;
          if (!vol.voxel(Eigen::Vector3i(x, y, z), &v) || v.weight == 0) continue;
          const Eigen::Vector3d p =
              c.origin + (Eigen::Vector3d(x, y, z).array() + 0.5).matrix() * c.voxel_size;
          double sdf = plane - p.z();
          if (mode == SdfMode::kAlongRay) sdf *= p.norm() / p.z();
          EXPECT_GE(sdf, -c.truncation - 1e-6);
          EXPECT_NEAR(v.tsdf, std::min(1.0, sdf / c.truncation), 2e-5) << x << " " << y << " " << z;
          EXPECT_EQ(v.weight, 1.0f);
          ++checked;
        }
    EXPECT_GT(checked, 400 * 4);
  }
}

// The 80^3 reference grid of small_config's dense box, with c's parameters.
reference::TsdfRefGrid reference_grid(const TsdfConfig& c) {
  reference::TsdfRefGrid g;
  g.nx = g.ny = g.nz = 80;
  g.origin = c.origin;
  g.voxel = c.voxel_size;
  g.trunc = c.truncation;
  g.max_weight = c.max_weight;
  g.tsdf.assign(80 * 80 * 80, 0.0);
  g.weight.assign(80 * 80 * 80, 0.0);
  return g;
}

// A float depth image in millimetres, and the 16-bit frame that views it.
std::vector<std::uint16_t> millimetres(const std::vector<float>& depth) {
  std::vector<std::uint16_t> mm(depth.size());
  for (std::size_t i = 0; i < depth.size(); ++i)
    mm[i] = static_cast<std::uint16_t>(std::lround(depth[i] * 1000.0));
  return mm;
}
TsdfFrame mm_frame(const std::vector<std::uint16_t>& mm, const Transform& T) {
  TsdfFrame f;
  f.depth = DepthImage(image_view<const std::uint16_t>(mm.data(), kRows, kCols), 0.001);
  f.intrinsics = kK;
  f.T_W_C = T;
  return f;
}

// Voxels a dense 80^3 volume or the reference observes, and how many of them differ (weight, or
// tsdf by more than 1e-4); every voxel of the box must be allocated.
std::pair<std::int64_t, std::int64_t> compare_with_reference(const TsdfVolume& vol,
                                                             const reference::TsdfRefGrid& g) {
  std::int64_t both = 0, off = 0;
  for (int x = 0; x < 80; ++x)
    for (int y = 0; y < 80; ++y)
      for (int z = 0; z < 80; ++z) {
        TsdfVoxelValue v;
        if (!vol.voxel(Eigen::Vector3i(x, y, z), &v)) {
          ADD_FAILURE() << "voxel " << x << " " << y << " " << z << " is not allocated";
          return {both, off};
        }
        const std::size_t i = g.index(x, y, z);
        if (v.weight == 0 && g.weight[i] == 0) continue;
        ++both;
        if (v.weight != g.weight[i] || std::fabs(v.tsdf - g.tsdf[i]) > 1e-4) ++off;
      }
  return {both, off};
}

TEST(Tsdf, MatchesScalarReference) {
  TsdfConfig c = small_config(TsdfStorage::kDense);
  c.max_weight = 3;  // the cap is hit on the 4th frame
  TsdfVolume vol(c);
  reference::TsdfRefGrid g = reference_grid(c);
  const Eigen::Vector3d centre(0, 0, 0.6);
  for (const Transform& T : ring_views(centre, 5, 0.5)) {
    const std::vector<std::uint16_t> mm = millimetres(render_sphere(T, centre, 0.15));
    vol.integrate(mm_frame(mm, T));
    reference::tsdf_integrate_reference(g, mm, kRows, kCols, kK, T);
  }
  const auto [both, off] = compare_with_reference(vol, g);
  EXPECT_GT(both, 20000);
  // float32 vs double may pick a neighbouring pixel where a voxel projects onto a pixel border
  EXPECT_LE(off, both / 1000) << off << " of " << both;
}

TEST(Tsdf, BlockStrideMatchesTheScalarReference) {
  // Block finding from every 4th pixel of every 4th row: the reference marks the blocks of the
  // band rule from those pixels only and updates their voxels.
  TsdfConfig c = small_config(TsdfStorage::kDense);
  c.block_stride = 4;
  TsdfVolume vol(c), full(small_config(TsdfStorage::kDense));
  reference::TsdfRefGrid g = reference_grid(c);
  const Eigen::Vector3d centre(0, 0, 0.6);
  for (const Transform& T : ring_views(centre, 3, 0.5)) {
    // a sphere and a thin rod close to the camera: a band only some pixels see
    std::vector<float> depth = render_sphere(T, centre, 0.15);
    for (int v = 0; v < kRows; ++v)
      for (int u = 70; u < 72; ++u) depth[v * kCols + u] = 0.35f;
    const std::vector<std::uint16_t> mm = millimetres(depth);
    const TsdfFrame f = mm_frame(mm, T);
    vol.integrate(f);
    full.integrate(f);
    const std::size_t marked =
        reference::tsdf_integrate_reference(g, mm, kRows, kCols, kK, T, 0.001, 4);
    // the same blocks as the rule marks from those pixels (a sparse volume of this frame alone)
    TsdfConfig cs = c;
    cs.storage = TsdfStorage::kBlockSparse;
    TsdfVolume one(cs);
    one.integrate(f);
    EXPECT_EQ(static_cast<std::size_t>(one.block_count()), marked);
  }
  const auto [both, off] = compare_with_reference(vol, g);
  EXPECT_GT(both, 10000);
  EXPECT_LE(off, both / 1000) << off << " of " << both;
  // the stride left blocks out (the rod's bands run through blocks only its pixels mark)
  const auto observed = [](const TsdfVolume& v) {
    std::int64_t n = 0;
    TsdfVoxelValue x;
    for (int i = 0; i < 80 * 80 * 80; ++i)
      n += v.voxel(Eigen::Vector3i(i / 6400, (i / 80) % 80, i % 80), &x) && x.weight > 0;
    return n;
  };
  EXPECT_LT(observed(vol), observed(full));
}

TEST(Tsdf, BlockStrideGivesASubsetOfTheBlocksOnEveryTarget) {
  // One frame: a strided volume holds a subset of the full volume's blocks, with the same voxel
  // values in each (a voxel's update does not depend on which blocks are marked), and the same
  // blocks and voxels on every SIMD target as on the scalar one (which runs the scalar rule);
  // de-integrating the frame leaves every voxel unobserved. Strides 2 and 5 divide the image's
  // 160 columns, 3 and 7 leave a tail.
  if (!testdata::scalar_target_usable()) GTEST_SKIP() << "no HWY_SCALAR target compiled";
  TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
  c.voxel_size = 0.004;  // 3.2 cm blocks, about 10 pixels across at 0.5 m: strides miss some
  c.truncation = 0.016;
  const Eigen::Vector3d centre(0, 0, 0.6);
  const Transform T = ring_views(centre, 2, 0.5)[0];
  const std::vector<float> depth = render_sphere(T, centre, 0.15, 0.85);
  // the voxels of the box around the sphere (the plane behind it is left out of the scan)
  const Eigen::Vector3i lo =
      ((Eigen::Vector3d(-0.16, -0.16, 0.44) - c.origin) / c.voxel_size).array().floor().cast<int>();
  const Eigen::Vector3i hi =
      ((Eigen::Vector3d(0.16, 0.16, 0.76) - c.origin) / c.voxel_size).array().ceil().cast<int>();
  using Voxels = std::map<std::tuple<int, int, int>, TsdfVoxelValue>;
  auto scan = [&](const TsdfVolume& vol) {
    Voxels m;
    TsdfVoxelValue v;
    for (int x = lo.x(); x < hi.x(); ++x)
      for (int y = lo.y(); y < hi.y(); ++y)
        for (int z = lo.z(); z < hi.z(); ++z)
          if (vol.voxel(Eigen::Vector3i(x, y, z), &v) && v.weight > 0) m[{x, y, z}] = v;
    return m;
  };
  auto same = [](const Voxels& a, const Voxels& b) {
    return a.size() == b.size() &&
           std::equal(a.begin(), a.end(), b.begin(), [](const auto& x, const auto& y) {
             return x.first == y.first && std::memcmp(&x.second.tsdf, &y.second.tsdf, 4) == 0 &&
                    x.second.weight == y.second.weight;
           });
  };
  auto run = [&](std::int64_t target, int stride) {
    const testdata::ForceSimdTarget force(target);
    TsdfConfig cs = c;
    cs.block_stride = stride;
    TsdfVolume vol(cs);
    vol.integrate(frame_of(depth, T));
    auto out = std::make_pair(vol.block_count(), scan(vol));
    vol.deintegrate(frame_of(depth, T));
    EXPECT_TRUE(scan(vol).empty()) << "stride " << stride << ": de-integration";
    return out;
  };
  const auto all = run(HWY_SCALAR, 1);
  ASSERT_GT(all.second.size(), 5000u);
  for (int stride : {2, 3, 5, 7}) {
    const auto want = run(HWY_SCALAR, stride);
    EXPECT_LT(want.first, all.first) << "stride " << stride;
    EXPECT_GT(want.first, all.first / 2) << "stride " << stride;
    EXPECT_GT(want.second.size(), all.second.size() / 2) << "stride " << stride;
    for (const auto& kv : want.second) {
      auto it = all.second.find(kv.first);
      ASSERT_NE(it, all.second.end());
      EXPECT_EQ(std::memcmp(&kv.second.tsdf, &it->second.tsdf, 4), 0);
      EXPECT_EQ(kv.second.weight, it->second.weight);
    }
    for (std::int64_t t : testdata::usable_x86_vector_targets()) {
      const auto got = run(t, stride);
      EXPECT_EQ(got.first, want.first) << hwy::TargetName(t) << " stride " << stride;
      EXPECT_TRUE(same(got.second, want.second)) << hwy::TargetName(t) << " stride " << stride;
    }
  }
}

// every voxel of a dense 54^3 volume with weight > 0: index -> value
std::map<std::tuple<int, int, int>, TsdfVoxelValue> box_voxels(const TsdfVolume& vol) {
  std::map<std::tuple<int, int, int>, TsdfVoxelValue> m;
  TsdfVoxelValue v;
  for (int x = 0; x < 54; ++x)
    for (int y = 0; y < 54; ++y)
      for (int z = 0; z < 54; ++z)
        if (vol.voxel(Eigen::Vector3i(x, y, z), &v) && v.weight > 0) m[{x, y, z}] = v;
  return m;
}

// Voxels of `want` missing from `got` or different in any field (tsdf compared bit for bit).
std::int64_t unequal_voxels(const std::map<std::tuple<int, int, int>, TsdfVoxelValue>& want,
                            const std::map<std::tuple<int, int, int>, TsdfVoxelValue>& got) {
  std::int64_t bad = 0;
  for (const auto& kv : want) {
    const auto it = got.find(kv.first);
    if (it == got.end()) {
      ++bad;
      continue;
    }
    const TsdfVoxelValue& x = kv.second;
    const TsdfVoxelValue& y = it->second;
    bad += std::memcmp(&x.tsdf, &y.tsdf, 4) != 0 || x.weight != y.weight || x.r != y.r ||
           x.g != y.g || x.b != y.b || x.label != y.label || x.confidence != y.confidence;
  }
  return bad;
}

TEST(Tsdf, IntegrationBitIdenticalOnEverySimdTarget) {
  // The CPU backend integrates a block with SIMD lanes = voxels; Highway's scalar target runs the
  // per-voxel kernels::tsdf_update_voxel. Every voxel (tsdf, weight, colour, label) must be
  // bit-identical on every compiled target, for both sdf modes and both depth types, with the
  // weight cap hit, then after a de-integration (the scalar path) of one frame.
  // (dense storage, so that every voxel can be compared quickly; the integration loop is the
  // same for both storages)
  for (SdfMode mode : {SdfMode::kAlongRay, SdfMode::kAlongZ}) {
    const bool u16 = mode == SdfMode::kAlongRay;
    {
      TsdfConfig c = small_config(TsdfStorage::kDense);
      c.voxel_size = 0.015;
      c.dims = {54, 54, 54};
      c.sdf_mode = mode;
      c.max_weight = 3;
      c.with_color = true;
      c.with_labels = true;
      c.num_labels = 4;
      const Eigen::Vector3d centre(0, 0, 0.6);
      std::vector<std::vector<float>> depth;
      std::vector<std::vector<std::uint16_t>> mm, labels;
      std::vector<std::vector<std::uint8_t>> rgb;
      const std::vector<Transform> views = ring_views(centre, 5, 0.5);
      for (std::size_t k = 0; k < views.size(); ++k) {
        depth.push_back(render_sphere(views[k], centre, 0.15, 0.85));
        std::vector<std::uint16_t> m(depth.back().size()), l(m.size());
        std::vector<std::uint8_t> col(3 * m.size());
        for (std::size_t i = 0; i < m.size(); ++i) {
          m[i] = static_cast<std::uint16_t>(std::lround(depth.back()[i] * 1000.0));
          l[i] = static_cast<std::uint16_t>((i / 37 + k) % 4);
          for (int ch = 0; ch < 3; ++ch) col[3 * i + ch] = static_cast<std::uint8_t>((i * (ch + 3) + k) % 251);
        }
        mm.push_back(m);
        labels.push_back(l);
        rgb.push_back(col);
      }
      auto frame = [&](std::size_t k) {
        TsdfFrame f = frame_of(depth[k], views[k]);
        if (u16)
          f.depth = DepthImage(image_view<const std::uint16_t>(mm[k].data(), kRows, kCols), 0.001);
        f.color = TensorView<const std::uint8_t, 3>(rgb[k].data(), {kRows, kCols, 3},
                                                 {kCols * 3, 3, 1});
        f.labels = image_view<const std::uint16_t>(labels[k].data(), kRows, kCols);
        return f;
      };
      auto run = [&](std::int64_t target) {
        const testdata::ForceSimdTarget force(target);
        TsdfVolume vol(c);
        for (std::size_t k = 0; k < views.size(); ++k) vol.integrate(frame(k));
        const auto before = box_voxels(vol);
        vol.deintegrate(frame(1));
        return std::make_pair(before, box_voxels(vol));
      };
      const auto want = run(HWY_SCALAR);
      ASSERT_GT(want.first.size(), 5000u);
      // block-sparse: the set of blocks the frames' truncation bands mark (also vectors over
      // pixels) and the mesh must not depend on the target either
      auto sparse = [&](std::int64_t target) {
        const testdata::ForceSimdTarget force(target);
        TsdfConfig cs = c;
        cs.storage = TsdfStorage::kBlockSparse;
        TsdfVolume vol(cs);
        for (std::size_t k = 0; k < views.size(); ++k) vol.integrate(frame(k));
        return std::make_pair(vol.memory_bytes(), vol.extract_mesh().vertices);
      };
      const auto want_sparse = sparse(HWY_SCALAR);
      ASSERT_GT(want_sparse.second.size(), 1000u);
      int ran = 0;
      for (std::int64_t t : testdata::usable_x86_vector_targets()) {
        ++ran;
        const auto got_sparse = sparse(t);
        EXPECT_EQ(got_sparse.first, want_sparse.first) << hwy::TargetName(t) << ": block count";
        EXPECT_TRUE(got_sparse.second == want_sparse.second) << hwy::TargetName(t) << ": mesh";
        const auto got = run(t);
        for (int phase = 0; phase < 2; ++phase) {
          const auto& a = phase ? want.second : want.first;
          const auto& b = phase ? got.second : got.first;
          ASSERT_EQ(a.size(), b.size()) << hwy::TargetName(t);
          EXPECT_EQ(unequal_voxels(a, b), 0) << hwy::TargetName(t) << " mode " << int(mode)
                                             << " u16 " << u16 << " phase " << phase;
        }
      }
      EXPECT_GE(ran, 1) << "no SIMD target compiled and supported";
    }
  }
}

TEST(Tsdf, DepthRowsTooFarApartForGathersAreReadPerLane) {
  // The vector voxel loop reads float depth with one 32-bit-indexed gather per vector; when
  // rows x row stride reaches 2^31 elements it reads each lane's pixel instead. That path needs
  // an image spanning 8 GiB of addresses: the rows here lie 2^31 / rows elements (rounded up to
  // whole pages) apart in an address range reserved without backing, so only the pages of the
  // 120 rows are touched (under 1 MiB). Every voxel must equal the one the same frames give from
  // a contiguous image, with and without colour and labels, on every target.
  const std::int64_t page = sysconf(_SC_PAGESIZE) / std::int64_t(sizeof(float));
  const std::int64_t stride = ((std::int64_t{1} << 31) / kRows + page) / page * page;
  ASSERT_GE(stride * kRows, std::int64_t{1} << 31);
  const std::size_t bytes = std::size_t(stride) * kRows * sizeof(float);
  void* mem = mmap(nullptr, bytes, PROT_READ | PROT_WRITE,
                   MAP_PRIVATE | MAP_ANONYMOUS | MAP_NORESERVE, -1, 0);
  if (mem == MAP_FAILED) GTEST_SKIP() << "cannot reserve " << bytes << " bytes of addresses";
  struct Unmap {
    void* p;
    std::size_t n;
    ~Unmap() { munmap(p, n); }
  } unmap{mem, bytes};
  float* far_rows = static_cast<float*>(mem);
  TsdfConfig c = small_config(TsdfStorage::kDense);
  c.voxel_size = 0.015;
  c.dims = {54, 54, 54};
  c.max_weight = 3;
  c.with_color = true;
  c.with_labels = true;
  c.num_labels = 4;
  const Eigen::Vector3d centre(0, 0, 0.6);
  const std::vector<Transform> views = ring_views(centre, 4, 0.5);
  std::vector<std::vector<float>> depth;
  std::vector<std::vector<std::uint16_t>> labels;
  std::vector<std::vector<std::uint8_t>> rgb;
  for (std::size_t k = 0; k < views.size(); ++k) {
    depth.push_back(render_sphere(views[k], centre, 0.15, 0.85));
    std::vector<std::uint16_t> l(depth.back().size());
    std::vector<std::uint8_t> col(3 * l.size());
    for (std::size_t i = 0; i < l.size(); ++i) {
      l[i] = static_cast<std::uint16_t>((i / 29 + k) % 4);
      for (int ch = 0; ch < 3; ++ch)
        col[3 * i + ch] = static_cast<std::uint8_t>((i * (ch + 5) + k) % 253);
    }
    labels.push_back(l);
    rgb.push_back(col);
  }
  for (const SdfMode mode : {SdfMode::kAlongRay, SdfMode::kAlongZ})
    for (const bool extras : {false, true}) {
      TsdfConfig cfg = c;
      cfg.sdf_mode = mode;
      cfg.with_color = cfg.with_labels = extras;
      auto run = [&](std::int64_t target, bool far) {
        const testdata::ForceSimdTarget force(target);
        TsdfVolume vol(cfg);
        for (std::size_t k = 0; k < views.size(); ++k) {
          TsdfFrame f = frame_of(depth[k], views[k]);
          if (far) {
            for (int v = 0; v < kRows; ++v)
              std::copy_n(depth[k].data() + v * kCols, kCols, far_rows + v * stride);
            f.depth =
                DepthImage(image_view<const float>(far_rows, kRows, kCols, Device::cpu(), stride));
          }
          if (extras) {
            f.color = TensorView<const std::uint8_t, 3>(rgb[k].data(), {kRows, kCols, 3},
                                                        {kCols * 3, 3, 1});
            f.labels = image_view<const std::uint16_t>(labels[k].data(), kRows, kCols);
          }
          vol.integrate(f);
        }
        return box_voxels(vol);
      };
      int ran = 0;
      for (std::int64_t t : testdata::usable_x86_vector_targets()) {
        ++ran;
        const auto want = run(t, false);
        ASSERT_GT(want.size(), 5000u);
        const auto got = run(t, true);
        ASSERT_EQ(got.size(), want.size()) << hwy::TargetName(t);
        EXPECT_EQ(unequal_voxels(want, got), 0)
            << hwy::TargetName(t) << " mode " << int(mode) << " extras " << extras;
      }
      EXPECT_GE(ran, 1) << "no SIMD target compiled and supported";
    }
}

TEST(Tsdf, BlocksAtTheKeyRangeEdgeDoNotDependOnTheTarget) {
  // Block keys hold coordinates in [-(2^20 - 1), 2^20 - 1) per axis; band samples beyond are
  // dropped. The vector block finding leaves out the per-sample range tests for rows whose
  // samples all lie more than 1024 blocks inside (the scenes of the other tests, whose targets
  // must agree too), so the rows of a scene straddling the edge keep them and must still give
  // the blocks of the scalar rule (kernels::tsdf_pixel_blocks) on every target. The edge runs
  // across the image rows: the rows looking up cross it.
  if (!testdata::scalar_target_usable()) GTEST_SKIP() << "no HWY_SCALAR target compiled";
  TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
  c.max_depth = 1.2;
  const double edge = (kernels::kTsdfBlockLimit - 1) * 8 * c.voxel_size;  // metres from the origin
  c.origin = Eigen::Vector3d(-0.4, -edge + 0.05, 0.2);  // y > 0.05 m is beyond the last block
  const Eigen::Vector3d centre(0, 0, 0.6);
  std::vector<Transform> views;
  for (const double x : {-0.15, 0.0, 0.15})
    views.push_back(testdata::look_at(Eigen::Vector3d(x, -0.25, 0.1), centre));
  auto run = [&](std::int64_t target, const TsdfConfig& cfg) {
    const testdata::ForceSimdTarget force(target);
    TsdfVolume vol(cfg);
    for (const Transform& T : views) vol.integrate(frame_of(render_sphere(T, centre, 0.15), T));
    return std::make_pair(vol.block_count(), vol.extract_mesh().vertices);
  };
  const auto want = run(HWY_SCALAR, c);
  // the edge cut part of the scene away (the same scene with the usual origin has more blocks)
  TsdfConfig usual = small_config(TsdfStorage::kBlockSparse);
  usual.max_depth = c.max_depth;
  ASSERT_GT(want.first, 0);
  EXPECT_LT(want.first, run(HWY_SCALAR, usual).first);
  int ran = 0;
  for (std::int64_t t : testdata::usable_x86_vector_targets()) {
    ++ran;
    const auto got = run(t, c);
    EXPECT_EQ(got.first, want.first) << hwy::TargetName(t);
    EXPECT_TRUE(got.second == want.second) << hwy::TargetName(t) << ": mesh";
  }
  EXPECT_GE(ran, 1) << "no SIMD target compiled and supported";
}

TEST(Tsdf, BlockFindingGivesTheSameBlocksWithPackedAndSeparateComparisons) {
  // The vector block finding compares a sample's block with its neighbours' as one packed key
  // (coordinates mod 1024) when a row's samples, and the row above's, span under 1000 blocks per
  // axis, and as three coordinates otherwise. The same frames must allocate the same blocks, with
  // the same mesh, on every target, equal to the scalar rule, with max_depth 3 m (every row
  // packed), 300 m (none) and a limit at which each view's rows are split between the two. A
  // row's span grows with max_depth at a rate set by its rays' directions: the cameras here have
  // a narrow horizontal field (fx = 600) and are pitched, so the widest axis's span depends on the
  // row. (Only the blocks matter, so the depth images are the sphere renders of other views.) At
  // 5 mm a row's 160 pixels have 5 samples each, so the block buffer (512 entries) fills and is
  // flushed within rows.
  if (!testdata::scalar_target_usable()) GTEST_SKIP() << "no HWY_SCALAR target compiled";
  const CameraIntrinsics K{600.0, 150.0, 79.5, 59.5};
  const Eigen::Vector3d centre(0, 0, 0.6);
  const std::vector<Transform> renders = ring_views(centre, 2, 0.5);
  std::vector<Transform> views(2, Transform::Identity());
  views[0].linear() = Eigen::AngleAxisd(60 * M_PI / 180, Eigen::Vector3d::UnitX()).matrix();
  views[1].linear() = (Eigen::AngleAxisd(30 * M_PI / 180, Eigen::Vector3d::UnitY()) *
                       Eigen::AngleAxisd(-50 * M_PI / 180, Eigen::Vector3d::UnitX()))
                          .matrix();
  views[1].translation() = Eigen::Vector3d(0.1, -0.05, 0.02);
  std::vector<std::vector<float>> depth;
  for (const Transform& T : renders) {
    depth.push_back(render_sphere(T, centre, 0.15, 0.85));
    for (float& d : depth.back())
      if (d > 2.5f) d = 0.0f;  // the same valid pixels under every depth limit
  }
  const TsdfConfig base = small_config(TsdfStorage::kBlockSparse);
  // The depth limit at which row v of a view stops being packed (the library's bound, restated:
  // the samples' box from the corners rx = first / last column, rows v and v - 1, z = 0 and z =
  // max_depth + truncation, in blocks).
  auto row_limit = [&](const Transform& T, double voxel, int v) {
    double widest = 0;
    for (int a = 0; a < 3; ++a) {
      double lo = 0, hi = 0;  // z = 0: the camera centre, relative to itself
      for (const int r : {v, std::max(v - 1, 0)})
        for (const double u : {0.0, double(kCols - 1)}) {
          const Eigen::Vector3d ray((u - K.cx) / K.fx, (r - K.cy) / K.fy, 1.0);
          const double dir = (T.linear() * ray)[a];
          lo = std::min(lo, dir);
          hi = std::max(hi, dir);
        }
      widest = std::max(widest, hi - lo);
    }
    return 1000.0 * (8 * voxel) / widest - base.truncation;
  };
  auto run = [&](std::int64_t target, double voxel, double max_depth, int block_stride) {
    const testdata::ForceSimdTarget force(target);
    TsdfConfig c = base;
    c.voxel_size = voxel;
    c.max_depth = max_depth;
    c.block_stride = block_stride;
    TsdfVolume vol(c);
    for (std::size_t k = 0; k < views.size(); ++k) {
      TsdfFrame f = frame_of(depth[k], views[k]);
      f.intrinsics = K;
      vol.integrate(f);
    }
    return std::make_pair(vol.block_count(), vol.extract_mesh().vertices);
  };
  for (const double voxel : {0.015, 0.005}) {
    // one limit between the rows' limits of both views
    double split_lo = 0, split_hi = 1e9;
    for (const Transform& T : views) {
      std::vector<double> limits;
      for (int v = 0; v < kRows; ++v) limits.push_back(row_limit(T, voxel, v));
      std::sort(limits.begin(), limits.end());
      split_lo = std::max(split_lo, limits[kRows / 4]);
      split_hi = std::min(split_hi, limits[kRows * 3 / 4]);
    }
    ASSERT_LT(1.02 * split_lo, split_hi) << "no depth limit splits both views' rows";
    const double split = 0.5 * (split_lo + split_hi);
    ASSERT_GT(split, 3.0);
    ASSERT_LT(split, 300.0);
    for (const int block_stride : {1, 3}) {
      const auto want = run(HWY_SCALAR, voxel, 3.0, block_stride);
      ASSERT_GT(want.first, 20);
      ASSERT_GT(want.second.size(), 500u);
      int ran = 0;
      for (std::int64_t t : testdata::usable_x86_vector_targets()) {
        ++ran;
        for (const double max_depth : {3.0, split, 300.0}) {
          const auto got = run(t, voxel, max_depth, block_stride);
          EXPECT_EQ(got.first, want.first)
              << hwy::TargetName(t) << " voxel " << voxel << " max_depth " << max_depth
              << " stride " << block_stride;
          EXPECT_TRUE(got.second == want.second)
              << hwy::TargetName(t) << " voxel " << voxel << " max_depth " << max_depth
              << " stride " << block_stride;
        }
      }
      EXPECT_GE(ran, 1) << "no SIMD target compiled and supported";
    }
  }
}

TEST(Tsdf, DenseEqualsSparse) {
  TsdfVolume dense(small_config(TsdfStorage::kDense));
  TsdfVolume sparse(small_config(TsdfStorage::kBlockSparse));
  const Eigen::Vector3d centre(0, 0, 0.6);
  for (const Transform& T : ring_views(centre, 4, 0.45)) {
    const std::vector<float> d = render_sphere(T, centre, 0.12);
    dense.integrate(frame_of(d, T));
    sparse.integrate(frame_of(d, T));
  }
  const auto a = observed_voxels(dense, dense.config());
  const auto b = observed_voxels(sparse, sparse.config());
  ASSERT_GT(a.size(), 10000u);
  ASSERT_EQ(a.size(), b.size());
  for (const auto& kv : a) {
    auto it = b.find(kv.first);
    ASSERT_NE(it, b.end());
    EXPECT_EQ(kv.second.tsdf, it->second.tsdf);
    EXPECT_EQ(kv.second.weight, it->second.weight);
  }
  const TsdfMesh ma = dense.extract_mesh(), mb = sparse.extract_mesh();
  EXPECT_EQ(ma.vertices, mb.vertices);
  EXPECT_EQ(ma.triangles, mb.triangles);
}

TEST(Tsdf, SphereMeshIsOnTheSurfaceAndClosed) {
  for (TsdfStorage s : {TsdfStorage::kDense, TsdfStorage::kBlockSparse}) {
    TsdfConfig c = small_config(s);
    c.sdf_mode = SdfMode::kAlongRay;
    TsdfVolume vol(c);
    const Eigen::Vector3d centre(0.013, -0.007, 0.6);
    const double r = 0.15;
    for (const Transform& T : ring_views(centre, 12, 0.5))
      vol.integrate(frame_of(render_sphere(T, centre, r), T));
    const TsdfMesh m = vol.extract_mesh();
    ASSERT_GT(m.triangle_count(), 1000u);
    std::vector<double> err;
    int bad_normals = 0;
    for (std::size_t i = 0; i < m.vertex_count(); ++i) {
      const Eigen::Vector3d p(m.vertices[3 * i], m.vertices[3 * i + 1], m.vertices[3 * i + 2]);
      err.push_back(std::fabs((p - centre).norm() - r));
      const Eigen::Vector3d n(m.normals[3 * i], m.normals[3 * i + 1], m.normals[3 * i + 2]);
      bad_normals += !(n.dot((p - centre).normalized()) > 0.9);  // outward
    }
    std::sort(err.begin(), err.end());
    // projective sdf is biased at grazing angles: bound the bulk tightly and the tail loosely
    EXPECT_LT(err[err.size() / 2], 0.15 * c.voxel_size);
    EXPECT_LT(err[err.size() * 95 / 100], 0.5 * c.voxel_size);
    EXPECT_LT(err.back(), 1.0 * c.voxel_size);
    EXPECT_LT(bad_normals, static_cast<int>(m.vertex_count() / 50));
    // manifold and consistently wound: no directed edge twice; an edge used by two triangles is
    // used in opposite directions; open edges only at the rims of unobserved caps
    std::map<std::pair<int, int>, int> edges;
    for (std::size_t t = 0; t < m.triangle_count(); ++t)
      for (int k = 0; k < 3; ++k)
        ++edges[{m.triangles[3 * t + k], m.triangles[3 * t + (k + 1) % 3]}];
    std::size_t twice = 0, open = 0;
    for (const auto& e : edges) {
      twice += e.second != 1;
      open += edges.count({e.first.second, e.first.first}) == 0;
    }
    EXPECT_EQ(twice, 0u);
    EXPECT_LT(open, edges.size() / 50);
  }
}

TEST(Tsdf, DeintegrateRestoresTheVolume) {
  TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
  c.with_color = true;
  c.with_labels = true;
  c.num_labels = 4;
  TsdfVolume vol(c);
  const Eigen::Vector3d centre(0, 0, 0.6);
  const auto views = ring_views(centre, 3, 0.5);
  std::vector<std::vector<float>> depths;
  std::vector<std::uint8_t> rgb(kRows * kCols * 3);
  std::vector<std::uint16_t> labels(kRows * kCols);
  std::mt19937 rng(3);
  for (auto& x : rgb) x = static_cast<std::uint8_t>(rng() % 256);
  for (auto& x : labels) x = static_cast<std::uint16_t>(1 + rng() % 1);
  auto frame = [&](int i) {
    TsdfFrame f = frame_of(depths[i], views[i]);
    f.color = TensorView<const std::uint8_t, 3>(rgb.data(), {kRows, kCols, 3}, {kCols * 3, 3, 1});
    f.labels = image_view<const std::uint16_t>(labels.data(), kRows, kCols);
    return f;
  };
  for (int i = 0; i < 3; ++i) depths.push_back(render_sphere(views[i], centre, 0.15));
  vol.integrate(frame(0));
  vol.integrate(frame(1));
  const auto before = observed_voxels(vol, c);
  vol.integrate(frame(2));
  vol.deintegrate(frame(2));
  const auto after = observed_voxels(vol, c);
  ASSERT_EQ(before.size(), after.size());
  for (const auto& kv : before) {
    const TsdfVoxelValue& a = kv.second;
    const TsdfVoxelValue& b = after.at(kv.first);
    EXPECT_EQ(a.weight, b.weight);
    EXPECT_NEAR(a.tsdf, b.tsdf, 1e-5);
    EXPECT_NEAR(a.r, b.r, 1e-3);
    EXPECT_EQ(a.label, b.label);
    EXPECT_EQ(a.confidence, b.confidence);
  }
  vol.deintegrate(frame(1));
  vol.deintegrate(frame(0));
  EXPECT_EQ(observed_voxels(vol, c).size(), 0u);
  TsdfVoxelValue v;
  for (int x = 30; x < 50; ++x)
    if (vol.voxel(Eigen::Vector3i(x, 40, 40), &v)) {
      EXPECT_EQ(v.tsdf, 0.0f);
      EXPECT_EQ(v.r, 0.0f);
    }
}

// A moved-from volume throws kInvalidArgument on every call (it dereferenced a null state
// before; found by a review) and can be assigned to again.
TEST(Tsdf, MovedFromVolumeRefusesCalls) {
  TsdfVolume a(small_config(TsdfStorage::kDense));
  TsdfVolume b = std::move(a);
  const std::vector<float> depth(kRows * kCols, 0.5f);
  const TsdfFrame f = frame_of(depth, Transform::Identity());
  TsdfVoxelValue v;
  const std::vector<std::function<void()>> calls = {
      [&] { a.integrate(f); },
      [&] { a.deintegrate(f); },
      [&] { a.reset(); },
      [&] { a.clear_box(Eigen::Vector3d::Zero(), Eigen::Vector3d::Ones()); },
      [&] { (void)a.voxel(Eigen::Vector3i::Zero(), &v); },
      [&] { (void)a.extract_mesh(); },
      [&] { (void)a.raycast(CameraIntrinsics{}, Transform::Identity(), 4, 4); },
      [&] {
        a.save(testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_moved_from.tsdf");
      },
      [&] { (void)a.memory_bytes(); },
      [&] { (void)a.block_count(); },
      [&] { (void)a.config(); },
      [&] { (void)a.bytes_per_voxel(); },
  };
  for (std::size_t i = 0; i < calls.size(); ++i)
    EXPECT_TRUE(ThrowsError(calls[i], ErrorCode::kInvalidArgument, "moved from")) << "call " << i;
  a = std::move(b);
  EXPECT_GT(a.memory_bytes(), 0u);
}

// A voxel de-integrated back to weight 0 has no label, also after a replacement vote: label 3
// then label 5 (which replaces it: (5, 1)); taking 3 out counts against 5 ((5, 2)), taking 5 out
// left (5, 1) on an unobserved voxel before (found by a review), which later frames then
// out-voted wrongly.
TEST(Tsdf, DeintegrationToZeroWeightClearsTheLabel) {
  TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
  c.with_labels = true;
  c.num_labels = 8;
  TsdfVolume vol(c);
  const Eigen::Vector3d centre(0, 0, 0.6);
  const auto views = ring_views(centre, 1, 0.5);
  const std::vector<float> depth = render_sphere(views[0], centre, 0.15);
  std::vector<std::uint16_t> three(kRows * kCols, 3), five(kRows * kCols, 5);
  auto frame = [&](const std::vector<std::uint16_t>& labels) {
    TsdfFrame f = frame_of(depth, views[0]);
    f.labels = image_view<const std::uint16_t>(labels.data(), kRows, kCols);
    return f;
  };
  vol.integrate(frame(three));
  vol.integrate(frame(five));
  vol.deintegrate(frame(three));
  vol.deintegrate(frame(five));
  EXPECT_EQ(observed_voxels(vol, c).size(), 0u);
  int checked = 0;
  TsdfVoxelValue v;
  for (int x = 0; x < 80; ++x)
    for (int z = 0; z < 80; z += 3)
      if (vol.voxel(Eigen::Vector3i(x, 40, z), &v)) {
        ++checked;
        EXPECT_EQ(v.label, 0) << x << " " << z;
        EXPECT_EQ(v.confidence, 0) << x << " " << z;
      }
  EXPECT_GT(checked, 0);
  // also when the de-integrated frame carries no labels
  vol.integrate(frame(three));
  vol.deintegrate(frame_of(depth, views[0]));
  checked = 0;
  for (int x = 0; x < 80; ++x)
    for (int z = 0; z < 80; z += 3)
      if (vol.voxel(Eigen::Vector3i(x, 40, z), &v)) {
        checked += v.label == 0 && v.confidence == 0 ? 1 : 0;
        EXPECT_EQ(v.label, 0) << "no labels, " << x << " " << z;
      }
  EXPECT_GT(checked, 0);
}

// Undoing a running average in float lands a few ulps past the stored range (e.g. two frames of
// free space, tsdf 1, and one at -0.005: taking the last one out gave 1.00000012), and a frame's
// sdf of exactly minus the truncation normalised to below -1 for some truncations; save() then
// wrote files that load() refused as out of range. Values stay in [-1, 1] (colour in [0, 255]).
TEST(Tsdf, DeintegratedVolumeSavesAndLoads) {
  for (const double trunc : {0.04, 0.026}) {
    TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
    c.truncation = trunc;
    c.with_color = true;
    TsdfVolume vol(c);
    const Eigen::Vector3d centre(0, 0, 0.6);
    const auto views = ring_views(centre, 6, 0.5);
    std::mt19937 rng(7);
    std::vector<std::uint8_t> rgb(kRows * kCols * 3);
    for (auto& x : rgb) x = static_cast<std::uint8_t>(rng() % 256);
    std::vector<TsdfFrame> frames;
    std::vector<std::vector<float>> depths;
    for (int i = 0; i < 6; ++i) {
      std::vector<float> d = render_sphere(views[i], centre, 0.12 + 0.01 * i, 0.75);
      std::uniform_real_distribution<float> jitter(-0.004f, 0.004f);
      for (float& x : d)
        if (x > 0) x += jitter(rng);
      depths.push_back(std::move(d));
    }
    for (int i = 0; i < 6; ++i) {
      TsdfFrame f = frame_of(depths[i], views[i]);
      f.color = TensorView<const std::uint8_t, 3>(rgb.data(), {kRows, kCols, 3}, {kCols * 3, 3, 1});
      frames.push_back(f);
      vol.integrate(f);
    }
    for (int i : {5, 2, 4}) vol.deintegrate(frames[i]);
    const auto seen = observed_voxels(vol, c);
    ASSERT_GT(seen.size(), 1000u);
    for (const auto& kv : seen) {
      ASSERT_TRUE(kv.second.tsdf >= -1.0f && kv.second.tsdf <= 1.0f) << kv.second.tsdf;
      ASSERT_TRUE(kv.second.r >= 0.0f && kv.second.r <= 255.0f) << kv.second.r;
    }
    const std::string path =
        testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_deintegrated.tsdf";
    vol.save(path);
    const TsdfVolume back = TsdfVolume::load(path);
    EXPECT_EQ(observed_voxels(back, c).size(), seen.size());
    std::remove(path.c_str());
  }
}

TEST(Tsdf, ClearBoxAndReset) {
  TsdfConfig c = small_config(TsdfStorage::kDense);
  TsdfVolume vol(c);
  const Eigen::Vector3d centre(0, 0, 0.6);
  for (const Transform& T : ring_views(centre, 6, 0.5))
    vol.integrate(frame_of(render_sphere(T, centre, 0.15), T));
  const Eigen::Vector3d lo(-0.4, -0.4, 0.2), hi(0.0, 0.4, 1.0);
  vol.clear_box(lo, hi);
  std::size_t kept = 0;
  for (const auto& kv : observed_voxels(vol, c)) {
    const Eigen::Vector3d p =
        c.origin +
        (Eigen::Vector3d(std::get<0>(kv.first), std::get<1>(kv.first), std::get<2>(kv.first))
             .array() +
         0.5)
                .matrix() *
            c.voxel_size;
    EXPECT_GT(p.x(), 0.0);
    ++kept;
  }
  EXPECT_GT(kept, 1000u);
  const TsdfMesh m = vol.extract_mesh();
  for (std::size_t i = 0; i < m.vertex_count(); ++i) EXPECT_GT(m.vertices[3 * i], 0.0);
  vol.reset();
  EXPECT_EQ(observed_voxels(vol, c).size(), 0u);
  EXPECT_EQ(vol.extract_mesh().triangle_count(), 0u);
}

// clear_box's faces are exact in the volume's own (double) geometry, also far from the origin,
// where float voxel centres are 6e-5 m apart: a face 1e-6 m past a voxel centre leaves that voxel
// out, a face on a centre takes it in; faces far outside the volume clamp.
TEST(Tsdf, ClearBoxFacesAreExactFarFromTheOrigin) {
  for (const TsdfStorage storage : {TsdfStorage::kDense, TsdfStorage::kBlockSparse}) {
    TsdfConfig c = small_config(storage);
    c.origin += Eigen::Vector3d(1000.3, -999.7, 500.1);
    TsdfVolume vol(c);
    const Eigen::Vector3d centre = c.origin + Eigen::Vector3d(0.4, 0.4, 0.4);
    for (const Transform& T : ring_views(centre, 6, 0.5))
      vol.integrate(frame_of(render_sphere(T, centre, 0.15), T));
    const auto before = observed_voxels(vol, c);
    auto voxel_centre = [&](int a, int i) { return c.origin[a] + (i + 0.5) * c.voxel_size; };
    const int x0 = 31, x1 = 50;  // the voxels to clear along x
    const Eigen::Vector3d lo(voxel_centre(0, x0 - 1) + 1e-6, -1e12, -1e12),
        hi(voxel_centre(0, x1), 1e12, 1e12);
    vol.clear_box(lo, hi);
    const auto after = observed_voxels(vol, c);
    std::size_t cleared = 0, kept_at_faces = 0;
    for (const auto& [k, v] : before) {
      const int x = std::get<0>(k);
      const bool inside = x >= x0 && x <= x1;
      if (inside) {
        EXPECT_EQ(after.count(k), 0u) << "voxel x " << x << " kept";
        ++cleared;
      } else {
        ASSERT_EQ(after.count(k), 1u) << "voxel x " << x << " cleared";
        EXPECT_EQ(after.at(k).tsdf, v.tsdf);
        EXPECT_EQ(after.at(k).weight, v.weight);
        kept_at_faces += x == x0 - 1 || x == x1 + 1;
      }
    }
    EXPECT_GT(cleared, 100u);
    EXPECT_GT(kept_at_faces, 10u);  // the faces' neighbours are observed, and stay
    // a box between two voxel centres clears nothing, nor do boxes wholly beyond one side (far
    // beyond the int range of voxel indices too)
    ASSERT_TRUE(std::any_of(before.begin(), before.end(),
                            [](const auto& kv) { return std::get<0>(kv.first) == 60; }));
    ASSERT_TRUE(std::any_of(before.begin(), before.end(),
                            [](const auto& kv) { return std::get<0>(kv.first) == 61; }));
    vol.clear_box(Eigen::Vector3d(1e8, -1e12, -1e12), Eigen::Vector3d(2e8, 1e12, 1e12));
    vol.clear_box(Eigen::Vector3d(-2e8, -1e12, -1e12), Eigen::Vector3d(-1e8, 1e12, 1e12));
    vol.clear_box(Eigen::Vector3d(-1e12, -1e12, 1e300), Eigen::Vector3d(1e12, 1e12, 1e300));
    vol.clear_box(Eigen::Vector3d(voxel_centre(0, 60) + 1e-6, -1e12, -1e12),
                  Eigen::Vector3d(voxel_centre(0, 61) - 1e-6, 1e12, 1e12));
    EXPECT_EQ(observed_voxels(vol, c).size(), after.size());
  }
}

// A volume 10 km from the world's 0 fuses, casts and meshes as the same volume near it: the
// kernels work relative to config.origin. With float world coordinates (the library before),
// voxel centres there rounded by up to 0.5 mm, and the tsdf values moved by up to 1/80.
TEST(Tsdf, FarFromTheWorldOriginMatchesTheSameSceneNearIt) {
  const Eigen::Vector3d shift(1e4, -1e4, 5e3);
  for (const TsdfStorage storage : {TsdfStorage::kDense, TsdfStorage::kBlockSparse}) {
    const TsdfConfig near_c = small_config(storage);
    TsdfConfig far_c = near_c;
    far_c.origin += shift;
    TsdfVolume near_v(near_c), far_v(far_c);
    const Eigen::Vector3d centre = near_c.origin + Eigen::Vector3d(0.4, 0.4, 0.4);
    for (const Transform& T : ring_views(centre, 6, 0.5)) {
      const std::vector<float> d = render_sphere(T, centre, 0.15);
      near_v.integrate(frame_of(d, T));
      far_v.integrate(frame_of(d, Eigen::Translation3d(shift) * T));
    }
    const auto a = observed_voxels(near_v, near_c), b = observed_voxels(far_v, far_c);
    ASSERT_GT(a.size(), 1000u);
    ASSERT_EQ(a.size(), b.size());
    for (const auto& [k, v] : a) {
      ASSERT_EQ(b.count(k), 1u);
      EXPECT_NEAR(b.at(k).tsdf, v.tsdf, 1e-5);
      EXPECT_EQ(b.at(k).weight, v.weight);
    }
    const Transform T = testdata::look_at(centre + Eigen::Vector3d(0.1, -0.2, -0.45), centre);
    const TsdfRendering ra = near_v.raycast(kK, T, kRows, kCols, 0.1, 2.0),
                        rb = far_v.raycast(kK, Eigen::Translation3d(shift) * T, kRows, kCols, 0.1,
                                           2.0);
    int hits = 0;
    for (int i = 0; i < kRows * kCols; ++i) {
      ASSERT_EQ(ra.depth[i] > 0, rb.depth[i] > 0) << i;
      hits += ra.depth[i] > 0;
      EXPECT_NEAR(rb.depth[i], ra.depth[i], 1e-5);
      EXPECT_NEAR(rb.normals[3 * i + 2], ra.normals[3 * i + 2], 1e-4);
    }
    EXPECT_GT(hits, 1000);
    const TsdfMesh ma = near_v.extract_mesh(), mb = far_v.extract_mesh();
    ASSERT_GT(ma.vertex_count(), 1000u);
    ASSERT_EQ(ma.vertex_count(), mb.vertex_count());
    EXPECT_EQ(ma.triangles, mb.triangles);
    // world vertices, rounded once to float: within half a float ulp at 1e4 (0.49 mm)
    for (std::size_t i = 0; i < ma.vertices.size(); ++i)
      EXPECT_NEAR(mb.vertices[i], ma.vertices[i] + shift[i % 3], 6e-4) << i;
  }
}

TEST(Tsdf, RaycastSphereDepthNormalsColourLabels) {
  TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
  c.with_color = true;
  c.with_labels = true;
  c.num_labels = 8;
  TsdfVolume vol(c);
  const Eigen::Vector3d centre(0, 0, 0.6);
  std::vector<std::uint8_t> rgb(kRows * kCols * 3);
  for (int i = 0; i < kRows * kCols; ++i) {
    rgb[3 * i] = 200;
    rgb[3 * i + 1] = 10;
    rgb[3 * i + 2] = 90;
  }
  std::vector<std::uint16_t> labels(kRows * kCols, 5);
  for (const Transform& T : ring_views(centre, 8, 0.5)) {
    const std::vector<float> d = render_sphere(T, centre, 0.15);
    TsdfFrame f = frame_of(d, T);
    f.color = TensorView<const std::uint8_t, 3>(rgb.data(), {kRows, kCols, 3}, {kCols * 3, 3, 1});
    f.labels = image_view<const std::uint16_t>(labels.data(), kRows, kCols);
    vol.integrate(f);
  }
  const Transform T = testdata::look_at(centre + Eigen::Vector3d(0.1, -0.2, -0.45), centre);
  const std::vector<float> truth = render_sphere(T, centre, 0.15);
  const TsdfRendering r = vol.raycast(kK, T, kRows, kCols, 0.1, 2.0);
  int hits = 0, false_hits = 0, bad_normals = 0, truth_hits = 0;
  std::vector<double> err;
  for (int i = 0; i < kRows * kCols; ++i) {
    truth_hits += truth[i] > 0;
    if (truth[i] == 0.0f) {
      false_hits += r.depth[i] != 0.0f;  // the silhouette grows by up to a truncation
      continue;
    }
    if (r.depth[i] == 0.0f) continue;
    ++hits;
    err.push_back(std::fabs(r.depth[i] - truth[i]));
    const Eigen::Vector3d rc((i % kCols - kK.cx) / kK.fx, (i / kCols - kK.cy) / kK.fy, 1.0);
    const Eigen::Vector3d p = T * (rc * r.depth[i]);
    const Eigen::Vector3d n(r.normals[3 * i], r.normals[3 * i + 1], r.normals[3 * i + 2]);
    bad_normals += !(n.dot((p - centre).normalized()) > 0.9);
    EXPECT_NEAR(r.colors[3 * i], 200, 1);
    EXPECT_NEAR(r.colors[3 * i + 1], 10, 1);
    EXPECT_NEAR(r.colors[3 * i + 2], 90, 1);
    EXPECT_EQ(r.labels[i], 5);
  }
  EXPECT_GT(hits, truth_hits * 9 / 10);  // the view sees a little of the unobserved cap
  EXPECT_LT(false_hits, truth_hits / 20);
  EXPECT_LT(bad_normals, hits / 20);
  std::sort(err.begin(), err.end());
  EXPECT_LT(err[err.size() / 2], 0.2 * c.voxel_size);
  EXPECT_LT(err[err.size() * 9 / 10], 0.6 * c.voxel_size);
}

// Scalar reference of ray casting: march each sampled pixel's ray in steps of 0.05 voxel with a
// trilinear interpolation written here in double (voxels read through voxel()), first + to -
// crossing. The library's adaptive steps must find the same surface.
TEST(Tsdf, RaycastMatchesScalarMarch) {
  TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
  TsdfVolume vol(c);
  const Eigen::Vector3d centre(0.02, 0, 0.6);
  for (const Transform& T : ring_views(centre, 6, 0.5))
    vol.integrate(frame_of(render_sphere(T, centre, 0.15, 0.8), T));
  const Transform T = testdata::look_at(centre + Eigen::Vector3d(-0.15, 0.1, -0.45), centre);
  const TsdfRendering r = vol.raycast(kK, T, kRows, kCols, 0.1, 1.5);
  auto trilinear = [&](const Eigen::Vector3d& p, double* f) {
    const Eigen::Vector3d g = (p - c.origin) / c.voxel_size - Eigen::Vector3d::Constant(0.5);
    const Eigen::Vector3d g0 = g.array().floor();
    const Eigen::Vector3d a = g - g0;
    double s = 0;
    for (int k = 0; k < 8; ++k) {
      const int dx = k >> 2, dy = (k >> 1) & 1, dz = k & 1;
      TsdfVoxelValue v;
      if (!vol.voxel(Eigen::Vector3i(int(g0.x()) + dx, int(g0.y()) + dy, int(g0.z()) + dz), &v) ||
          v.weight <= 0)
        return false;
      s += (dx ? a.x() : 1 - a.x()) * (dy ? a.y() : 1 - a.y()) * (dz ? a.z() : 1 - a.z()) * v.tsdf;
    }
    *f = s;
    return true;
  };
  int both = 0, agree = 0, only_one = 0, sampled = 0;
  std::vector<double> diffs;
  int lib_only = 0;
  for (int v = 0; v < kRows; v += 4)
    for (int u = 0; u < kCols; u += 4) {
      ++sampled;
      const Eigen::Vector3d rc((u - kK.cx) / kK.fx, (v - kK.cy) / kK.fy, 1.0);
      const Eigen::Vector3d d = T.linear() * rc.normalized();
      const double step = 0.05 * c.voxel_size;
      double prev_f = 0, prev_t = 0, hit = 0;
      bool have_prev = false;
      for (double t = 0.1 * rc.norm(); t <= 1.5 * rc.norm(); t += step) {
        double f;
        if (!trilinear(T.translation() + t * d, &f)) {
          have_prev = false;
          continue;
        }
        if (have_prev && prev_f > 0 && f <= 0) {
          hit = (prev_t + (t - prev_t) * prev_f / (prev_f - f)) / rc.norm();
          break;
        }
        have_prev = true;
        prev_f = f;
        prev_t = t;
      }
      const float lib = r.depth[v * kCols + u];
      if ((hit > 0) != (lib > 0)) {
        ++only_one;
        lib_only += lib > 0;
        continue;
      }
      if (hit == 0) continue;
      ++both;
      agree += std::fabs(lib - hit) < 0.1 * c.voxel_size;
      diffs.push_back(std::fabs(lib - hit) / c.voxel_size);
    }
  std::sort(diffs.begin(), diffs.end());
  std::printf(
      "raycast vs scalar march: %d both, %d only one (%d library only); |diff| median %.3f p90 "
      "%.3f max %.3f voxel\n",
      both, only_one, lib_only, diffs[diffs.size() / 2], diffs[diffs.size() * 9 / 10],
      diffs.back());
  EXPECT_GT(both, sampled / 4);
  // The library never finds a surface the fine march does not. It misses some the fine march
  // finds: slivers of observed voxels shorter than its one-voxel step (half a block through
  // unallocated blocks) at the edges of the observed region; it then reports the next surface.
  EXPECT_LE(lib_only, sampled / 100);
  EXPECT_LE(only_one - lib_only, sampled / 10);
  EXPECT_GE(agree, both * 90 / 100) << agree << " of " << both;
}

// Through unallocated blocks a cast goes to where the ray leaves the block. A fixed half-block
// jump landed up to 4 voxels into the next allocated block, behind surfaces near its face: with
// a truncation of 2 voxels the sparse volume missed many of the dense volume's hits (found by a
// review). Both storages hold the same voxels, so they find the same surfaces.
TEST(Tsdf, SparseRaycastFindsSurfacesNearBlockFaces) {
  const Eigen::Vector3d centre(0.0, 0, 0.6);
  const std::vector<Transform> views = ring_views(centre, 3, 0.5);
  int hits[2] = {0, 0}, k = 0;
  for (const TsdfStorage storage : {TsdfStorage::kDense, TsdfStorage::kBlockSparse}) {
    TsdfConfig c = small_config(storage);
    c.truncation = 0.02;  // 2 voxels
    TsdfVolume vol(c);
    for (const Transform& T : views) vol.integrate(frame_of(render_sphere(T, centre, 0.15), T));
    for (const Transform& T : views) {
      const TsdfRendering r = vol.raycast(kK, T, kRows, kCols, 0.1, 2.0);
      for (float d : r.depth) hits[k] += d > 0.0f;
    }
    ++k;
  }
  std::printf("ray cast hits at a 2-voxel truncation: dense %d, sparse %d\n", hits[0], hits[1]);
  EXPECT_GT(hits[0], 3 * kRows * kCols / 10);
  EXPECT_GE(hits[1], hits[0] * 99 / 100) << "dense " << hits[0] << ", sparse " << hits[1];
}

// Rays are clipped to the box of the allocated blocks. A far range then changes nothing, and a
// cast whose steps no longer move t (tiny voxels, kilometres of range) ends: before the clip,
// the second raycast below never returned (found by the fusion fuzz target).
TEST(Tsdf, RaycastFarRangesEndAndChangeNothing) {
  for (const TsdfStorage storage : {TsdfStorage::kDense, TsdfStorage::kBlockSparse}) {
    TsdfConfig c = small_config(storage);
    TsdfVolume vol(c);
    const Eigen::Vector3d centre(0.0, 0, 0.6);
    for (const Transform& T : ring_views(centre, 4, 0.5))
      vol.integrate(frame_of(render_sphere(T, centre, 0.15), T));
    const Transform T = testdata::look_at(centre + Eigen::Vector3d(0.05, -0.1, -0.45), centre);
    const TsdfRendering near = vol.raycast(kK, T, kRows, kCols, 0.1, 2.0);
    const TsdfRendering far = vol.raycast(kK, T, kRows, kCols, 0.1, 1e4);
    int hits = 0;
    for (float d : near.depth) hits += d > 0.0f;
    EXPECT_GT(hits, kRows * kCols / 10);
    EXPECT_EQ(near.depth, far.depth);
    EXPECT_EQ(near.normals, far.normals);
  }
  TsdfConfig tiny;
  tiny.storage = TsdfStorage::kDense;
  tiny.voxel_size = 1e-5;
  tiny.truncation = 4e-5;
  tiny.origin = Eigen::Vector3d::Zero();
  tiny.dims = {8, 8, 8};
  const TsdfVolume vol(tiny);
  const Transform T = testdata::look_at(Eigen::Vector3d(0, 0, -1), Eigen::Vector3d(0, 0, 1));
  const TsdfRendering r = vol.raycast(kK, T, 8, 8, 0.0, 1e4);
  for (float d : r.depth) EXPECT_EQ(d, 0.0f);
}

TEST(Tsdf, SaveLoadRoundTripAndRejectsCorruptFiles) {
  TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
  c.with_labels = true;
  c.num_labels = 3;
  c.block_stride = 3;
  TsdfVolume vol(c);
  const Eigen::Vector3d centre(0, 0, 0.6);
  for (const Transform& T : ring_views(centre, 3, 0.5))
    vol.integrate(frame_of(render_sphere(T, centre, 0.15), T));
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pk_tsdf_roundtrip.pktsdf";
  vol.save(path);
  const TsdfVolume back = TsdfVolume::load(path);
  EXPECT_EQ(back.config().voxel_size, c.voxel_size);
  EXPECT_EQ(back.config().block_stride, 3);
  const auto a = observed_voxels(vol, c), b = observed_voxels(back, c);
  ASSERT_EQ(a.size(), b.size());
  for (const auto& kv : a) {
    EXPECT_EQ(kv.second.tsdf, b.at(kv.first).tsdf);
    EXPECT_EQ(kv.second.weight, b.at(kv.first).weight);
  }
  EXPECT_EQ(vol.extract_mesh().vertices, back.extract_mesh().vertices);

  std::ifstream in(path, std::ios::binary);
  std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  ASSERT_GT(bytes.size(), 1000u);
  // truncated, flipped payload byte, foreign file, empty
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load_from_memory(bytes.data(), bytes.size() - 100); },
                          ErrorCode::kParseError, "checksum"));
  std::vector<char> flip = bytes;
  flip[flip.size() / 2] ^= 0x10;
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load_from_memory(flip.data(), flip.size()); },
                          ErrorCode::kParseError, "checksum"));
  std::vector<char> foreign = bytes;
  foreign[0] = 'X';
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load_from_memory(foreign.data(), foreign.size()); },
                          ErrorCode::kParseError, "magic"));
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load_from_memory(bytes.data(), 10); },
                          ErrorCode::kParseError, "short"));
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load(path + ".does-not-exist"); }, ErrorCode::kIoError,
                          "cannot open"));
  // the block stride's header word (offset 108), with the checksum rewritten: 0, as files written
  // before the field existed hold, loads as 1; 17 is refused
  auto with_stride_word = [&](std::uint32_t w) {
    std::vector<char> b = bytes;
    std::memcpy(b.data() + 108, &w, 4);
    std::uint32_t crc = 0xFFFFFFFFu;
    for (std::size_t i = 0; i + 4 < b.size(); ++i) {
      crc ^= static_cast<unsigned char>(b[i]);
      for (int k = 0; k < 8; ++k) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
    }
    crc ^= 0xFFFFFFFFu;
    std::memcpy(b.data() + b.size() - 4, &crc, 4);
    return b;
  };
  const std::vector<char> same_stride = with_stride_word(3);
  EXPECT_EQ(std::memcmp(same_stride.data(), bytes.data(), bytes.size()), 0)  // (the CRC as saved)
      << "header word 108 or the checksum is not where this test expects";
  const std::vector<char> legacy = with_stride_word(0);
  EXPECT_EQ(TsdfVolume::load_from_memory(legacy.data(), legacy.size()).config().block_stride, 1);
  const std::vector<char> bad = with_stride_word(17);
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load_from_memory(bad.data(), bad.size()); },
                          ErrorCode::kParseError, "block_stride"));
  std::remove(path.c_str());
}

TEST(Tsdf, KilledSaveLeavesThePreviousFileIntact) {
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pk_tsdf_crash.pktsdf";
  TsdfConfig small = small_config(TsdfStorage::kBlockSparse);
  TsdfVolume first(small);
  const Eigen::Vector3d centre(0, 0, 0.6);
  const Transform T = ring_views(centre, 1, 0.5)[0];
  first.integrate(frame_of(render_sphere(T, centre, 0.15), T));
  first.save(path);
  const std::size_t first_blocks = TsdfVolume::load(path).block_count();
  for (int attempt = 0; attempt < 3; ++attempt) {
    const pid_t pid = fork();
    ASSERT_GE(pid, 0);
    if (pid == 0) {
      // child: a large dense volume saved over the same file, again and again
      TsdfConfig big;
      big.storage = TsdfStorage::kDense;
      big.voxel_size = 0.002;
      big.origin = Eigen::Vector3d(-0.16, -0.16, 0.44);
      big.dims = {160, 160, 160};
      big.with_color = true;
      TsdfVolume v(big);
      v.integrate(frame_of(render_sphere(T, centre, 0.15), T));
      for (;;) v.save(path);
    }
    usleep(150000 + attempt * 120000);
    kill(pid, SIGKILL);
    int status = 0;
    waitpid(pid, &status, 0);
    // the file is the first volume or a complete big one, never a torn one
    TsdfVolume back = TsdfVolume::load(path);
    EXPECT_TRUE(back.block_count() == static_cast<std::int64_t>(first_blocks) ||
                back.config().storage == TsdfStorage::kDense);
    first.save(path);
  }
  std::remove(path.c_str());
  // leftovers of killed saves are <path>.tmp.<pid>; remove them
  std::system(("rm -f " + path + ".tmp.*").c_str());
}

// ---- bad input: clear error, volume unchanged ----------------------------------------------

// Found by a review: load() checked a sparse volume's cap without the pools' 64-block chunks
// (so memory_bytes() could exceed memory_cap_bytes after a load), opened the path before checking
// it is a regular file (a FIFO blocked forever), and concurrent saves to one path shared one
// temporary file.
TEST(Tsdf, LoadHonoursTheCapAndRefusesNonRegularFilesAndSavesDoNotCollide) {
  TsdfConfig c = small_config(TsdfStorage::kBlockSparse);
  TsdfVolume vol(c);
  const Eigen::Vector3d centre(0, 0, 0.6);
  for (const Transform& T : ring_views(centre, 2, 0.5))
    vol.integrate(frame_of(render_sphere(T, centre, 0.15), T));
  const std::size_t blocks = static_cast<std::size_t>(vol.block_count());
  ASSERT_NE(blocks % 64, 0u) << "choose a scene whose block count is not a whole chunk";
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pk_tsdf_cap.pktsdf";
  vol.save(path);
  const std::size_t exact = blocks * 512 * vol.bytes_per_voxel();
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load(path, Device::cpu(), exact); },
                          ErrorCode::kResourceLimit, "memory_cap_bytes"));
  // a file larger than any volume within the cap can need: refused before it is read
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load(path, Device::cpu(), exact / 2); },
                          ErrorCode::kResourceLimit, "can need"));
  const TsdfVolume back = TsdfVolume::load(path, Device::cpu(), vol.memory_bytes());
  EXPECT_EQ(back.block_count(), vol.block_count());
  EXPECT_LE(back.memory_bytes(), back.config().memory_cap_bytes);
  // a FIFO is refused at once (a test that hangs here has the bug)
  const std::string fifo = testdata::unique_temp_prefix(::testing::TempDir()) + "pk_tsdf_fifo";
  ::unlink(fifo.c_str());
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0600), 0);
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load(fifo); }, ErrorCode::kIoError, "regular file"));
  ::unlink(fifo.c_str());
  // saves from several threads to one path: the file in place is always one whole save
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t)
    threads.emplace_back([&] {
      for (int i = 0; i < 5; ++i) vol.save(path);
    });
  for (auto& t : threads) t.join();
  EXPECT_EQ(TsdfVolume::load(path).block_count(), vol.block_count());
  std::remove(path.c_str());
}

TEST(TsdfBadInput, Config) {
  auto make = [](auto edit) {
    TsdfConfig c = small_config(TsdfStorage::kDense);
    edit(c);
    return [c] { TsdfVolume v(c); };
  };
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) { c.voxel_size = 0; }),
                          ErrorCode::kInvalidArgument, "voxel_size"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) { c.voxel_size = -0.01; }),
                          ErrorCode::kInvalidArgument, "voxel_size"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) { c.truncation = 0; }),
                          ErrorCode::kInvalidArgument, "truncation"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) { c.truncation = NAN; }),
                          ErrorCode::kInvalidArgument, "truncation"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) { c.max_weight = 0.5; }),
                          ErrorCode::kInvalidArgument, "max_weight"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) { c.block_stride = 0; }),
                          ErrorCode::kInvalidArgument, "block_stride"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) { c.block_stride = 17; }),
                          ErrorCode::kInvalidArgument, "block_stride"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) {
                            c.with_labels = true;
                            c.num_labels = 0;
                          }),
                          ErrorCode::kInvalidArgument, "num_labels"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) {
                            c.dims = {4096, 4096, 4096};
                          }),
                          ErrorCode::kResourceLimit, "memory_cap_bytes"));
  EXPECT_TRUE(ThrowsError(make([](TsdfConfig& c) { c.memory_cap_bytes = 1000; }),
                          ErrorCode::kResourceLimit, "memory_cap_bytes"));
  // a block-sparse volume has no CUDA backend: refused whether or not a GPU is there (a build
  // without CUDA refuses the device itself)
  EXPECT_TRUE(
      ThrowsError(make([](TsdfConfig& c) {
                    c.storage = TsdfStorage::kBlockSparse;
                    c.device = Device::cuda(0);
                  }),
                  built_with_cuda() ? ErrorCode::kUnsupported : ErrorCode::kDeviceUnavailable,
                  built_with_cuda() ? "config.storage" : "config.device"));
}

class TsdfFrameBadInput : public ::testing::Test {
 protected:
  void SetUp() override {
    c_ = small_config(TsdfStorage::kBlockSparse);
    c_.with_labels = true;
    c_.num_labels = 4;
    vol_ = std::make_unique<TsdfVolume>(c_);
    T_ = ring_views(centre_, 1, 0.5)[0];
    depth_ = render_sphere(T_, centre_, 0.15);
    labels_.assign(kRows * kCols, 1);
    TsdfFrame f = good();
    vol_->integrate(f);
    before_ = observed_voxels(*vol_, c_);
    blocks_ = vol_->block_count();
  }
  TsdfFrame good() {
    TsdfFrame f = frame_of(depth_, T_);
    f.labels = image_view<const std::uint16_t>(labels_.data(), kRows, kCols);
    return f;
  }
  void expect_unchanged() {
    EXPECT_EQ(vol_->block_count(), blocks_);
    const auto now = observed_voxels(*vol_, c_);
    ASSERT_EQ(now.size(), before_.size());
    for (const auto& kv : before_) {
      EXPECT_EQ(kv.second.tsdf, now.at(kv.first).tsdf);
      EXPECT_EQ(kv.second.weight, now.at(kv.first).weight);
    }
  }
  Eigen::Vector3d centre_{0, 0, 0.6};
  TsdfConfig c_;
  std::unique_ptr<TsdfVolume> vol_;
  Transform T_;
  std::vector<float> depth_;
  std::vector<std::uint16_t> labels_;
  std::map<std::tuple<int, int, int>, TsdfVoxelValue> before_;
  std::int64_t blocks_ = 0;
};

TEST_F(TsdfFrameBadInput, LabelImageSizeMismatch) {
  TsdfFrame f = good();
  f.labels = image_view<const std::uint16_t>(labels_.data(), kRows - 1, kCols);
  EXPECT_TRUE(ThrowsError([&] { vol_->integrate(f); }, ErrorCode::kShapeMismatch, "frame.labels"));
  expect_unchanged();
}

TEST_F(TsdfFrameBadInput, LabelBeyondDeclaredCount) {
  labels_[kRows * kCols / 2] = 4;
  TsdfFrame f = good();
  EXPECT_TRUE(ThrowsError([&] { vol_->integrate(f); }, ErrorCode::kInvalidArgument, "num_labels"));
  EXPECT_TRUE(
      ThrowsError([&] { vol_->deintegrate(f); }, ErrorCode::kInvalidArgument, "num_labels"));
  expect_unchanged();
}

TEST_F(TsdfFrameBadInput, NonFiniteOrNonRigidTransform) {
  TsdfFrame f = good();
  f.T_W_C.matrix()(0, 3) = NAN;
  EXPECT_TRUE(ThrowsError([&] { vol_->integrate(f); }, ErrorCode::kInvalidArgument, "T_W_C"));
  f = good();
  f.T_W_C.matrix()(0, 0) = 2.0;
  EXPECT_TRUE(ThrowsError([&] { vol_->integrate(f); }, ErrorCode::kInvalidArgument, "T_W_C"));
  expect_unchanged();
}

TEST_F(TsdfFrameBadInput, IntrinsicsColourAndDepth) {
  TsdfFrame f = good();
  f.intrinsics.fx = 0;
  EXPECT_TRUE(ThrowsError([&] { vol_->integrate(f); }, ErrorCode::kInvalidArgument, "fx"));
  f = good();
  std::vector<std::uint8_t> rgb(kRows * kCols * 3);
  f.color = TensorView<const std::uint8_t, 3>(rgb.data(), {kRows, kCols, 3}, {kCols * 3, 3, 1});
  EXPECT_TRUE(ThrowsError([&] { vol_->integrate(f); }, ErrorCode::kInvalidArgument, "with_color"));
  f = good();
  f.depth = DepthImage();
  EXPECT_TRUE(ThrowsError([&] { vol_->integrate(f); }, ErrorCode::kNullPointer, "frame.depth"));
  expect_unchanged();
}

TEST_F(TsdfFrameBadInput, SparseGrowthPastTheCap) {
  TsdfConfig c = c_;
  c.memory_cap_bytes = static_cast<std::size_t>(blocks_ + 64) * 512 * 12;
  TsdfVolume vol(c);
  vol.integrate(good());
  const std::int64_t n = vol.block_count();
  const Transform T2 = ring_views(centre_, 2, 0.5)[1];
  const std::vector<float> d2 = render_sphere(T2, centre_, 0.15, 0.9);
  TsdfFrame f = frame_of(d2, T2);
  EXPECT_TRUE(
      ThrowsError([&] { vol.integrate(f); }, ErrorCode::kResourceLimit, "memory_cap_bytes"));
  EXPECT_EQ(vol.block_count(), n);
}

}  // namespace
}  // namespace pilekit
