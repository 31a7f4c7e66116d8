// Differentiable voxelization and collision loss vs the naive scalar reference
// (tests/reference/collision_loss_reference.*): values, finite-difference gradients (double),
// equivalence of the culled union formulation with per-object re-voxelization, determinism
// across thread counts, refinement, and bad input.

#include <gtest/gtest.h>
#include <hwy/targets.h>
#include <tbb/task_arena.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <random>
#include <string>

#include "api/src/pose_refinement_cuda.hpp"
#include "backends/cpu/cpu_info.hpp"
#include "pilekit/pose_refinement.hpp"
#include "reference/collision_loss_reference.hpp"
#include "support/expect_error.hpp"
#include "support/simd_targets.hpp"

using namespace pilekit;
using pilekit::testdata::ThrowsError;

namespace {

CollisionLossOptions opts(VoxelizeVariant v, LossNormalization n) {
  CollisionLossOptions o;
  o.variant = v;
  o.normalization = n;
  return o;
}

const VoxelizeVariant kVariants[] = {VoxelizeVariant::kWindowed, VoxelizeVariant::kDense};
const LossNormalization kNorms[] = {LossNormalization::kPerObjectMean,
                                    LossNormalization::kBatchSum};

double max_abs(const std::vector<double>& v) {
  double m = 0;
  for (double x : v) m = std::max(m, std::fabs(x));
  return m;
}

// Random points around a small grid, sdf in [-0.5, 1.5] pitches.
struct PointSet {
  std::vector<float> p, sdf;
  VoxelGridSpec g;
};
PointSet random_points(int n, int G, std::uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> U(0, 1);
  PointSet s;
  s.g.origin = Eigen::Vector3d(-0.1, 0.05, 0.2);
  s.g.pitch = 0.01;
  s.g.size = G;
  for (int i = 0; i < n; ++i) {
    for (int a = 0; a < 3; ++a)
      s.p.push_back(float(s.g.origin[a] + s.g.pitch * (-2.0 + (G + 4.0) * U(rng))));
    s.sdf.push_back(float(0.01 * (2.0 * U(rng) - 0.5)));
  }
  return s;
}

}  // namespace

TEST(CollisionVoxelize, MatchesNaiveReference) {
  for (VoxelizeVariant v : kVariants) {
    const PointSet s = random_points(150, 10, 7);
    const int G = s.g.size, n = 150;
    std::vector<float> grid(G * G * G, -1), surf(G * G * G, -1), ins(G * G * G, -1);
    voxelize_points(points_view(s.p.data(), n), array_view(s.sdf.data(), n), s.g,
                    opts(v, LossNormalization::kPerObjectMean),
                    {grid_view(grid.data(), G, G, G), grid_view(surf.data(), G, G, G),
                     grid_view(ins.data(), G, G, G)});
    std::vector<float> ref;
    std::vector<int> arg;
    reference::naive_voxelize(s.p, s.g, v == VoxelizeVariant::kDense, ref, arg);
    float max_in = 0;
    for (float x : s.sdf) max_in = std::max(max_in, x);
    int occupied = 0;
    for (int k = 0; k < G * G * G; ++k) {
      ASSERT_NEAR(grid[k], ref[k], 1e-5) << "voxel " << k;
      const float w_in = arg[k] < 0 ? 0 : std::max(s.sdf[arg[k]], 0.0f) / max_in;
      const float w_s = arg[k] < 0 || s.sdf[arg[k]] < 0 ? 0 : 1 - w_in;
      ASSERT_NEAR(ins[k], ref[k] * w_in, 1e-5);
      ASSERT_NEAR(surf[k], ref[k] * w_s, 1e-5);
      occupied += grid[k] > 0;
    }
    EXPECT_GT(occupied, 100);
  }
}

TEST(CollisionVoxelize, BackwardMatchesFiniteDifferences) {
  for (VoxelizeVariant v : kVariants) {
    const int n = 40, G = 8;
    const PointSet s = random_points(n, G, 11);
    std::mt19937 rng(3);
    std::uniform_real_distribution<float> U(-1, 1);
    std::vector<float> ug(G * G * G), us(G * G * G), ui(G * G * G);
    for (auto* u : {&ug, &us, &ui})
      for (float& x : *u) x = U(rng);
    std::vector<float> grad(3 * n, 7.0f);
    voxelize_points_backward(points_view(s.p.data(), n), array_view(s.sdf.data(), n), s.g,
                             opts(v, LossNormalization::kPerObjectMean),
                             grid_view(ug.data(), G, G, G), grid_view(us.data(), G, G, G),
                             grid_view(ui.data(), G, G, G), points_view(grad.data(), n));
    // f(points) = sum ug*grid + us*surface + ui*inside, surface/inside weights constant
    double max_in = 0;
    for (float x : s.sdf) max_in = std::max(max_in, double(x));
    auto f = [&](const std::vector<double>& p) {
      std::vector<double> val;
      std::vector<int> arg;
      reference::naive_voxelize(p, s.g, v == VoxelizeVariant::kDense, val, arg);
      double r = 0;
      for (std::size_t k = 0; k < val.size(); ++k) {
        if (arg[k] < 0) continue;
        const double sd = s.sdf[arg[k]];
        const double w_in = std::max(sd, 0.0) / max_in, w_s = sd >= 0 ? 1 - w_in : 0;
        r += val[k] * (ug[k] + us[k] * w_s + ui[k] * w_in);
      }
      return r;
    };
    std::vector<double> p(s.p.begin(), s.p.end()), fd(3 * n), err(3 * n);
    const double h = 1e-7;
    for (int i = 0; i < 3 * n; ++i) {
      std::vector<double> a = p, b = p;
      a[i] += h;
      b[i] -= h;
      fd[i] = (f(a) - f(b)) / (2 * h);
      err[i] = grad[i] - fd[i];
    }
    EXPECT_GT(max_abs(fd), 1.0);
    EXPECT_LE(max_abs(err) / max_abs(fd), 1e-3) << "variant " << int(v);
  }
}

TEST(CollisionLoss, MatchesNaiveReVoxelization) {
  // The library voxelizes the union of the other objects once per grid, culls objects whose
  // bounding sphere cannot reach the grid and only visits touched voxels; the reference
  // re-voxelizes every object into every grid over all voxels and takes the max.
  for (VoxelizeVariant v : kVariants)
    for (LossNormalization nm : kNorms)
      for (std::uint32_t seed : {1u, 2u}) {
        const reference::Scene s = reference::random_scene(4, 120, 12, seed);
        const CollisionLossResult r = collision_loss(s.objects(), s.fused(), opts(v, nm));
        const double ref =
            reference::naive_collision_loss(s, reference::scene_poses(s), opts(v, nm));
        EXPECT_NEAR(r.loss, ref, 1e-5) << "variant " << int(v) << " norm " << int(nm);
        EXPECT_GT(r.positive.maxCoeff(), 0.0) << "scene has no intersection: test is vacuous";
      }
}

TEST(CollisionLoss, BlockCullingSkipsOnlyPointsThePointCullDrops) {
  // The other objects' points are culled per grid in blocks of consecutive points (a block's
  // index-space box against the box of the voxels that matter) before the per-point cull. With
  // the block test off every point meets the per-point cull, so the points kept, and the loss and
  // gradient bits, must be the same. The scenes without fused other or free grids are the ones
  // where the voxels that matter leave room to cull: shrinking the block test's box by one voxel
  // changes their losses by about 1e-4 (the naive re-voxelization tests do not see that).
  auto same_bits = [](double a, double b) { return std::memcmp(&a, &b, sizeof a) == 0; };
  struct Shape {
    int N, P, G;
    std::uint32_t seed;
    bool other, free;
  };
  const Shape shapes[] = {{5, 200, 16, 11, false, true},
                          {5, 200, 16, 11, true, false},
                          {10, 400, 32, 4, false, false},
                          {10, 400, 32, 4, true, true},
                          {3, 300, 40, 3, false, true}};
  int cases = 0;
  for (VoxelizeVariant v : kVariants)
    for (LossNormalization nm : kNorms)
      for (const Shape& sh : shapes) {
        reference::Scene s = reference::random_scene(sh.N, sh.P, sh.G, sh.seed);
        s.use_other = sh.other;
        s.use_free = sh.free;
        const CollisionLossOptions o = opts(v, nm);
        const CollisionLossResult r = collision_loss(s.objects(), s.fused(), o);
        const CollisionLossResult all =
            detail::collision_loss_without_block_culling(s.objects(), s.fused(), o);
        const std::string name = std::to_string(sh.N) + "x" + std::to_string(sh.P) + "x" +
                                 std::to_string(sh.G) + (sh.other ? "" : " no other") +
                                 (sh.free ? "" : " no free") + " variant " +
                                 std::to_string(int(v)) + " norm " + std::to_string(int(nm));
        EXPECT_TRUE(same_bits(r.loss, all.loss)) << name << ": " << r.loss << " vs " << all.loss;
        ASSERT_EQ(r.gradient.rows(), all.gradient.rows());
        for (Eigen::Index n = 0; n < r.gradient.rows(); ++n)
          for (int i = 0; i < 7; ++i)
            EXPECT_TRUE(same_bits(r.gradient(n, i), all.gradient(n, i)))
                << name << " gradient(" << n << ", " << i << ")";
        EXPECT_GT(r.positive.maxCoeff(), 0.0) << name << ": no intersection, the test is vacuous";
        ++cases;
      }
  EXPECT_EQ(cases, 20);
}

TEST(CollisionLoss, MatchesNaiveReVoxelizationOnGridsWiderThan32) {
  // The CPU backend keeps one bit per voxel in 32-bit words along z: sizes 33 and 40 need two
  // words per row (dilation carries across words), 5 a partial word.
  for (int G : {5, 33, 40})
    for (VoxelizeVariant v : kVariants) {
      // (with 300 points per object, dropping the carry across words changes the loss by 2e-4)
      const reference::Scene s = reference::random_scene(3, 300, G, 3);
      const CollisionLossOptions o = opts(v, LossNormalization::kPerObjectMean);
      const CollisionLossResult r = collision_loss(s.objects(), s.fused(), o);
      const double ref = reference::naive_collision_loss(s, reference::scene_poses(s), o);
      EXPECT_NEAR(r.loss, ref, 1e-5) << "G " << G << " variant " << int(v);
      EXPECT_GT(r.positive.maxCoeff(), 0.0) << "scene has no intersection: test is vacuous";
    }
}

TEST(CollisionLoss, GradientMatchesFiniteDifferences) {
  for (VoxelizeVariant v : kVariants)
    for (LossNormalization nm : kNorms) {
      const reference::Scene s = reference::random_scene(3, 80, 12, 5);
      const CollisionLossOptions o = opts(v, nm);
      const CollisionLossResult r = collision_loss(s.objects(), s.fused(), o);
      const std::vector<double> x = reference::scene_poses(s);
      std::vector<double> fd(x.size()), err(x.size());
      // The windowed loss is piecewise smooth with small jumps where a point's 3x3x3 window
      // shifts (a voxel 1.5 voxels away enters or leaves at occupancy 0.25). A difference whose
      // forward and backward halves disagree straddles such a jump: retry with a smaller step.
      const double f0 = reference::naive_collision_loss(s, x, o);
      int straddled = 0;
      for (std::size_t i = 0; i < x.size(); ++i) {
        bool ok = false;
        for (double h : {1e-6, 3e-7, 1e-7, 3e-8}) {
          std::vector<double> a = x, b = x;
          a[i] += h;
          b[i] -= h;
          const double fa = reference::naive_collision_loss(s, a, o);
          const double fb = reference::naive_collision_loss(s, b, o);
          const double fwd = (fa - f0) / h, bwd = (f0 - fb) / h;
          fd[i] = (fa - fb) / (2 * h);
          if (std::fabs(fwd - bwd) <= 1e-3 * std::max(1.0, std::fabs(fd[i]))) {
            ok = true;
            break;
          }
          ++straddled;
        }
        EXPECT_TRUE(ok) << "parameter " << i << " has no smooth finite difference";
        err[i] = r.gradient(i / 7, i % 7) - fd[i];
      }
      EXPECT_LE(straddled, static_cast<int>(x.size()) / 2);
      for (std::size_t i = 0; i < x.size() && std::getenv("PK_DEBUG"); ++i)
        printf("%zu %g %g\n", i, r.gradient(i / 7, i % 7), fd[i]);
      EXPECT_GT(max_abs(fd), 1e-2);
      EXPECT_LE(max_abs(err) / max_abs(fd), 1e-3) << "variant " << int(v) << " norm " << int(nm);
    }
}

TEST(CollisionLoss, GradientReachesOtherObjects) {
  // Object 1's L+ depends on object 0's pose through nontarget_1: moving only that term must
  // show up in object 0's gradient. Checked by zeroing object 0's own grids' contribution.
  reference::Scene s = reference::random_scene(2, 150, 12, 9);
  s.t[1] = s.t[0] + Eigen::Vector3d(0.02, 0, 0);  // deep interpenetration
  s.grids[1] = VoxelGridSpec::centered(s.t[1], s.grids[1].pitch, s.G);
  std::fill(s.self[0].begin(), s.self[0].end(), 0.0f);
  std::fill(s.other[0].begin(), s.other[0].end(), 0.0f);
  std::fill(s.free[0].begin(), s.free[0].end(), 0.0f);
  std::vector<float> sdf0 = s.sdf[0];
  for (float& x : s.sdf[0]) x = -1;  // object 0 has no inside/surface weight in its own grid
  const CollisionLossResult r = collision_loss(s.objects(), s.fused());
  EXPECT_EQ(r.positive[0], 0.0);
  EXPECT_GT(r.positive[1], 0.0);
  EXPECT_GT(r.gradient.row(0).tail<3>().norm(), 1e-3);
}

// A pile 10 km from the world's 0 gives the loss and gradients of the same pile near it: the
// kernels work in the scene's frame (world minus the first grid's origin, in double). With float
// world coordinates (before), translations there rounded to 1 mm, about a tenth of these grids'
// pitch: the loss moved by 0.1-0.3 %, the gradients by 10-17 % of their largest component, and
// the refined translations by 0.4-1.5 mm.
TEST(CollisionLoss, FarFromTheWorldOriginMatchesTheSamePileNearIt) {
  const Eigen::Vector3d shift(1e4, -1e4, 5e3);
  for (VoxelizeVariant v : kVariants) {
    const reference::Scene near_s = reference::random_scene(4, 120, 12, 3);
    reference::Scene far_s = near_s;
    for (int n = 0; n < far_s.N; ++n) {
      far_s.t[n] += shift;
      far_s.grids[n].origin += shift;
    }
    const CollisionLossOptions o = opts(v, LossNormalization::kPerObjectMean);
    const CollisionLossResult a = collision_loss(near_s.objects(), near_s.fused(), o),
                              b = collision_loss(far_s.objects(), far_s.fused(), o);
    ASSERT_GT(a.positive.maxCoeff(), 0.0);  // the piles intersect
    EXPECT_NEAR(b.loss, a.loss, 1e-6 * std::fabs(a.loss)) << int(v);
    EXPECT_LE((b.gradient - a.gradient).cwiseAbs().maxCoeff(),
              1e-5 * a.gradient.cwiseAbs().maxCoeff())
        << int(v);
    // and a refinement moves the far pile as the near one
    RefineOptions ro;
    ro.loss = o;
    const RefineResult ra = refine_poses(near_s.objects(), near_s.fused(), ro),
                       rb = refine_poses(far_s.objects(), far_s.fused(), ro);
    ASSERT_EQ(ra.translations.size(), rb.translations.size());
    for (std::size_t n = 0; n < ra.translations.size(); ++n)
      EXPECT_LE((rb.translations[n] - shift - ra.translations[n]).norm(), 1e-6) << n;
  }
}

TEST(CollisionLoss, BitIdenticalForOneAndTwoThreads) {
  const reference::Scene s = reference::random_scene(10, 400, 32, 4);
  auto run = [&](int threads) {
    tbb::task_arena arena(threads);
    CollisionLossResult r;
    arena.execute([&] { r = collision_loss(s.objects(), s.fused()); });
    return r;
  };
  const CollisionLossResult a = run(1), b = run(2);
  EXPECT_EQ(std::memcmp(&a.loss, &b.loss, sizeof(double)), 0);
  EXPECT_TRUE((a.gradient.array() == b.gradient.array()).all());
  EXPECT_GT(a.gradient.norm(), 0.0);
  RefineResult ra, rb;
  {
    tbb::task_arena arena(1);
    arena.execute([&] { ra = refine_poses(s.objects(), s.fused()); });
  }
  {
    tbb::task_arena arena(2);
    arena.execute([&] { rb = refine_poses(s.objects(), s.fused()); });
  }
  EXPECT_EQ(ra.loss_history, rb.loss_history);
}

TEST(CollisionLoss, BitIdenticalOnEverySimdTarget) {
  // The CPU backend's vector passes (scatter, touched-voxel listing, per-voxel passes, partial
  // sums) are written for any lane count, with a scalar path on Highway's scalar target: the
  // loss and the gradient must not depend on which one runs. Grid sizes 32 (one mask word per
  // row) and 40 (two words, partial chunks), both variants.
  for (int G : {32, 40})
    for (VoxelizeVariant v : kVariants) {
      const reference::Scene s = reference::random_scene(6, 500, G, 11);
      const CollisionLossOptions o = opts(v, LossNormalization::kPerObjectMean);
      const CollisionLossResult want = collision_loss(s.objects(), s.fused(), o);
      ASSERT_GT(want.positive.maxCoeff(), 0.0) << "scene has no intersection: test is vacuous";
      // every target this build compiled and this CPU runs (sanitizer builds: AVX2 + baseline)
      const std::vector<std::int64_t> targets = testdata::usable_simd_targets();
      if (targets.size() < 2) GTEST_SKIP() << "fewer than two SIMD targets compiled and supported";
      int ran = 0;
      for (std::int64_t t : targets) {
        CollisionLossResult got;
        {
          const testdata::ForceSimdTarget force(t);
          got = collision_loss(s.objects(), s.fused(), o);
        }
        ++ran;
        EXPECT_EQ(std::memcmp(&got.loss, &want.loss, sizeof(double)), 0)
            << hwy::TargetName(t) << " G " << G << " variant " << int(v) << ": " << got.loss
            << " vs " << want.loss;
        EXPECT_TRUE((got.gradient.array() == want.gradient.array()).all())
            << hwy::TargetName(t) << " G " << G << " variant " << int(v);
      }
      EXPECT_EQ(ran, static_cast<int>(targets.size()));
    }
}

TEST(CollisionLoss, StridedAndContiguousInputsGiveTheSameBits) {
  // Contiguous points and sdf values are packed with vectors
  // (backends/cpu/collision_scene_cpu.cpp), strided views with scalar loops; per-call scenes come
  // from a pool, so a scene reused after a larger or a failed one must be rebuilt whole. All give
  // the same bits.
  const reference::Scene s = reference::random_scene(6, 333, 32, 21);  // 333: partial vectors
  const CollisionLossResult want = collision_loss(s.objects(), s.fused());
  ASSERT_GT(want.positive.maxCoeff(), 0.0) << "scene has no intersection: test is vacuous";
  // the same points and sdf values as padded rows (xyzw) and every other float
  std::vector<std::vector<float>> p4(s.N), sdf2(s.N);
  std::vector<CollisionObject> strided = s.objects();
  for (int n = 0; n < s.N; ++n) {
    const std::size_t k = s.sdf[n].size();
    p4[n].assign(4 * k, -7.0f);
    sdf2[n].assign(2 * k, std::nanf(""));  // the skipped floats must never be read
    for (std::size_t i = 0; i < k; ++i) {
      for (int a = 0; a < 3; ++a) p4[n][4 * i + a] = s.points[n][3 * i + a];
      sdf2[n][2 * i] = s.sdf[n][i];
    }
    strided[n].points = points_view<const float>(p4[n].data(), std::int64_t(k), 4);
    strided[n].sdf = ArrayView<const float>(sdf2[n].data(), {std::int64_t(k)}, {2});
  }
  const CollisionLossResult got = collision_loss(strided, s.fused());
  EXPECT_EQ(std::memcmp(&got.loss, &want.loss, sizeof(double)), 0)
      << got.loss << " vs " << want.loss;
  EXPECT_TRUE((got.gradient.array() == want.gradient.array()).all());
  // a smaller scene, then one refused half-way (a NaN sdf value inside a vector and past the
  // last whole vector), then the first scene again
  const reference::Scene small = reference::random_scene(2, 50, 8, 3);
  EXPECT_TRUE(std::isfinite(collision_loss(small.objects(), small.fused()).loss));
  for (int bad : {37, 330}) {
    reference::Scene broken = s;
    broken.sdf[4][bad] = std::nanf("");
    EXPECT_TRUE(ThrowsError([&] { collision_loss(broken.objects(), broken.fused()); },
                            ErrorCode::kInvalidArgument,
                            "objects[4].sdf[" + std::to_string(bad) + "]"));
  }
  const CollisionLossResult again = collision_loss(s.objects(), s.fused());
  EXPECT_EQ(std::memcmp(&again.loss, &want.loss, sizeof(double)), 0);
  EXPECT_TRUE((again.gradient.array() == want.gradient.array()).all());
  const RefineResult ra = refine_poses(s.objects(), s.fused()),
                     rb = refine_poses(strided, s.fused());
  EXPECT_EQ(ra.loss_history, rb.loss_history);
}

TEST(RefinePoses, ReducesLossAndIntersection) {
  const reference::Scene s = reference::random_scene(6, 300, 32, 21);
  RefineOptions o;
  o.early_stop_patience = 0;
  o.max_iterations = 30;
  const RefineResult r = refine_poses(s.objects(), s.fused(), o);
  ASSERT_EQ(r.iterations, 30);
  ASSERT_EQ(r.loss_history.size(), 31u);
  EXPECT_LT(r.loss_history.back(), r.loss_history.front());
  // With empty self grids the loss is the mean of L+ alone, so refinement must reduce the
  // intersection itself (with self grids, L- may win over L+ in some scenes).
  reference::Scene bare = s;
  for (auto& g : bare.self) std::fill(g.begin(), g.end(), 0.0f);
  const RefineResult rb = refine_poses(bare.objects(), bare.fused(), o);
  reference::Scene after = bare;
  for (int n = 0; n < s.N; ++n)
    after.q[n] = rb.quaternions_xyzw[n], after.t[n] = rb.translations[n];
  const double before_pos = collision_loss(bare.objects(), bare.fused()).positive.sum();
  const double after_pos = collision_loss(after.objects(), after.fused()).positive.sum();
  EXPECT_GT(before_pos, 0.0);
  EXPECT_LT(after_pos, before_pos);
  for (const auto& q : r.quaternions_xyzw) {
    EXPECT_NEAR(q.norm(), 1.0, 1e-12);
    EXPECT_GE(q[3], 0.0);
  }
  // The initial quaternions' scale does not change the refinement (they are normalised first).
  // Norms 2 and 1/2 normalise to the same bits (sqrt(4 a) = 2 sqrt(a) exactly), so those runs
  // agree bit for bit; unit inputs agree to rounding. Adam on the raw values made a quaternion
  // of norm 2 rotate half as fast as one of norm 1, and one of norm 1/2 twice as fast.
  const auto scaled_by = [&](double k) {
    std::vector<CollisionObject> v = s.objects();
    for (auto& ob : v) ob.quaternion_xyzw = ob.quaternion_xyzw.normalized() * k;
    return refine_poses(v, s.fused(), o);
  };
  const RefineResult r2 = scaled_by(2.0), rh = scaled_by(0.5), r1 = scaled_by(1.0);
  EXPECT_EQ(r2.loss_history, rh.loss_history);
  for (int n = 0; n < s.N; ++n) {
    EXPECT_EQ(r2.quaternions_xyzw[n], rh.quaternions_xyzw[n]);
    EXPECT_EQ(r2.translations[n], rh.translations[n]);
    EXPECT_LT((r2.quaternions_xyzw[n] - r1.quaternions_xyzw[n]).norm(), 1e-6);
    EXPECT_LT((r2.translations[n] - r1.translations[n]).norm(), 1e-7);
  }
}

// MoreFusion's loss observer (its ROS refinement node), restated: a window of the last `window`
// deltas that fills from the start, tested after every step; `patience` consecutive passes stop.
// Returns the number of Adam steps after which it stops the loss history h, or -1.
static int observer_stop(const std::vector<double>& h, int window, double threshold, int patience,
                         bool full_window) {
  std::vector<double> deltas;
  int passed = 0;
  for (std::size_t i = 0; i < h.size(); ++i) {
    if (i > 0) {
      deltas.push_back(std::fabs(h[i - 1] - h[i]));
      if (static_cast<int>(deltas.size()) > window) deltas.erase(deltas.begin());
      if (!full_window || static_cast<int>(deltas.size()) == window) {
        const double max_delta = *std::max_element(deltas.begin(), deltas.end());
        passed = max_delta < threshold ? passed + 1 : 0;
      }
    }
    if (passed >= patience) return static_cast<int>(i) + 1;  // stops after the step of loss i
  }
  return -1;
}

TEST(RefinePoses, EarlyStopFollowsTheRule) {
  const reference::Scene s = reference::random_scene(3, 200, 16, 2);
  RefineOptions o;
  o.max_iterations = 500;
  o.early_stop_threshold = 0.5;  // large: the rule must fire as soon as it can
  const RefineResult r = refine_poses(s.objects(), s.fused(), o);
  ASSERT_TRUE(r.stopped_early);
  // the window fills from the start: the 2nd, 3rd and 4th losses give 3 passing tests
  EXPECT_EQ(r.iterations, o.early_stop_patience + 1);
  EXPECT_EQ(static_cast<int>(r.loss_history.size()), r.iterations + 1);
  o.early_stop_full_window = true;  // only full windows: after window + patience steps
  const RefineResult rf = refine_poses(s.objects(), s.fused(), o);
  ASSERT_TRUE(rf.stopped_early);
  EXPECT_EQ(rf.iterations, o.early_stop_window + o.early_stop_patience);
  EXPECT_EQ(static_cast<int>(rf.loss_history.size()), rf.iterations + 1);
  o.early_stop_full_window = false;
  o.early_stop_threshold = 0;  // never fires
  o.max_iterations = 15;
  const RefineResult r2 = refine_poses(s.objects(), s.fused(), o);
  EXPECT_FALSE(r2.stopped_early);
  EXPECT_EQ(r2.iterations, 15);
  EXPECT_EQ(r2.loss_history.size(), 16u);
}

TEST(RefinePoses, EarlyStopMatchesMoreFusionsObserver) {
  const reference::Scene s = reference::random_scene(4, 300, 16, 5);
  RefineOptions full;
  full.max_iterations = 40;
  full.early_stop_patience = 0;
  const RefineResult all = refine_poses(s.objects(), s.fused(), full);
  ASSERT_EQ(all.loss_history.size(), 41u);
  // thresholds around the history's own deltas, so that some stop mid-run
  std::vector<double> d;
  for (std::size_t i = 1; i < all.loss_history.size(); ++i)
    d.push_back(std::fabs(all.loss_history[i] - all.loss_history[i - 1]));
  std::sort(d.begin(), d.end());
  int mid_run = 0;
  for (const bool fw : {false, true})
    for (const double th :
         {d[d.size() / 4], d[d.size() / 2], d[3 * d.size() / 4], d.back(), 0.009, 1.0}) {
      SCOPED_TRACE(testing::Message() << "threshold " << th << " full_window " << fw);
      RefineOptions o;
      o.max_iterations = 40;
      o.early_stop_threshold = th;
      o.early_stop_full_window = fw;
      const RefineResult r = refine_poses(s.objects(), s.fused(), o);
      const int expect =
          observer_stop(all.loss_history, o.early_stop_window, th, o.early_stop_patience, fw);
      if (expect < 0 || expect >= o.max_iterations) {
        EXPECT_FALSE(r.stopped_early);
        EXPECT_EQ(r.iterations, o.max_iterations);
        continue;
      }
      ++mid_run;
      ASSERT_TRUE(r.stopped_early);
      ASSERT_EQ(r.iterations, expect);
      ASSERT_EQ(static_cast<int>(r.loss_history.size()), expect + 1);
      for (int i = 0; i < expect; ++i) EXPECT_EQ(r.loss_history[i], all.loss_history[i]) << i;
      // the returned poses are those after `expect` steps, and the last loss is theirs
      RefineOptions fixed = full;
      fixed.max_iterations = expect;
      const RefineResult ref = refine_poses(s.objects(), s.fused(), fixed);
      EXPECT_EQ(r.loss_history.back(), ref.loss_history.back());
      for (std::size_t n = 0; n < r.translations.size(); ++n) {
        EXPECT_EQ(r.translations[n], ref.translations[n]);
        EXPECT_EQ(r.quaternions_xyzw[n], ref.quaternions_xyzw[n]);
      }
    }
  EXPECT_GE(mid_run, 3);  // the thresholds above must exercise the rule
}

// ---- bad input: ErrorCode, argument named, nothing modified ----------------------------------

TEST(CollisionLossBadInput, RejectsAndModifiesNothing) {
  reference::Scene s = reference::random_scene(2, 50, 8, 1);
  const reference::Scene orig = s;
  auto loss = [&](std::vector<CollisionObject> o, std::vector<FusedGrids> g) {
    return [o, g] { collision_loss(o, g); };
  };
  auto refine = [&](std::vector<CollisionObject> o, std::vector<FusedGrids> g) {
    return [o, g] { refine_poses(o, g); };
  };
  for (auto make : {+[](std::vector<CollisionObject> o, std::vector<FusedGrids> g) {
                      return std::function<void()>([o, g] { collision_loss(o, g); });
                    },
                    +[](std::vector<CollisionObject> o, std::vector<FusedGrids> g) {
                      return std::function<void()>([o, g] { refine_poses(o, g); });
                    }}) {
    auto o = s.objects();
    auto g = s.fused();
    o[1].points = points_view(s.points[1].data(), 0);
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument, "objects[1].points"));
    o = s.objects();
    o[0].translation[2] = std::nan("");
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument, "objects[0].translation"));
    o = s.objects();
    o[1].quaternion_xyzw[0] = INFINITY;
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument, "objects[1].quaternion"));
    o = s.objects();
    o[0].quaternion_xyzw.setZero();
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument, "norm"));
    o = s.objects();
    g[1].self = grid_view(s.self[1].data(), 8, 8, 4);
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kShapeMismatch, "grids[1].self"));
    g = s.fused();
    o[0].grid.size = 9;
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kShapeMismatch, "grids[0].self"));
    o = s.objects();
    g[0].pitch = o[0].grid.pitch * 1.5;
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kShapeMismatch, "pitch"));
    g = s.fused();
    o[0].grid.pitch = 0;
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument, "objects[0].grid.pitch"));
    o = s.objects();
    s.sdf[1][7] = std::nanf("");
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument, "objects[1].sdf[7]"));
    s.sdf[1][7] = orig.sdf[1][7];
    // fused values outside [0, 1] (a negative self grid made L- silently 0, other = 5 gave
    // L+ > 1), and a model point beyond 1e6 m (its bounding radius overflowed a float)
    s.self[1][3] = -1.0f;
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument,
                            std::vector<std::string>{"grids[1].self", "voxel 3", "[0, 1]"}));
    s.self[1][3] = orig.self[1][3];
    s.other[0][5] = 5.0f;
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument,
                            std::vector<std::string>{"grids[0].other", "voxel 5", "[0, 1]"}));
    s.other[0][5] = orig.other[0][5];
    s.free[1][0] = std::nanf("");
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument,
                            std::vector<std::string>{"grids[1].free", "non-finite"}));
    s.free[1][0] = orig.free[1][0];
    s.points[0][4] = 3e38f;
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kInvalidArgument,
                            std::vector<std::string>{"objects[0].points", "1e6 m"}));
    s.points[0][4] = orig.points[0][4];
    g.pop_back();
    EXPECT_TRUE(ThrowsError(make(o, g), ErrorCode::kShapeMismatch, "grids"));
    EXPECT_TRUE(ThrowsError(make({}, {}), ErrorCode::kInvalidArgument, "objects"));
  }
  (void)loss;
  (void)refine;
  EXPECT_EQ(s.points, orig.points);
  EXPECT_EQ(s.sdf, orig.sdf);
  EXPECT_EQ(s.self, orig.self);
  EXPECT_EQ(s.other, orig.other);
  EXPECT_EQ(s.free, orig.free);
}

// An sdf offset past float's range made the weights inf / inf: a finite loss (0) with NaN
// gradients (found by fuzz_collision_args). Such offsets are refused; a large legal one gives
// finite values.
TEST(CollisionLossBadInput, SdfOffsetBeyondRangeIsRefused) {
  const reference::Scene s = reference::random_scene(2, 50, 8, 1);
  CollisionLossOptions o;
  o.sdf_offset = 2.5e161;
  EXPECT_TRUE(ThrowsError([&] { collision_loss(s.objects(), s.fused(), o); },
                          ErrorCode::kInvalidArgument, "options.sdf_offset"));
  EXPECT_TRUE(ThrowsError([&] { CollisionProblem p(s.objects(), s.fused(), o); },
                          ErrorCode::kInvalidArgument, "options.sdf_offset"));
  o.sdf_offset = -1e4;
  EXPECT_TRUE(ThrowsError([&] { collision_loss(s.objects(), s.fused(), o); },
                          ErrorCode::kInvalidArgument, "beyond +-1e3 m"));
  o.sdf_offset = 1e3;
  const CollisionLossResult r = collision_loss(s.objects(), s.fused(), o);
  EXPECT_TRUE(std::isfinite(r.loss));
  EXPECT_TRUE(r.gradient.allFinite());
}

TEST(CollisionLossBadInput, ReportsTheFirstBadObject) {
  // sdf weights and fused-grid scans run per object in parallel: the error must still name the
  // first bad object, whatever the scheduling
  reference::Scene s = reference::random_scene(6, 50, 8, 2);
  s.sdf[2][3] = std::nanf("");
  s.sdf[4][1] = std::nanf("");
  s.sdf[5][0] = std::nanf("");
  s.other[3][5] = INFINITY;
  for (int rep = 0; rep < 20; ++rep) {
    EXPECT_TRUE(ThrowsError([&] { collision_loss(s.objects(), s.fused()); },
                            ErrorCode::kInvalidArgument, "grids[3].other"));
  }
  s.other[3][5] = 0.0f;
  for (int rep = 0; rep < 20; ++rep)
    EXPECT_TRUE(ThrowsError([&] { collision_loss(s.objects(), s.fused()); },
                            ErrorCode::kInvalidArgument, "objects[2].sdf[3]"));
}

TEST(CollisionVoxelizeBadInput, RejectsAndLeavesOutputUnchanged) {
  PointSet s = random_points(20, 6, 1);
  const int G = 6;
  std::vector<float> grid(G * G * G, 3.0f), surf(G * G * G, 3.0f);
  const std::vector<float> before = grid;
  auto call = [&](VoxelGridSpec g, ArrayView<const float> sdf, int gs) {
    return [&, g, sdf, gs] {
      voxelize_points(points_view(s.p.data(), 20), sdf, g, {},
                      {grid_view(grid.data(), gs, gs, gs), grid_view(surf.data(), gs, gs, gs), {}});
    };
  };
  EXPECT_TRUE(ThrowsError(call(s.g, array_view(s.sdf.data(), 20), 5), ErrorCode::kShapeMismatch,
                          "out.grid"));
  VoxelGridSpec bad = s.g;
  bad.pitch = -1;
  EXPECT_TRUE(ThrowsError(call(bad, array_view(s.sdf.data(), 20), G), ErrorCode::kInvalidArgument,
                          "grid.pitch"));
  EXPECT_TRUE(ThrowsError(call(s.g, {}, G), ErrorCode::kNullPointer, "sdf"));
  s.sdf[3] = std::nanf("");
  EXPECT_TRUE(ThrowsError(call(s.g, array_view(s.sdf.data(), 20), G), ErrorCode::kInvalidArgument,
                          "sdf[3]"));
  s.sdf[3] = 0;
  s.p[4] = INFINITY;
  EXPECT_TRUE(ThrowsError(call(s.g, array_view(s.sdf.data(), 20), G), ErrorCode::kInvalidArgument,
                          "points"));
  EXPECT_EQ(grid, before);
  EXPECT_EQ(surf, before);
}

// A prepared CollisionProblem gives exactly collision_loss's values at any poses, for every
// variant and normalisation, and keeps its own copy of the fused grids.
TEST(CollisionProblem, EvaluateEqualsCollisionLossAtEveryPose) {
  std::mt19937 rng(5);
  std::normal_distribution<double> n01(0.0, 1.0);
  for (VoxelizeVariant v : kVariants)
    for (LossNormalization nm : kNorms) {
      auto scene = std::make_unique<reference::Scene>(reference::random_scene(6, 300, 32, 7));
      const CollisionLossOptions o = opts(v, nm);
      const CollisionProblem problem(scene->objects(), scene->fused(), o);
      ASSERT_EQ(problem.object_count(), 6);
      const Eigen::MatrixXd P0 = problem.initial_poses();
      for (int n = 0; n < 6; ++n) {
        for (int i = 0; i < 4; ++i) EXPECT_EQ(P0(n, i), scene->q[n][i]);
        for (int i = 0; i < 3; ++i) EXPECT_EQ(P0(n, 4 + i), scene->t[n][i]);
      }
      std::vector<Eigen::MatrixXd> poses = {P0};
      for (int k = 0; k < 3; ++k) {
        Eigen::MatrixXd P = P0;
        for (int n = 0; n < 6; ++n)
          for (int i = 0; i < 7; ++i) P(n, i) += (i < 4 ? 0.05 : 0.005) * n01(rng);
        poses.push_back(P);
      }
      std::vector<CollisionLossResult> want;
      for (const Eigen::MatrixXd& P : poses) {
        std::vector<CollisionObject> objects = scene->objects();
        for (int n = 0; n < 6; ++n) {
          objects[n].quaternion_xyzw = P.row(n).head<4>().transpose();
          objects[n].translation = P.row(n).tail<3>().transpose();
        }
        want.push_back(collision_loss(objects, scene->fused(), o));
      }
      scene.reset();  // the caller's grids and points are gone: the problem holds copies
      for (std::size_t k = 0; k < poses.size(); ++k) {
        const CollisionLossResult got = problem.evaluate(poses[k]);
        EXPECT_EQ(std::memcmp(&got.loss, &want[k].loss, sizeof(double)), 0) << k;
        EXPECT_TRUE((got.gradient.array() == want[k].gradient.array()).all()) << k;
        EXPECT_TRUE((got.positive.array() == want[k].positive.array()).all()) << k;
        EXPECT_TRUE((got.negative.array() == want[k].negative.array()).all()) << k;
        EXPECT_GT(got.gradient.norm(), 0.0);
      }
    }
}

TEST(CollisionProblemBadInput, RejectsBadPosesAndStaysUsable) {
  const reference::Scene s = reference::random_scene(4, 200, 32, 3);
  const CollisionProblem problem(s.objects(), s.fused());
  const Eigen::MatrixXd P = problem.initial_poses();
  const CollisionLossResult before = problem.evaluate(P);
  EXPECT_TRUE(ThrowsError([&] { problem.evaluate(Eigen::MatrixXd(3, 7)); },
                          ErrorCode::kShapeMismatch, "poses is 3 x 7, expected 4 x 7"));
  EXPECT_TRUE(ThrowsError([&] { problem.evaluate(Eigen::MatrixXd(4, 6)); },
                          ErrorCode::kShapeMismatch, "poses is 4 x 6"));
  Eigen::MatrixXd bad = P;
  bad(2, 5) = NAN;
  EXPECT_TRUE(ThrowsError([&] { problem.evaluate(bad); }, ErrorCode::kInvalidArgument,
                          "poses row 2.translation is not finite"));
  bad = P;
  bad.row(1).head<4>().setZero();
  EXPECT_TRUE(ThrowsError([&] { problem.evaluate(bad); }, ErrorCode::kInvalidArgument,
                          "poses row 1.quaternion_xyzw has norm 0"));
  const CollisionLossResult after = problem.evaluate(P);
  EXPECT_EQ(std::memcmp(&before.loss, &after.loss, sizeof(double)), 0);
  EXPECT_TRUE((before.gradient.array() == after.gradient.array()).all());
  // Moved: the new owner evaluates as before, the moved-from object refuses.
  CollisionProblem a(s.objects(), s.fused());
  CollisionProblem b(std::move(a));
  const CollisionLossResult moved = b.evaluate(P);
  EXPECT_EQ(std::memcmp(&before.loss, &moved.loss, sizeof(double)), 0);
  EXPECT_TRUE(ThrowsError([&] { a.evaluate(P); }, ErrorCode::kInvalidArgument, "moved from"));
  EXPECT_TRUE(ThrowsError([&] { a.object_count(); }, ErrorCode::kInvalidArgument, "moved from"));
  // The constructor checks the scene as collision_loss does.
  std::vector<FusedGrids> short_grids = s.fused();
  short_grids.pop_back();
  EXPECT_TRUE(ThrowsError([&] { CollisionProblem p(s.objects(), short_grids); },
                          ErrorCode::kShapeMismatch, "grids has 3 entries but objects has 4"));
  EXPECT_TRUE(ThrowsError([&] { CollisionProblem p({}, {}); }, ErrorCode::kInvalidArgument,
                          "objects is empty"));
}
