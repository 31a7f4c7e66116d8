// pilekit's collision loss and gradients vs the same loss in LibTorch autograd
// (tests/peers/collision_loss_torch.hpp) on random scenes: values within 1e-5, gradients within
// 1e-4 (relative to the largest component).

#include <gtest/gtest.h>

#include "pilekit/pose_refinement.hpp"
#include "reference/collision_loss_reference.hpp"

#ifdef PILEKIT_HAVE_TORCH
#include "peers/collision_loss_torch.hpp"
#endif

using namespace pilekit;

TEST(CollisionLossTorch, ValuesAndGradientsAgree) {
#ifdef PILEKIT_HAVE_TORCH
  for (VoxelizeVariant v : {VoxelizeVariant::kWindowed, VoxelizeVariant::kDense})
    for (LossNormalization nm : {LossNormalization::kPerObjectMean, LossNormalization::kBatchSum})
      for (std::uint32_t seed : {3u, 8u}) {
        const reference::Scene s = reference::random_scene(5, 300, 16, seed);
        CollisionLossOptions o;
        o.variant = v;
        o.normalization = nm;
        const CollisionLossResult r = collision_loss(s.objects(), s.fused(), o);
        // double precision autograd as the reference
        const torch_peer::TorchScene ts = torch_peer::make_torch_scene(s, o, torch::kFloat64);
        torch::Tensor poses = torch_peer::poses_tensor(s, torch::kFloat64).requires_grad_(true);
        torch::Tensor loss = torch_peer::collision_loss(ts, poses);
        loss.backward();
        EXPECT_NEAR(r.loss, loss.item<double>(), 1e-5);
        torch::Tensor g = poses.grad();
        double scale = 0, err = 0;
        for (int n = 0; n < s.N; ++n)
          for (int i = 0; i < 7; ++i) {
            const double tg = g[n][i].item<double>();
            scale = std::max(scale, std::fabs(tg));
            err = std::max(err, std::fabs(tg - r.gradient(n, i)));
          }
        EXPECT_GT(scale, 1e-2);
        EXPECT_LE(err / scale, 1e-4) << "variant " << int(v) << " norm " << int(nm) << " seed "
                                     << seed << " max abs err " << err;
      }
#else
  GTEST_SKIP() << "LibTorch not found at configure time";
#endif
}
