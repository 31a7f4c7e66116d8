// `make demo` until the pick pipeline exists: heightmaps of a built-in synthetic pile (no data
// needed) before and after one box moves, the safety metric between them, hole filling, and --
// when the 7-Scenes frames are present -- the 33 real kitchen frames fused into one map.
// Writes PNGs to --out (default out/demo) and prints where they are.

#include <sys/stat.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "examples/cli.hpp"
#include "pilekit/pilekit.hpp"
#include "support/data.hpp"

using namespace pilekit;

namespace {

std::string g_out = "out/demo";

/// Creates the folder (and its parents); an error says why (mkdir's errors were ignored before,
/// and the PNGs' writes failed later without the reason; found by a review).
void mkdirs(const std::string& path) {
  std::error_code ec;
  std::filesystem::create_directories(path, ec);
  if (ec) throw Error(ErrorCode::kIoError, "cannot create " + path + ": " + ec.message());
}

// Colour-mapped float image (0 = black for empty), scaled to [lo, hi], enlarged for viewing.
std::string save_float(const std::string& name, const float* data, int rows, int cols, float lo,
                       float hi, const std::uint8_t* valid = nullptr, int scale = 4) {
  cv::Mat u8(rows, cols, CV_8UC1);
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c) {
      const float v = (data[r * cols + c] - lo) / (hi - lo);
      u8.at<std::uint8_t>(r, c) =
          static_cast<std::uint8_t>(std::min(255.0f, std::max(0.0f, v * 255.0f)));
    }
  cv::Mat color;
  cv::applyColorMap(u8, color, cv::COLORMAP_VIRIDIS);
  if (valid)
    for (int r = 0; r < rows; ++r)
      for (int c = 0; c < cols; ++c)
        if (!valid[r * cols + c]) color.at<cv::Vec3b>(r, c) = cv::Vec3b(0, 0, 0);
  // Heightmap row 0 is the smallest y: flip so +y points up in the picture, as seen from above.
  cv::flip(color, color, 0);
  if (scale > 1) cv::resize(color, color, cv::Size(), scale, scale, cv::INTER_NEAREST);
  const std::string path = g_out + "/" + name + ".png";
  if (!cv::imwrite(path, color)) throw Error(ErrorCode::kIoError, "cannot write " + path);
  return path;
}

std::string save_mask(const std::string& name, const std::uint8_t* m, int rows, int cols, bool flip,
                      int scale) {
  cv::Mat u8(rows, cols, CV_8UC1);
  for (int i = 0; i < rows * cols; ++i) u8.data[i] = m[i] ? 255 : 0;
  if (flip) cv::flip(u8, u8, 0);
  if (scale > 1) cv::resize(u8, u8, cv::Size(), scale, scale, cv::INTER_NEAREST);
  const std::string path = g_out + "/" + name + ".png";
  if (!cv::imwrite(path, u8)) throw Error(ErrorCode::kIoError, "cannot write " + path);
  return path;
}

double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

void synthetic() {
  std::printf(
      "\n[1] built-in synthetic pile: 6 boxes on a table, camera 0.75 m above, 640 x 480\n");
  const auto before = testdata::make_synthetic_scene(42);
  const HeightmapSpec spec = HeightmapSpec::safepicking(0.0, 0.0);
  const DepthFrame f0{DepthImage(before.depth_u16()), before.mask_view(), before.K, before.T_W_C};
  auto t0 = std::chrono::steady_clock::now();
  const Heightmap h0 = make_heightmap({f0}, spec);
  const double t_build = ms_since(t0);
  std::printf(
      "    heightmap 128 x 128 x 4 mm (SafePicking spec) in %.3f ms (first call, cold) on %d CPU "
      "thread(s), SIMD %s\n",
      t_build, cpu_thread_count(), cpu_simd_target().c_str());
  std::printf("    wrote %s\n", save_float("synthetic_depth", before.depth_m.data(), before.rows,
                                           before.cols, 0.5f, 0.8f, nullptr, 1)
                                    .c_str());
  std::printf("    wrote %s\n", save_mask("synthetic_target_mask_image", before.mask.data(),
                                          before.rows, before.cols, false, 1)
                                    .c_str());
  std::printf("    wrote %s\n", save_float("heightmap_before", h0.height.data(), 128, 128, 0.0f,
                                           0.3f, h0.observed.data())
                                    .c_str());
  std::printf("    wrote %s\n",
              save_mask("heightmap_target_mask", h0.mask.data(), 128, 128, true, 4).c_str());

  // A second view from the other side fills the occlusion shadows.
  const auto side = testdata::make_synthetic_scene(42, 480, 640, Eigen::Vector3d(-0.2, 0.15, 0.7));
  const DepthFrame f1{DepthImage(side.depth_u16()), side.mask_view(), side.K, side.T_W_C};
  const Heightmap fused = make_heightmap({f0, f1}, spec);
  std::size_t seen0 = 0, seen2 = 0;
  for (int i = 0; i < 128 * 128; ++i) seen0 += h0.observed[i], seen2 += fused.observed[i];
  std::printf("    two views fused by max: observed cells %zu -> %zu of 16384\n", seen0, seen2);
  std::printf("    wrote %s\n", save_float("heightmap_two_views", fused.height.data(), 128, 128,
                                           0.0f, 0.3f, fused.observed.data())
                                    .c_str());

  HeightmapSpec filled_spec = spec;
  filled_spec.fill_holes = true;
  const Heightmap filled = make_heightmap({f0}, filled_spec);
  std::size_t n_filled = 0;
  for (int i = 0; i < 128 * 128; ++i) n_filled += !h0.observed[i] && filled.height[i] != 0.0f;
  std::printf("    Laplace hole filling (CHOLMOD): %zu enclosed empty cells filled\n", n_filled);
  std::printf(
      "    wrote %s\n",
      save_float("heightmap_holes_filled", filled.height.data(), 128, 128, 0.0f, 0.3f).c_str());

  // "After": the same pile with a non-target box pushed 6 cm along x (what a careless extraction
  // does); the safety metric compares the maps outside the target's cells.
  testdata::SyntheticScene after = before;
  after.boxes[1].cx += 0.06;
  testdata::render_scene(after);
  const Heightmap h1 = make_heightmap(
      {DepthFrame{DepthImage(after.depth_u16()), after.mask_view(), after.K, after.T_W_C}}, spec);
  std::vector<std::uint8_t> changed(128 * 128);
  const auto d = heightmap_difference(image_view<const float>(h0.height.data(), 128, 128),
                                      image_view<const float>(h1.height.data(), 128, 128),
                                      image_view<const std::uint8_t>(h0.mask.data(), 128, 128),
                                      image_view<const std::uint8_t>(h1.mask.data(), 128, 128),
                                      spec.cell_size, 0.01, image_view(changed.data(), 128, 128));
  std::printf(
      "    after moving box 1 by 6 cm: changed %.2f %% of compared cells, difference volume %.3f "
      "litres\n",
      d.changed_fraction_percent, d.volume_litres);
  std::vector<float> diff(128 * 128);
  for (int i = 0; i < 128 * 128; ++i) diff[i] = std::fabs(h1.height[i] - h0.height[i]);
  std::printf("    wrote %s\n", save_float("heightmap_after", h1.height.data(), 128, 128, 0.0f,
                                           0.3f, h1.observed.data())
                                    .c_str());
  std::printf("    wrote %s\n",
              save_float("heightmap_difference", diff.data(), 128, 128, 0.0f, 0.15f).c_str());
  std::printf("    wrote %s\n",
              save_mask("heightmap_difference_mask", changed.data(), 128, 128, true, 4).c_str());
}

void kitchen() {
  const std::string dir = testdata::sevenscenes_dir();
  if (dir.empty()) {
    std::printf("\n[2] 7-Scenes frames not found under PILEKIT_DATA=%s: real-data part skipped\n",
                testdata::data_dir().c_str());
    return;
  }
  std::printf("\n[2] 7-Scenes redkitchen (%s)\n", dir.c_str());
  const auto frames = testdata::load_rgbd_folder(dir);
  if (frames.empty()) {
    std::printf("    no frames in %s: real-data part skipped\n", dir.c_str());
    return;
  }
  const CameraIntrinsics K = testdata::load_intrinsics(dir + "/camera-intrinsics.txt");
  const HeightmapSpec spec = testdata::kitchen_spec(frames);  // 256 x 256 x 1 cm along world z
  std::vector<DepthFrame> views;
  for (const auto& f : frames) views.push_back(DepthFrame{DepthImage(f.view()), {}, K, f.T_W_C});
  const auto t0 = std::chrono::steady_clock::now();
  const Heightmap one = make_heightmap({views[0]}, spec);
  const double t1 = ms_since(t0);
  const auto t2 = std::chrono::steady_clock::now();
  const Heightmap all = make_heightmap(views, spec);
  const double t3 = ms_since(t2);
  std::size_t s1 = 0, s33 = 0;
  float lo = 1e9f, hi = -1e9f;
  for (int i = 0; i < 256 * 256; ++i) {
    s1 += one.observed[i];
    s33 += all.observed[i];
    if (all.observed[i]) lo = std::min(lo, all.height[i]), hi = std::max(hi, all.height[i]);
  }
  std::printf(
      "    %zu frames; 1 frame: %zu cells seen (%.3f ms); all %zu fused by max: %zu cells (%.3f "
      "ms)\n",
      frames.size(), s1, t1, frames.size(), s33, t3);
  std::printf("    max z per cell spans %.2f .. %.2f m in the world frame\n", lo, hi);
  std::printf("    wrote %s\n", save_float("kitchen_heightmap_1frame", one.height.data(), 256, 256,
                                           lo, hi, one.observed.data(), 2)
                                    .c_str());
  std::printf("    wrote %s\n",
              save_float("kitchen_heightmap_" + std::to_string(frames.size()) + "frames",
                         all.height.data(), 256, 256, lo, hi, all.observed.data(), 2)
                  .c_str());
}

void grasp_ik() {
  std::printf(
      "\n[3] suction grasps on the synthetic pile: batched IK for the Panda, FCL collision "
      "checks\n");
  // The pile sits 0.5 m in front of the robot base (the scene's origin is its centre).
  const auto scene = testdata::make_synthetic_scene(42);
  const Eigen::Vector3d pile(0.5, 0.0, 0.0);
  const KinematicChain arm = KinematicChain::panda(KinematicChain::panda_suction_tool());
  std::vector<Transform> grasps;
  for (const auto& b : scene.boxes) {
    // Tool z (the suction direction) pointing down onto the box top, 1 cm above it.
    Transform T = Transform::Identity();
    T.linear() = Eigen::AngleAxisd(M_PI, Eigen::Vector3d::UnitX()).toRotationMatrix();
    T.translation() = pile + Eigen::Vector3d(b.cx, b.cy, b.top + 0.01);
    grasps.push_back(T);
  }
  IkOptions opt;
  opt.free_tool_z_rotation = true;
  const auto t0 = std::chrono::steady_clock::now();
  const IkResult r = IkSolver(arm, opt).solve(grasps);
  const double t_ik = ms_since(t0);
  std::printf(
      "    IK for %zu grasp poses (free rotation about the suction axis): %lld solved in %.3f ms\n",
      grasps.size(), static_cast<long long>(r.solved()), t_ik);
  const std::string urdf = testdata::data_dir() + "/panda/panda.urdf";
  struct stat st;
  if (::stat(urdf.c_str(), &st) != 0) {
    std::printf("    Panda URDF not found under PILEKIT_DATA: collision checks skipped\n");
    return;
  }
  RobotCollisionModel model = RobotCollisionModel::from_urdf_file(urdf, arm);
  // The table (top at z = 0) and the boxes, in the robot base frame.
  model.add_box(Transform(Eigen::Translation3d(pile + Eigen::Vector3d(0, 0, -0.025))),
                Eigen::Vector3d(0.8, 0.8, 0.05));
  for (const auto& b : scene.boxes)
    model.add_box(Transform(Eigen::Translation3d(pile + Eigen::Vector3d(b.cx, b.cy, 0.5 * b.top))),
                  Eigen::Vector3d(2 * b.hx, 2 * b.hy, b.top));
  for (std::size_t i = 0; i < grasps.size(); ++i) {
    const Eigen::VectorXd q = r.q.col(static_cast<Eigen::Index>(i));
    const bool self = model.self_collision(q), hit = model.scene_collision(q);
    std::string first;
    if (self || hit) {
      const auto pairs = model.colliding_pairs(q);
      if (!pairs.empty()) first = " (" + pairs[0].first + " - " + pairs[0].second + ")";
    }
    std::printf("    box %zu: IK %s (%.2g mm, %.2g deg), self collision %s, scene collision %s%s\n",
                i, r.success[i] ? "ok" : "failed", 1000 * r.position_error[i],
                r.rotation_error[i] * 180 / M_PI, self ? "yes" : "no", hit ? "yes" : "no",
                first.c_str());
  }
}

}  // namespace

int main(int argc, char** argv) {
  pilekit_examples::Cli cli(argc, argv, "usage: pilekit_demo [--out DIR]\n");
  try {
    while (cli.next()) {
      if (cli.is("--out"))
        g_out = cli.value();
      else
        cli.unknown();
    }
  } catch (const pilekit_examples::CliError& e) {
    return cli.fail(e);
  }
  if (cli.help()) return 0;
  if (g_out.empty()) {  // ("" + "/" + name wrote into the root folder; found by a review)
    std::fprintf(stderr, "pilekit_demo: --out needs a folder, not an empty string\n");
    return 2;
  }
  try {
    mkdirs(g_out);
    std::printf(
        "pilekit %s demo: heightmaps and grasp IK (CUDA backend built: %s, CUDA devices: %d)\n",
        PILEKIT_VERSION_STRING, built_with_cuda() ? "yes" : "no", cuda_device_count());
    synthetic();
    kitchen();
    grasp_ik();
    std::printf("\nPNGs are in %s/\n", g_out.c_str());
  } catch (const std::exception& e) {  // pilekit::Error, and OpenCV's or the library's others
    std::fprintf(stderr, "demo failed: %s\n", e.what());
    return 1;
  }
  return 0;
}
