// Heightmap kernels vs the scalar sort-and-scatter reference (bit-exact), vs analytic ground
// truth on a synthetic scene, on the real 7-Scenes frames, and the safety metric / hole filling.

#include <gtest/gtest.h>
#include <sys/stat.h>
#include <tbb/global_control.h>
#include <tbb/parallel_for.h>
#include <tbb/task_arena.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <iterator>
#include <random>
#include <thread>

#include "reference/heightmap_reference.hpp"
#include "support/data.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;

namespace {

void expect_same(const Heightmap& a, const Heightmap& b, const char* what) {
  ASSERT_EQ(a.height.size(), b.height.size());
  std::size_t bad = 0;
  for (std::size_t i = 0; i < a.height.size(); ++i) {
    if (std::memcmp(&a.height[i], &b.height[i], sizeof(float)) != 0 || a.mask[i] != b.mask[i] ||
        a.observed[i] != b.observed[i]) {
      if (bad++ < 5)
        ADD_FAILURE() << what << ": cell " << i << " height " << a.height[i] << " vs "
                      << b.height[i] << ", mask " << int(a.mask[i]) << " vs " << int(b.mask[i])
                      << ", observed " << int(a.observed[i]) << " vs " << int(b.observed[i]);
    }
  }
  EXPECT_EQ(bad, 0u) << what;
}

std::size_t count_observed(const Heightmap& h) {
  std::size_t n = 0;
  for (auto o : h.observed) n += o;
  return n;
}

}  // namespace

TEST(Heightmap, SyntheticU16MatchesReferenceBitExact) {
  const auto s = testdata::make_synthetic_scene(1);
  DepthFrame f{DepthImage(s.depth_u16()), s.mask_view(), s.K, s.T_W_C};
  for (auto spec :
       {HeightmapSpec::safepicking(0.0, 0.0), HeightmapSpec::reorientbot(0.02, -0.03)}) {
    const Heightmap got = make_heightmap({f}, spec);
    const Heightmap ref = reference::heightmap_sort_scatter({f}, spec);
    expect_same(got, ref, "u16");
    EXPECT_GT(count_observed(got), 10000u);  // the scene fills most of the 128 x 128 grid
  }
}

TEST(Heightmap, SyntheticF32AndOddWidthMatchReference) {
  // 637 columns: not a multiple of any SIMD width, so the scalar tail runs on every row.
  const auto s = testdata::make_synthetic_scene(2, 331, 637);
  DepthFrame f{DepthImage(s.depth_f32()), s.mask_view(), s.K, s.T_W_C};
  HeightmapSpec spec = HeightmapSpec::safepicking(0.01, 0.0);
  spec.rows = 97;  // non-square, odd
  spec.cols = 113;
  spec.cell_size = 0.0035;
  expect_same(make_heightmap({f}, spec), reference::heightmap_sort_scatter({f}, spec), "f32 odd");
}

TEST(Heightmap, InvalidDepthValuesAreIgnored) {
  auto s = testdata::make_synthetic_scene(3);
  // Poison some pixels: 65535 in uint16; NaN, inf, negative in float.
  for (std::size_t i = 0; i < s.depth_mm.size(); i += 7) s.depth_mm[i] = 65535;
  for (std::size_t i = 0; i < s.depth_m.size(); i += 5)
    s.depth_m[i] = (i % 3 == 0) ? NAN : (i % 3 == 1 ? INFINITY : -0.5f);
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  DepthFrame fu{DepthImage(s.depth_u16()), {}, s.K, s.T_W_C};
  DepthFrame ff{DepthImage(s.depth_f32()), {}, s.K, s.T_W_C};
  const Heightmap hu = make_heightmap({fu}, spec), hf = make_heightmap({ff}, spec);
  expect_same(hu, reference::heightmap_sort_scatter({fu}, spec), "u16 invalid");
  expect_same(hf, reference::heightmap_sort_scatter({ff}, spec), "f32 invalid");
  for (float v : hf.height) ASSERT_TRUE(std::isfinite(v));
  for (float v : hf.height) ASSERT_LT(v, 0.55f);  // nothing from a 65535 or inf depth
}

TEST(Heightmap, MatchesAnalyticBoxTops) {
  // Ground truth independent of any implementation: box tops and the table seen from above.
  const auto s = testdata::make_synthetic_scene(4, 480, 640, Eigen::Vector3d(0.0, 0.0, 0.9), 5);
  DepthFrame f{DepthImage(s.depth_f32()), s.mask_view(), s.K, s.T_W_C};
  const HeightmapSpec spec = HeightmapSpec::safepicking(0.0, 0.0);
  const Heightmap h = make_heightmap({f}, spec);
  int checked = 0;
  for (int r = 0; r < spec.rows; ++r) {
    for (int c = 0; c < spec.cols; ++c) {
      const double x = -0.256 + (c + 0.5) * 0.004, y = -0.256 + (r + 0.5) * 0.004;
      double top = 0.0;
      int owner = -1;
      bool near_edge = false;
      for (int b = 0; b < static_cast<int>(s.boxes.size()); ++b) {
        const auto& bx = s.boxes[b];
        const double dx = std::fabs(x - bx.cx) - bx.hx, dy = std::fabs(y - bx.cy) - bx.hy;
        if ((std::fabs(dx) < 0.012 && dy < 0.012) || (std::fabs(dy) < 0.012 && dx < 0.012))
          near_edge = true;
        if (dx < 0 && dy < 0 && bx.top > top) top = bx.top, owner = b;
      }
      if (near_edge || !h.observed[r * spec.cols + c]) continue;
      ++checked;
      ASSERT_NEAR(h.at(r, c), top + 0.05, 2e-3) << "cell " << r << "," << c;  // value = z + 0.05
      // The target-mask channel is set exactly on the target box's top (when it is the highest).
      ASSERT_EQ(h.mask[r * spec.cols + c], owner == s.target ? 1 : 0) << "cell " << r << "," << c;
    }
  }
  EXPECT_GT(checked, 8000);
}

TEST(Heightmap, SeveralViewsFuseByMaxInAnyOrder) {
  const auto a = testdata::make_synthetic_scene(5, 240, 320, Eigen::Vector3d(0.2, -0.1, 0.6));
  auto b = testdata::make_synthetic_scene(5, 240, 320, Eigen::Vector3d(-0.25, 0.1, 0.55));
  DepthFrame fa{DepthImage(a.depth_u16()), a.mask_view(), a.K, a.T_W_C};
  DepthFrame fb{DepthImage(b.depth_u16()), b.mask_view(), b.K, b.T_W_C};
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  const Heightmap ab = make_heightmap({fa, fb}, spec), ba = make_heightmap({fb, fa}, spec);
  expect_same(ab, ba, "view order");
  expect_same(ab, reference::heightmap_sort_scatter({fa, fb}, spec), "two views");
  // Fused = cell-wise max of the single-view maps.
  const Heightmap ha = make_heightmap({fa}, spec), hb = make_heightmap({fb}, spec);
  for (std::size_t i = 0; i < ab.height.size(); ++i)
    ASSERT_EQ(ab.height[i], std::max(ha.height[i], hb.height[i]));
  EXPECT_GT(count_observed(ab), std::max(count_observed(ha), count_observed(hb)));
}

TEST(Heightmap, StridedViewsGiveTheSameResult) {
  const auto s = testdata::make_synthetic_scene(6, 200, 300);
  // Depth with padded rows and every second column; mask likewise.
  const int pad_cols = 2 * s.cols + 5;
  std::vector<std::uint16_t> depth(static_cast<std::size_t>(s.rows) * pad_cols, 0);
  std::vector<std::uint8_t> mask(depth.size(), 0);
  for (int v = 0; v < s.rows; ++v)
    for (int u = 0; u < s.cols; ++u) {
      depth[v * pad_cols + 2 * u] = s.depth_mm[v * s.cols + u];
      mask[v * pad_cols + 2 * u] = s.mask[v * s.cols + u];
    }
  ImageView<const std::uint16_t> dv(depth.data(), {s.rows, s.cols}, {pad_cols, 2});
  ImageView<const std::uint8_t> mv(mask.data(), {s.rows, s.cols}, {pad_cols, 2});
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  const Heightmap contiguous =
      make_heightmap({DepthFrame{DepthImage(s.depth_u16()), s.mask_view(), s.K, s.T_W_C}}, spec);
  const Heightmap strided = make_heightmap({DepthFrame{DepthImage(dv), mv, s.K, s.T_W_C}}, spec);
  expect_same(contiguous, strided, "strided input");
  // Strided outputs: write into every second column of a wider buffer.
  std::vector<float> out(static_cast<std::size_t>(spec.rows) * spec.cols * 2, -7.0f);
  ImageView<float> ov(out.data(), {spec.rows, spec.cols}, {2 * spec.cols, 2});
  heightmap_from_depth({DepthFrame{DepthImage(s.depth_u16()), {}, s.K, s.T_W_C}}, spec,
                       {ov, {}, {}});
  for (int r = 0; r < spec.rows; ++r)
    for (int c = 0; c < spec.cols; ++c) {
      ASSERT_EQ(out[r * 2 * spec.cols + 2 * c], contiguous.at(r, c));
      ASSERT_EQ(out[r * 2 * spec.cols + 2 * c + 1], -7.0f);  // gaps untouched
    }
}

TEST(Heightmap, BitIdenticalForOneAndTwoThreadsAndAcrossRuns) {
  const auto s = testdata::make_synthetic_scene(7);
  DepthFrame f{DepthImage(s.depth_u16()), s.mask_view(), s.K, s.T_W_C};
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  Heightmap one, two, again;
  // Arenas, not global_control: the library's chunking reads the arena's concurrency, which
  // global_control does not change (the split was the same in both runs before; found by a
  // review). Four is more threads than CI's two cores: the chunks still follow it.
  tbb::task_arena(1).execute([&] { one = make_heightmap({f}, spec); });
  tbb::task_arena(4).execute([&] {
    two = make_heightmap({f}, spec);
    again = make_heightmap({f}, spec);
  });
  expect_same(one, two, "1 vs 2 threads");
  expect_same(two, again, "run to run");
}

TEST(Heightmap, PointsMatchReferenceAndDepthPath) {
  const auto s = testdata::make_synthetic_scene(8);
  DepthFrame f{DepthImage(s.depth_f32()), {}, s.K, s.T_W_C};
  std::vector<float> xyz = reference::backproject(f);
  const std::size_t n = xyz.size() / 3;
  std::vector<std::uint8_t> mask(n);
  std::mt19937 rng(3);
  for (auto& m : mask) m = rng() % 4 == 0;
  for (auto spec : {HeightmapSpec::safepicking(0.0, 0.0), HeightmapSpec::reorientbot(0.05, 0.0)}) {
    const Heightmap got = make_heightmap(points_view<const float>(xyz.data(), n),
                                         array_view<const std::uint8_t>(mask.data(), n), spec);
    expect_same(got, reference::heightmap_points_sort_scatter(xyz, mask, spec), "points");
    // Without masks, points from back-projection give exactly the depth path's heightmap.
    const Heightmap pts = make_heightmap(points_view<const float>(xyz.data(), n), {}, spec);
    expect_same(pts, make_heightmap({f}, spec), "points vs depth");
  }
  // Padded xyzw layout.
  std::vector<float> xyzw(4 * n, 9.0f);
  for (std::size_t i = 0; i < n; ++i)
    for (int k = 0; k < 3; ++k) xyzw[4 * i + k] = xyz[3 * i + k];
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  expect_same(make_heightmap(points_view<const float>(xyzw.data(), n, 4), {}, spec),
              make_heightmap(points_view<const float>(xyz.data(), n), {}, spec), "xyzw");
}

TEST(Heightmap, SevenScenesFramesMatchReferenceBitExact) {
  const std::string dir = testdata::sevenscenes_dir();
  if (dir.empty())
    GTEST_SKIP() << "7-Scenes frames not found under PILEKIT_DATA=" << testdata::data_dir();
  const auto frames = testdata::load_rgbd_folder(dir);
  ASSERT_EQ(frames.size(), 33u);
  const CameraIntrinsics K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
  EXPECT_EQ(K.fx, 585.0);
  const HeightmapSpec spec = testdata::kitchen_spec(frames);
  std::vector<DepthFrame> views;
  for (const auto& fr : frames) {
    views.push_back(DepthFrame{DepthImage(fr.view()), {}, K, fr.T_W_C});
    expect_same(make_heightmap({views.back()}, spec),
                reference::heightmap_sort_scatter({views.back()}, spec), fr.stem.c_str());
  }
  const Heightmap fused = make_heightmap(views, spec);
  expect_same(fused, reference::heightmap_sort_scatter(views, spec), "33 fused frames");
  EXPECT_GT(count_observed(fused), 25000u);  // 27,818 of 65,536 cells are seen by these frames
}

// A NaN height is no height: the cell is left out like an excluded one (it once counted as
// compared and unchanged).
TEST(HeightmapDifferenceMetric, NanCellsAreNotCompared) {
  const int rows = 8, cols = 8;
  std::vector<float> before(rows * cols, 0.1f), after(before);
  after[3] = 0.2f;  // changed
  after[4] = std::nanf("");
  before[5] = std::nanf("");
  std::vector<std::uint8_t> changed(rows * cols, 9);
  const auto d = heightmap_difference(image_view<const float>(before.data(), rows, cols),
                                      image_view<const float>(after.data(), rows, cols), {}, {},
                                      0.004, 0.01, image_view(changed.data(), rows, cols));
  EXPECT_EQ(d.compared_cells, rows * cols - 2);
  EXPECT_EQ(d.changed_cells, 1);
  EXPECT_NEAR(d.changed_fraction_percent, 100.0 / (rows * cols - 2), 1e-9);
  EXPECT_EQ(changed[4], 0);
  EXPECT_EQ(changed[5], 0);
}

TEST(HeightmapDifferenceMetric, CountsChangedCellsAndVolume) {
  const int rows = 32, cols = 40;
  std::vector<float> before(rows * cols, 0.1f), after(before);
  std::vector<std::uint8_t> target(rows * cols, 0);
  after[5] = 0.13f;   // +3 cm: changed
  after[6] = 0.105f;  // +5 mm: below the 1 cm threshold
  after[7] = 0.05f;   // -5 cm: changed
  after[100] = 0.5f;  // changed but a target cell: excluded
  target[100] = 1;
  std::vector<std::uint8_t> changed(rows * cols, 9);
  const auto d = heightmap_difference(image_view<const float>(before.data(), rows, cols),
                                      image_view<const float>(after.data(), rows, cols),
                                      image_view<const std::uint8_t>(target.data(), rows, cols), {},
                                      0.004, 0.01, image_view(changed.data(), rows, cols));
  EXPECT_EQ(d.compared_cells, rows * cols - 1);
  EXPECT_EQ(d.changed_cells, 2);
  EXPECT_NEAR(d.changed_fraction_percent, 200.0 / (rows * cols - 1), 1e-9);
  EXPECT_NEAR(d.volume_litres, (0.03 + 0.05) * 0.004 * 0.004 * 1000.0, 1e-9);
  EXPECT_EQ(changed[5], 1);
  EXPECT_EQ(changed[6], 0);
  EXPECT_EQ(changed[7], 1);
  EXPECT_EQ(changed[100], 0);
  const auto r = reference::difference(before, after, target, 0.004, 0.01);
  EXPECT_EQ(r.changed_cells, d.changed_cells);
  EXPECT_NEAR(r.volume_litres, d.volume_litres, 1e-9);
}

TEST(HeightmapDifferenceMetric, BeforeAfterOfMovedBox) {
  // A non-target box moves by 3 cm: the metric sees both its old and new footprint.
  auto s0 = testdata::make_synthetic_scene(9, 480, 640, Eigen::Vector3d(0, 0, 0.9), 3);
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  const Heightmap h0 = make_heightmap(
      {DepthFrame{DepthImage(s0.depth_f32()), s0.mask_view(), s0.K, s0.T_W_C}}, spec);
  const auto d_same =
      heightmap_difference(image_view<const float>(h0.height.data(), 128, 128),
                           image_view<const float>(h0.height.data(), 128, 128), {}, {}, 0.004);
  EXPECT_EQ(d_same.changed_cells, 0);
  EXPECT_EQ(d_same.volume_litres, 0.0);
  // The same pile after a non-target box was pushed 3 cm along x, rendered again.
  testdata::SyntheticScene s1 = s0;
  s1.boxes[1].cx += 0.03;
  testdata::render_scene(s1);
  const Heightmap h1 = make_heightmap(
      {DepthFrame{DepthImage(s1.depth_f32()), s1.mask_view(), s1.K, s1.T_W_C}}, spec);
  const std::vector<float>& moved = h1.height;
  const auto d =
      heightmap_difference(image_view<const float>(h0.height.data(), 128, 128),
                           image_view<const float>(moved.data(), 128, 128),
                           image_view<const std::uint8_t>(h0.mask.data(), 128, 128), {}, 0.004);
  EXPECT_GT(d.changed_cells, 50);
  EXPECT_GT(d.volume_litres, 0.0);
  const auto r = reference::difference(h0.height, moved, h0.mask, 0.004, 0.01);
  EXPECT_EQ(d.changed_cells, r.changed_cells);
  EXPECT_NEAR(d.volume_litres, r.volume_litres, 1e-6);
}

TEST(HeightmapFillHoles, ReproducesAPlaneAndLeavesBorderRegionsEmpty) {
  // A tilted plane is harmonic, so the discrete Laplace solve must reproduce it in the holes.
  const int rows = 64, cols = 48;
  std::vector<float> h(rows * cols);
  std::vector<std::uint8_t> obs(rows * cols, 1);
  auto plane = [](int r, int c) { return 0.1f + 0.002f * r - 0.001f * c; };
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c) h[r * cols + c] = plane(r, c);
  for (int r = 10; r < 30; ++r)
    for (int c = 5; c < 20; ++c) obs[r * cols + c] = 0, h[r * cols + c] = 0;  // enclosed hole
  for (int r = 40; r < 50; ++r)
    for (int c = 0; c < 6; ++c) obs[r * cols + c] = 0, h[r * cols + c] = 0;  // touches the border
  const std::int64_t filled = fill_heightmap_holes(
      image_view(h.data(), rows, cols), image_view<const std::uint8_t>(obs.data(), rows, cols));
  EXPECT_EQ(filled, 20 * 15);
  for (int r = 10; r < 30; ++r)
    for (int c = 5; c < 20; ++c) ASSERT_NEAR(h[r * cols + c], plane(r, c), 1e-5);
  for (int r = 40; r < 50; ++r)
    for (int c = 0; c < 6; ++c) ASSERT_EQ(h[r * cols + c], 0.0f);
}

TEST(HeightmapFillHoles, MatchesGaussSeidelOnRealHoles) {
  auto s = testdata::make_synthetic_scene(10, 480, 640, Eigen::Vector3d(0, 0, 0.8), 6);
  // Knock out blobs of depth so the heightmap gets enclosed holes.
  std::mt19937 rng(10);
  for (int k = 0; k < 30; ++k) {
    const int v0 = rng() % 440, u0 = rng() % 600;
    for (int v = v0; v < v0 + 25; ++v)
      for (int u = u0; u < u0 + 25; ++u) s.depth_m[v * 640 + u] = 0;
  }
  HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  const Heightmap raw =
      make_heightmap({DepthFrame{DepthImage(s.depth_f32()), {}, s.K, s.T_W_C}}, spec);
  spec.fill_holes = true;
  const Heightmap filled =
      make_heightmap({DepthFrame{DepthImage(s.depth_f32()), {}, s.K, s.T_W_C}}, spec);
  std::vector<float> ref = raw.height;
  reference::fill_holes_gauss_seidel(ref, raw.observed, 128, 128);
  int holes = 0;
  for (std::size_t i = 0; i < ref.size(); ++i) {
    ASSERT_NEAR(filled.height[i], ref[i], 1e-5) << i;
    holes += raw.observed[i] == 0 && filled.height[i] != 0;
    ASSERT_EQ(filled.observed[i], raw.observed[i]);  // observed reports measured cells only
  }
  EXPECT_GT(holes, 20);
}

TEST(HeightmapThreads, ConcurrentAndNestedCallsMatchSequentialResults) {
  // Independent calls from several user threads, and calls made from inside oneTBB tasks (where a
  // waiting thread may pick up another call's work), must not share any scratch state.
  std::vector<testdata::SyntheticScene> scenes;
  for (unsigned i = 0; i < 6; ++i)
    scenes.push_back(testdata::make_synthetic_scene(100 + i, 240, 320));
  const HeightmapSpec spec = HeightmapSpec::safepicking(0, 0);
  auto build = [&](int i) {
    const auto& s = scenes[i];
    return make_heightmap({DepthFrame{DepthImage(s.depth_u16()), s.mask_view(), s.K, s.T_W_C}},
                          spec);
  };
  std::vector<Heightmap> sequential;
  for (int i = 0; i < 6; ++i) sequential.push_back(build(i));
  for (int round = 0; round < 3; ++round) {
    std::vector<Heightmap> threaded(6), nested(6);
    std::vector<std::thread> threads;
    for (int i = 0; i < 6; ++i) threads.emplace_back([&, i] { threaded[i] = build(i); });
    for (auto& t : threads) t.join();
#ifndef PILEKIT_STD_THREADS  // TSan builds: TBB's hand-off back to this thread is invisible to TSan
    tbb::parallel_for(0, 6, [&](int i) { nested[i] = build(i); });
#else
    nested = threaded;
#endif
    for (int i = 0; i < 6; ++i) {
      expect_same(threaded[i], sequential[i], "std::thread");
      expect_same(nested[i], sequential[i], "nested in tbb");
    }
  }
}

// The test support's 16-bit PNG reader (libpng): the first 7-Scenes depth frame decodes to the
// values OpenCV's imread gave (sum, valid count and a position-weighted checksum, read with
// OpenCV 4.6 when the reader was changed), and a truncated or foreign file is kParseError, not a
// crash (libpng's error path longjmps).
TEST(TestSupport, DepthPngReaderDecodesAndRefusesBrokenFiles) {
  const std::string dir = testdata::sevenscenes_dir();
  if (dir.empty())
    GTEST_SKIP() << "7-Scenes frames not found under PILEKIT_DATA=" << testdata::data_dir();
  const auto frames = testdata::load_rgbd_folder(dir, 1);
  ASSERT_EQ(frames.size(), 1u);
  const testdata::RgbdFrame& f = frames[0];
  ASSERT_EQ(f.stem, "frame-000150");
  ASSERT_EQ(f.rows, 480);
  ASSERT_EQ(f.cols, 640);
  std::uint64_t sum = 0, valid = 0, weighted = 0;
  for (std::size_t i = 0; i < f.depth.size(); ++i) {
    sum += f.depth[i];
    valid += f.depth[i] != 0;
    weighted += static_cast<std::uint64_t>(f.depth[i]) * (i + 1) % 1000003;
  }
  EXPECT_EQ(sum, 489973122u);
  EXPECT_EQ(valid, 270326u);
  EXPECT_EQ(weighted, 135329428287u);
  // broken copies in a folder of their own
  std::ifstream in(dir + "/frame-000150.depth.png", std::ios::binary);
  const std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  ASSERT_GT(bytes.size(), 1000u);
  const std::string pose = dir + "/frame-000150.pose.txt";
  for (const auto& broken :
       {bytes.substr(0, bytes.size() / 2), bytes.substr(0, 40), std::string("not a png at all")}) {
    const std::string tmp = testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_png_" +
                            std::to_string(broken.size()) + "/";
    ::mkdir(tmp.c_str(), 0755);
    std::ofstream(tmp + "frame-000150.depth.png", std::ios::binary) << broken;
    std::ifstream pin(pose);
    std::ofstream(tmp + "frame-000150.pose.txt") << pin.rdbuf();
    try {
      testdata::load_rgbd_folder(tmp);
      ADD_FAILURE() << broken.size() << "-byte file loaded";
    } catch (const Error& e) {
      EXPECT_EQ(e.code(), ErrorCode::kParseError) << e.what();
      EXPECT_NE(std::string(e.what()).find("is not a 16-bit depth PNG"), std::string::npos);
    }
  }
}
