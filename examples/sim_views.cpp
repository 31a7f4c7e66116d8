// Builds a settled pile in Bullet and renders RGB-D + instance masks of it with Embree from a few
// viewpoints around it: the sensing front end of the reference pick pipeline, on its own.
//   pilekit_sim_views [--ycb DIR] [--objects N] [--seed S] [--out DIR]
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <iostream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>

#include "examples/cli.hpp"
#include "examples/sim/frame_io.hpp"
#include "examples/sim/renderer.hpp"
#include "examples/sim/world.hpp"

using namespace pilekit_sim;

namespace {}  // namespace

int main(int argc, char** argv) {
  std::string ycb, out = "out/sim";
  int objects = 8;
  unsigned seed = 1;
  pilekit_examples::Cli cli(
      argc, argv, "usage: pilekit_sim_views [--ycb DIR] [--objects N] [--seed S] [--out DIR]\n");
  try {
    while (cli.next()) {
      if (cli.is("--ycb"))
        ycb = cli.value();
      else if (cli.is("--objects"))
        objects = static_cast<int>(cli.integer(1, 20));
      else if (cli.is("--seed"))
        seed = static_cast<unsigned>(cli.integer(0, 4294967295LL));
      else if (cli.is("--out"))
        out = cli.value();
      else
        cli.unknown();
    }
  } catch (const pilekit_examples::CliError& e) {
    return cli.fail(e);
  }
  if (cli.help()) return 0;
  try {
    const std::vector<ObjectModel> models = ycb.empty() ? procedural_models() : ycb_models(ycb);
    std::filesystem::create_directories(out);
    std::mt19937 rng(seed);
    PileOptions opt;
    opt.num_objects = objects;
    World world;
    const auto t0 = std::chrono::steady_clock::now();
    const int attempts = build_pile(world, models, opt, rng);
    const double pile_s =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (attempts == 0) {
      std::cerr << "pile did not settle in " << opt.max_settle_seconds << " s simulated\n";
      return 1;
    }
    std::printf("pile of %d objects settled (attempt %d, %.2f s wall)\n", world.num_objects(),
                attempts, pile_s);
    Renderer renderer;
    renderer.add_mesh(
        make_box({0.4f, 0.4f, 0.025f}), 0, {0.55f, 0.5f, 0.45f},
        Eigen::Isometry3d(Eigen::Translation3d(opt.center.x(), opt.center.y(), -0.025)));
    for (int i = 0; i < world.num_objects(); ++i) {
      const ObjectModel& m = world.object_model(i);
      renderer.add_mesh(m.visual, static_cast<uint16_t>(i + 1), m.color, world.object_pose(i));
      const Eigen::Vector3d p = world.object_pose(i).translation();
      std::printf("  object %d %-20s at (%.3f, %.3f, %.3f)\n", i + 1, m.name.c_str(), p.x(), p.y(),
                  p.z());
    }
    const pilekit::CameraIntrinsics K{525.0, 525.0, 319.5, 239.5};
    const Eigen::Vector3d target(opt.center.x(), opt.center.y(), 0.05);
    for (int view = 0; view < 3; ++view) {
      const double a = 2.0 * M_PI * view / 3.0;
      const Eigen::Vector3d eye =
          target + Eigen::Vector3d(0.3 * std::cos(a), 0.3 * std::sin(a), 0.45);
      const auto t1 = std::chrono::steady_clock::now();
      const RgbdFrame f = renderer.render(K, look_at(eye, target), 640, 480, 0.001, &rng);
      const double ms =
          std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t1).count();
      size_t valid = 0;
      for (float d : f.depth) valid += d > 0;
      std::printf("view %d: %zu valid depth pixels, rendered in %.1f ms\n", view, valid, ms);
      write_rgbd_pngs(f, out + "/view" + std::to_string(view));
    }
    return 0;
  } catch (const std::exception& e) {
    std::cerr << "error: " << e.what() << "\n";
    return 1;
  }
}
