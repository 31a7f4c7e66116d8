// Collision loss (MoreFusion ICC) benchmarks. Names <Kernel>/<case>/<impl>, impl = pilekit_cpu |
// pilekit_cuda (registered only when a CUDA device is available, as in the other benchmarks) |
// torch (the same loss in LibTorch autograd, tests/peers/collision_loss_torch.hpp, float32, CPU,
// same inputs, same process).
//   CollisionLoss/10obj_2000pts_32/...   one forward + backward (loss and all pose gradients)
//   RefinePoses/10obj_2000pts_32_30it/... 30 Adam iterations (early stop off), i.e. 30 forward +
//                                         backward passes plus the final loss
//   CollisionLoss/10obj_2000pts_32/<impl>_prepared  the same through a CollisionProblem built once
//                                         (validation, packing, CUDA upload outside the loop; the
//                                         torch peer likewise builds its tensors once)
// pilekit_cpu timings include argument validation and packing of the scene on every call;
// pilekit_cuda timings also include the scene's upload (host inputs, once per call) and the
// results' download (each call returns only after them, so no extra device sync is needed).

#include <benchmark/benchmark.h>

#include <cstdio>

#include "pilekit/pose_refinement.hpp"
#include "reference/collision_loss_reference.hpp"

#ifdef PILEKIT_HAVE_TORCH
#include "peers/collision_loss_torch.hpp"
#endif

using namespace pilekit;

namespace {

// Scenario constants: do not change, or results stop being comparable with
// bench/RESULTS_collision_loss.md. 10 boxes (6 x 6 x 5 cm +- 1 cm) in a 5 x 2 row, 6 cm apart
// (neighbours interpenetrate), 2,000 points each, 32^3 grids centred on each object.
constexpr int kObjects = 10, kPoints = 2000, kGrid = 32;
constexpr unsigned kSeed = 42;

const reference::Scene& scene() {
  static const reference::Scene s = reference::random_scene(kObjects, kPoints, kGrid, kSeed);
  return s;
}

void counters(benchmark::State& st) {
  st.counters["threads"] = cpu_thread_count();
  st.counters["points"] = kObjects * kPoints;
}

void BM_loss_pilekit(benchmark::State& st, Device device) {
  const auto objects = scene().objects();
  const auto grids = scene().fused();
  if (device.is_cuda()) collision_loss(objects, grids, {}, device);  // warm-up: CUDA context
  for (auto _ : st) {
    CollisionLossResult r = collision_loss(objects, grids, {}, device);
    benchmark::DoNotOptimize(r.loss);
  }
  counters(st);
}

void BM_loss_pilekit_prepared(benchmark::State& st, Device device) {
  const CollisionProblem problem(scene().objects(), scene().fused(), {}, device);
  const Eigen::MatrixXd poses = problem.initial_poses();
  problem.evaluate(poses);  // warm-up (scratch, CUDA context)
  for (auto _ : st) {
    CollisionLossResult r = problem.evaluate(poses);
    benchmark::DoNotOptimize(r.loss);
  }
  counters(st);
}

void BM_refine_pilekit(benchmark::State& st, Device device) {
  const auto objects = scene().objects();
  const auto grids = scene().fused();
  RefineOptions o;
  o.early_stop_patience = 0;
  double first = 0, last = 0;
  if (device.is_cuda()) collision_loss(objects, grids, {}, device);  // warm-up: CUDA context
  for (auto _ : st) {
    RefineResult r = refine_poses(objects, grids, o, device);
    first = r.loss_history.front();
    last = r.loss_history.back();
    benchmark::DoNotOptimize(r.translations.data());
  }
  counters(st);
  st.counters["loss_before"] = first;
  st.counters["loss_after"] = last;
}

#ifdef PILEKIT_HAVE_TORCH
// LibTorch gets as many intra-op threads as pilekit's CPU backend has workers.
void same_threads_as_pilekit() { torch::set_num_threads(cpu_thread_count()); }

void BM_loss_torch(benchmark::State& st) {
  same_threads_as_pilekit();
  const torch_peer::TorchScene ts = torch_peer::make_torch_scene(scene(), {});
  const torch::Tensor init = torch_peer::poses_tensor(scene(), torch::kFloat32);
  for (auto _ : st) {
    torch::Tensor poses = init.clone().requires_grad_(true);
    torch::Tensor loss = torch_peer::collision_loss(ts, poses);
    loss.backward();
    benchmark::DoNotOptimize(poses.grad().data_ptr());
  }
  counters(st);
  st.counters["torch_threads"] = torch::get_num_threads();
}

void BM_refine_torch(benchmark::State& st) {
  same_threads_as_pilekit();
  const torch_peer::TorchScene ts = torch_peer::make_torch_scene(scene(), {});
  const torch::Tensor init = torch_peer::poses_tensor(scene(), torch::kFloat32);
  double first = 0, last = 0;
  for (auto _ : st) {
    // unit initial quaternions, as refine_poses normalises them (the scene's have norms 0.8-1.2)
    torch::Tensor q0 = init.slice(1, 0, 4);
    torch::Tensor q = (q0 / q0.norm(2, 1, true)).detach().clone().requires_grad_(true);
    torch::Tensor t = init.slice(1, 4, 7).clone().requires_grad_(true);
    std::vector<torch::optim::OptimizerParamGroup> groups;
    groups.emplace_back(std::vector<torch::Tensor>{q},
                        std::make_unique<torch::optim::AdamOptions>(0.01));
    groups.emplace_back(std::vector<torch::Tensor>{t},
                        std::make_unique<torch::optim::AdamOptions>(0.001));
    torch::optim::Adam adam(std::move(groups));
    for (int it = 0; it < 30; ++it) {
      adam.zero_grad();
      torch::Tensor loss = torch_peer::collision_loss(ts, torch::cat({q, t}, 1));
      if (it == 0) first = loss.item<double>();
      loss.backward();
      adam.step();
    }
    torch::NoGradGuard ng;
    last = torch_peer::collision_loss(ts, torch::cat({q, t}, 1)).item<double>();
  }
  counters(st);
  st.counters["loss_before"] = first;
  st.counters["loss_after"] = last;
  st.counters["torch_threads"] = torch::get_num_threads();
}
#endif

const int kRegistered = [] {
  benchmark::RegisterBenchmark("CollisionLoss/10obj_2000pts_32/pilekit_cpu", BM_loss_pilekit,
                               Device::cpu())
      ->Unit(benchmark::kMillisecond);
  benchmark::RegisterBenchmark("CollisionLoss/10obj_2000pts_32/pilekit_cpu_prepared",
                               BM_loss_pilekit_prepared, Device::cpu())
      ->Unit(benchmark::kMillisecond);
  benchmark::RegisterBenchmark("RefinePoses/10obj_2000pts_32_30it/pilekit_cpu", BM_refine_pilekit,
                               Device::cpu())
      ->Unit(benchmark::kMillisecond);
  if (Device::cuda(0).is_available()) {
    benchmark::RegisterBenchmark("CollisionLoss/10obj_2000pts_32/pilekit_cuda", BM_loss_pilekit,
                                 Device::cuda(0))
        ->Unit(benchmark::kMillisecond);
    benchmark::RegisterBenchmark("CollisionLoss/10obj_2000pts_32/pilekit_cuda_prepared",
                                 BM_loss_pilekit_prepared, Device::cuda(0))
        ->Unit(benchmark::kMillisecond);
    benchmark::RegisterBenchmark("RefinePoses/10obj_2000pts_32_30it/pilekit_cuda",
                                 BM_refine_pilekit, Device::cuda(0))
        ->Unit(benchmark::kMillisecond);
  } else {
    std::fprintf(stderr,
                 "pilekit_bench: no CUDA device, CollisionLoss/RefinePoses pilekit_cuda benchmarks "
                 "skipped\n");
  }
#ifdef PILEKIT_HAVE_TORCH
  benchmark::RegisterBenchmark("CollisionLoss/10obj_2000pts_32/torch", BM_loss_torch)
      ->Unit(benchmark::kMillisecond);
  benchmark::RegisterBenchmark("RefinePoses/10obj_2000pts_32_30it/torch", BM_refine_torch)
      ->Unit(benchmark::kMillisecond)
      ->Iterations(3);
#endif
  return 0;
}();

}  // namespace
