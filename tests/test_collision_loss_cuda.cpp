// CUDA voxelization vs the CPU backend, bit for bit (same kernels/collision_loss.hpp math, arg-min
// by packed 64-bit atomicMin with the same tie-break), and the CUDA collision loss and refinement
// vs the CPU backend: on a GPU (skipped cleanly without one) and, on every build with CUDA, the
// CUDA kernels' phase functions run on the host (detail::collision_loss_cuda_emulated), elements
// and blocks in ascending and descending order.

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <random>
#include <string>
#include <vector>

#include "api/src/pose_refinement_cuda.hpp"
#include "pilekit/buffer.hpp"
#include "pilekit/pose_refinement.hpp"
#include "reference/collision_loss_reference.hpp"

using namespace pilekit;

namespace {

std::string no_gpu_message() {
  return std::string("no CUDA device (") +
         (built_with_cuda() ? "the CUDA runtime reports none or no driver"
                            : "pilekit built without CUDA") +
         "): CUDA collision loss tests skipped";
}

CollisionLossOptions opts(VoxelizeVariant v, LossNormalization n) {
  CollisionLossOptions o;
  o.variant = v;
  o.normalization = n;
  return o;
}

struct LossCase {
  std::string name;
  reference::Scene scene;
  CollisionLossOptions options;
};

// The reference scenes of tests/test_collision_loss.cpp, both variants and normalisations, with
// and without the fused other/free grids, a grid wider than 32 and the bench-sized scene.
std::vector<LossCase> loss_cases() {
  std::vector<LossCase> c;
  const VoxelizeVariant variants[] = {VoxelizeVariant::kWindowed, VoxelizeVariant::kDense};
  const LossNormalization norms[] = {LossNormalization::kPerObjectMean,
                                     LossNormalization::kBatchSum};
  for (VoxelizeVariant v : variants)
    for (LossNormalization n : norms) {
      const std::string tag = std::string(v == VoxelizeVariant::kDense ? "dense" : "windowed") +
                              (n == LossNormalization::kBatchSum ? "/batch" : "/mean");
      c.push_back({"4x120x12 " + tag, reference::random_scene(4, 120, 12, 3), opts(v, n)});
      c.push_back({"10x400x32 " + tag, reference::random_scene(10, 400, 32, 4), opts(v, n)});
    }
  reference::Scene bare = reference::random_scene(5, 200, 16, 11);
  bare.use_other = false;
  c.push_back({"5x200x16 no other", bare, {}});
  bare.use_other = true;
  bare.use_free = false;
  c.push_back({"5x200x16 no free", bare, {}});
  c.push_back({"3x300x40", reference::random_scene(3, 300, 40, 3), {}});
  c.push_back({"2x150x12", reference::random_scene(2, 150, 12, 9), {}});
  CollisionLossOptions off;
  off.sdf_offset = 0.004;
  c.push_back({"6x300x32 sdf_offset", reference::random_scene(6, 300, 32, 21), off});
  return c;
}

// CUDA (or emulated) vs CPU: the per-voxel float math is the same, only the double sums run in
// another order (observed differences: about 1e-16 of the loss and of the largest gradient).
::testing::AssertionResult LossClose(const CollisionLossResult& got,
                                     const CollisionLossResult& cpu) {
  if (!(std::fabs(got.loss - cpu.loss) <= 1e-12 * std::max(1.0, std::fabs(cpu.loss))))
    return ::testing::AssertionFailure() << "loss " << got.loss << " vs " << cpu.loss;
  if (got.gradient.rows() != cpu.gradient.rows() || got.gradient.cols() != 7)
    return ::testing::AssertionFailure() << "gradient shape";
  const double scale = std::max(1e-30, cpu.gradient.cwiseAbs().maxCoeff());
  for (Eigen::Index n = 0; n < cpu.gradient.rows(); ++n) {
    for (int i = 0; i < 7; ++i)
      if (!(std::fabs(got.gradient(n, i) - cpu.gradient(n, i)) <= 1e-12 * scale))
        return ::testing::AssertionFailure() << "gradient(" << n << ", " << i << ") "
                                             << got.gradient(n, i) << " vs " << cpu.gradient(n, i);
    if (!(std::fabs(got.positive[n] - cpu.positive[n]) <= 1e-12) ||
        !(std::fabs(got.negative[n] - cpu.negative[n]) <= 1e-12))
      return ::testing::AssertionFailure() << "L+/L- of object " << n;
  }
  return ::testing::AssertionSuccess();
}

bool BitEqual(const CollisionLossResult& a, const CollisionLossResult& b) {
  return std::memcmp(&a.loss, &b.loss, sizeof(double)) == 0 &&
         (a.gradient.array() == b.gradient.array()).all() &&
         (a.positive.array() == b.positive.array()).all() &&
         (a.negative.array() == b.negative.array()).all();
}

::testing::AssertionResult RefineClose(const RefineResult& got, const RefineResult& cpu) {
  if (got.iterations != cpu.iterations || got.stopped_early != cpu.stopped_early ||
      got.loss_history.size() != cpu.loss_history.size())
    return ::testing::AssertionFailure()
           << "iterations " << got.iterations << " vs " << cpu.iterations << ", history "
           << got.loss_history.size() << " vs " << cpu.loss_history.size();
  for (std::size_t i = 0; i < cpu.loss_history.size(); ++i)
    if (!(std::fabs(got.loss_history[i] - cpu.loss_history[i]) <= 1e-12))
      return ::testing::AssertionFailure() << "loss_history[" << i << "] " << got.loss_history[i]
                                           << " vs " << cpu.loss_history[i];
  for (std::size_t n = 0; n < cpu.translations.size(); ++n)
    if (!((got.quaternions_xyzw[n] - cpu.quaternions_xyzw[n]).cwiseAbs().maxCoeff() <= 1e-10 &&
          (got.translations[n] - cpu.translations[n]).cwiseAbs().maxCoeff() <= 1e-10))
      return ::testing::AssertionFailure() << "pose of object " << n;
  return ::testing::AssertionSuccess();
}

}  // namespace

TEST(CollisionVoxelizeCuda, MatchesCpuBitForBit) {
  if (!Device::cuda(0).is_available())
    GTEST_SKIP() << "no CUDA device ("
                 << (built_with_cuda() ? "the CUDA runtime reports none or no driver"
                                       : "pilekit built without CUDA")
                 << "): CUDA voxelization tests skipped";
  const Device gpu = Device::cuda(0);
  std::mt19937 rng(5);
  std::uniform_real_distribution<float> U(0, 1);
  const int n = 3000, G = 32;
  VoxelGridSpec g;
  g.origin = Eigen::Vector3d(-0.1, -0.1, 0.0);
  g.pitch = 0.0066;
  g.size = G;
  std::vector<float> p, sdf;
  for (int i = 0; i < n; ++i) {
    for (int a = 0; a < 3; ++a)
      p.push_back(float(g.origin[a] + g.pitch * G * (1.2 * U(rng) - 0.1)));
    sdf.push_back(0.02f * (U(rng) - 0.3f));
  }
  for (VoxelizeVariant v : {VoxelizeVariant::kWindowed, VoxelizeVariant::kDense}) {
    CollisionLossOptions o;
    o.variant = v;
    const std::size_t nv = std::size_t(G) * G * G;
    std::vector<float> cg(nv), cs(nv), ci(nv), cgrad(3 * n);
    voxelize_points(points_view(p.data(), n), array_view(sdf.data(), n), g, o,
                    {grid_view(cg.data(), G, G, G), grid_view(cs.data(), G, G, G),
                     grid_view(ci.data(), G, G, G)});
    auto dp = DeviceBuffer<float>::from_host(p, gpu);
    auto ds = DeviceBuffer<float>::from_host(sdf, gpu);
    DeviceBuffer<float> dg(nv, gpu), dsu(nv, gpu), din(nv, gpu), dgrad(3 * n, gpu);
    voxelize_points(points_view<const float>(dp.data(), n, 3, gpu),
                    array_view<const float>(ds.data(), n, gpu), g, o,
                    {grid_view(dg.data(), G, G, G, gpu), grid_view(dsu.data(), G, G, G, gpu),
                     grid_view(din.data(), G, G, G, gpu)},
                    gpu);
    EXPECT_EQ(dg.to_host(), cg);
    EXPECT_EQ(dsu.to_host(), cs);
    EXPECT_EQ(din.to_host(), ci);
    // backward with the outputs themselves as upstream gradients
    voxelize_points_backward(points_view(p.data(), n), array_view(sdf.data(), n), g, o,
                             grid_view<const float>(cg.data(), G, G, G),
                             grid_view<const float>(cs.data(), G, G, G), {},
                             points_view(cgrad.data(), n));
    voxelize_points_backward(points_view<const float>(dp.data(), n, 3, gpu),
                             array_view<const float>(ds.data(), n, gpu), g, o,
                             grid_view<const float>(dg.data(), G, G, G, gpu),
                             grid_view<const float>(dsu.data(), G, G, G, gpu), {},
                             points_view(dgrad.data(), n, 3, gpu), gpu);
    EXPECT_EQ(dgrad.to_host(), cgrad);
  }
}

// The CUDA loss kernels' phase functions run on the host: checks the packing, the indexing, the
// pair/block tables and the reductions on machines without a GPU; ascending and descending
// element/block order give bit-identical results (the arg-min is order-free, the trees fixed).
TEST(CollisionLossCuda, KernelsEmulatedOnTheHostMatchTheCpu) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  for (const LossCase& c : loss_cases()) {
    const auto objects = c.scene.objects();
    const auto grids = c.scene.fused();
    const CollisionLossResult cpu = collision_loss(objects, grids, c.options);
    const CollisionLossResult emu = detail::collision_loss_cuda_emulated(objects, grids, c.options);
    EXPECT_TRUE(LossClose(emu, cpu)) << c.name;
    const CollisionLossResult rev =
        detail::collision_loss_cuda_emulated(objects, grids, c.options, true);
    EXPECT_TRUE(BitEqual(rev, emu)) << c.name;
    EXPECT_GT(cpu.gradient.norm(), 0.0) << c.name;
  }
}

// CollisionProblem's CUDA branch (scene uploaded once by the constructor, reused by every
// evaluate) with the kernels emulated on the host: at several poses, the values of the emulated
// collision_loss for the objects at those poses, bit for bit, in either element order, for both
// variants and normalisations.
TEST(CollisionLossCuda, ProblemEmulatedOnTheHostEqualsTheEmulatedLossAtEveryPose) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  std::mt19937 rng(9);
  std::normal_distribution<double> n01(0.0, 1.0);
  const reference::Scene scene = reference::random_scene(5, 250, 32, 13);
  for (const VoxelizeVariant v : {VoxelizeVariant::kWindowed, VoxelizeVariant::kDense})
  for (const LossNormalization nm : {LossNormalization::kPerObjectMean,
                                     LossNormalization::kBatchSum}) {
    const CollisionLossOptions o = opts(v, nm);
    for (const bool reverse : {false, true}) {
      const CollisionProblem problem =
          detail::collision_problem_cuda_emulated(scene.objects(), scene.fused(), o, reverse);
      ASSERT_EQ(problem.object_count(), 5);
      const Eigen::MatrixXd P0 = problem.initial_poses();
      for (int k = 0; k < 3; ++k) {
        Eigen::MatrixXd P = P0;
        if (k > 0)
          for (int n = 0; n < 5; ++n)
            for (int i = 0; i < 7; ++i) P(n, i) += (i < 4 ? 0.05 : 0.005) * n01(rng);
        std::vector<CollisionObject> objects = scene.objects();
        for (int n = 0; n < 5; ++n) {
          objects[n].quaternion_xyzw = P.row(n).head<4>().transpose();
          objects[n].translation = P.row(n).tail<3>().transpose();
        }
        const CollisionLossResult want =
            detail::collision_loss_cuda_emulated(objects, scene.fused(), o);
        const CollisionLossResult got = problem.evaluate(P);
        EXPECT_TRUE(BitEqual(got, want)) << k << (reverse ? " reverse" : "");
        EXPECT_TRUE(LossClose(got, collision_loss(objects, scene.fused(), o))) << k;
        EXPECT_GT(got.gradient.norm(), 0.0);
      }
    }
  }
}

TEST(CollisionLossCuda, RefinementEmulatedOnTheHostMatchesTheCpu) {
  if (!built_with_cuda()) GTEST_SKIP() << "pilekit was built without the CUDA backend";
  const reference::Scene s = reference::random_scene(6, 300, 32, 21);
  RefineOptions o;
  o.early_stop_patience = 0;  // all 30 iterations
  EXPECT_TRUE(RefineClose(detail::refine_poses_cuda_emulated(s.objects(), s.fused(), o),
                          refine_poses(s.objects(), s.fused(), o)));
  // the early stop (default rule) and a stop as soon as the rule can fire
  const reference::Scene e = reference::random_scene(3, 200, 16, 2);
  for (double threshold : {0.009, 1.0}) {
    RefineOptions stop;
    stop.max_iterations = 100;
    stop.early_stop_threshold = threshold;
    const RefineResult cpu = refine_poses(e.objects(), e.fused(), stop);
    if (threshold == 1.0) EXPECT_TRUE(cpu.stopped_early);
    EXPECT_TRUE(RefineClose(detail::refine_poses_cuda_emulated(e.objects(), e.fused(), stop), cpu))
        << threshold;
  }
}

TEST(CollisionLossCuda, MatchesTheCpu) {
  if (!Device::cuda(0).is_available()) GTEST_SKIP() << no_gpu_message();
  for (const LossCase& c : loss_cases()) {
    const auto objects = c.scene.objects();
    const auto grids = c.scene.fused();
    const CollisionLossResult cpu = collision_loss(objects, grids, c.options);
    const CollisionLossResult gpu = collision_loss(objects, grids, c.options, Device::cuda(0));
    EXPECT_TRUE(LossClose(gpu, cpu)) << c.name;
    // deterministic: bit-identical run to run, and to the host emulation of the same kernels
    EXPECT_TRUE(BitEqual(collision_loss(objects, grids, c.options, Device::cuda(0)), gpu))
        << c.name;
    EXPECT_TRUE(BitEqual(detail::collision_loss_cuda_emulated(objects, grids, c.options), gpu))
        << c.name;
  }
}

TEST(RefinePosesCuda, MatchesTheCpu) {
  if (!Device::cuda(0).is_available()) GTEST_SKIP() << no_gpu_message();
  const reference::Scene s = reference::random_scene(6, 300, 32, 21);
  RefineOptions o;
  o.early_stop_patience = 0;
  const RefineResult gpu = refine_poses(s.objects(), s.fused(), o, Device::cuda(0));
  EXPECT_TRUE(RefineClose(gpu, refine_poses(s.objects(), s.fused(), o)));
  EXPECT_EQ(refine_poses(s.objects(), s.fused(), o, Device::cuda(0)).loss_history,
            gpu.loss_history);
  const reference::Scene e = reference::random_scene(3, 200, 16, 2);
  for (double threshold : {0.009, 1.0}) {
    RefineOptions stop;
    stop.max_iterations = 100;
    stop.early_stop_threshold = threshold;
    EXPECT_TRUE(RefineClose(refine_poses(e.objects(), e.fused(), stop, Device::cuda(0)),
                            refine_poses(e.objects(), e.fused(), stop)))
        << threshold;
  }
}

TEST(CollisionLossCuda, DeviceChecks) {
  const reference::Scene s = reference::random_scene(2, 50, 8, 1);
  EXPECT_EQ(supports(Op::kCollisionLoss, Device::cuda(0)), built_with_cuda());
  EXPECT_EQ(supports(Op::kRefinePoses, Device::cuda(0)), built_with_cuda());
  try {
    collision_loss(s.objects(), s.fused(), {}, Device::cuda(99));
    ADD_FAILURE() << "cuda:99 accepted";
  } catch (const Error& e) {
    EXPECT_EQ(e.code(), ErrorCode::kDeviceUnavailable);
  }
  if (Device::cuda(0).is_available()) {
    // validation as on the CPU: a NaN sdf is refused before anything runs
    reference::Scene bad = s;
    bad.sdf[1][3] = NAN;
    try {
      refine_poses(bad.objects(), bad.fused(), {}, Device::cuda(0));
      ADD_FAILURE() << "NaN sdf accepted";
    } catch (const Error& e) {
      EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
      EXPECT_NE(std::string(e.what()).find("objects[1].sdf"), std::string::npos) << e.what();
    }
  }
}
