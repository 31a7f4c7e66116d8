// Network inference benchmarks (issue 6): SafePicking's Q-network over the code's 486 and the
// thesis' 729 actions, and ReorientBot's scorers over 40,960 / 1,310,720 pickable rows and 32,000
// reorientable rows. Names <Kernel>/<case>/<impl>, impl = pilekit_cpu | pilekit_cuda | torch |
// torch_naive (pilekit_cuda: registered only when a CUDA device is available, as in the other
// bench files; QNetwork::score returns host Q values, so each iteration includes the encoder on
// the host, the uploads, the kernel and the copy back):
//  - torch_naive: LibTorch runs the whole network per action (encoder included), batched over
//    the actions, as a straightforward port of the Python would;
//  - torch: LibTorch with the encoder run once per observation (the "25 ms" baseline);
//    for the scorers: encoder once, then the whole 91-wide MLP over the rows.
// Both sides hold the same weights (one safetensors file, loaded by each) and the same inputs;
// one observation / scene per iteration, including the encoder. items_per_second = actions or
// rows scored per second.

#include <benchmark/benchmark.h>

#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include "backends/cpu/bf16_cpu.hpp"
#include "backends/cpu/network_cpu.hpp"
#include "pilekit/pilekit.hpp"
#include "reference/network_reference.hpp"
#ifdef PILEKIT_HAVE_TORCH
#include "peers/torch_models.hpp"
#endif

using namespace pilekit;

namespace {

// Scenario constants: do not change, or results stop being comparable with bench/RESULTS.md.
constexpr unsigned kWeightSeed = 1;   // torch::manual_seed of the (PyTorch-default) weights
constexpr unsigned kInputSeed = 2;    // std::mt19937 seed of observations and candidates
constexpr int kObjects = 8;           // objects in the SafePicking observation (the maximum)
constexpr int kGrasps = 32;           // target grasps per pickable decision
constexpr int kPosesSmall = 1280;     // 1280 x 32 = 40,960 rows
constexpr int kPosesFull = 40960;     // 40,960 x 32 = 1,310,720 rows
constexpr int kReorientPoses = 1000;  // 1000 x 32 = 32,000 reorientable rows

struct Inputs {
  QObservation ob;
  std::vector<float> hm1, grasps, poses;
  ScorerObject obj{std::vector<float>(14, 0.0f)};
};

const Inputs& inputs() {
  static const Inputs in = [] {
    Inputs r;
    std::mt19937 rng(kInputSeed);
    std::uniform_real_distribution<float> u(0.0f, 0.3f), p(-0.3f, 0.3f);
    r.ob.heightmap.resize(2 * 128 * 128);
    for (int i = 0; i < 128 * 128; ++i) {
      r.ob.heightmap[i] = u(rng);
      r.ob.heightmap[128 * 128 + i] = (rng() % 5 == 0) ? 1.0f : 0.0f;
    }
    for (int i = 0; i < kObjects; ++i)
      for (int k = 0; k < 50; ++k)
        r.ob.objects.push_back(k < 7 ? (k == i % 7 ? 1.0f : 0.0f) : p(rng));
    r.hm1.resize(128 * 128);
    for (float& v : r.hm1) v = u(rng);
    r.grasps.resize(kGrasps * 6);
    for (float& v : r.grasps) v = p(rng);
    r.poses.resize(static_cast<std::size_t>(kPosesFull) * 7);
    for (float& v : r.poses) v = p(rng);
    r.obj.values[3] = 1.0f;
    for (int k = 7; k < 14; ++k) r.obj.values[k] = p(rng);
    return r;
  }();
  return in;
}

std::string weights_dir() { return "/tmp"; }

#ifdef PILEKIT_HAVE_TORCH
namespace tp = torchpeer;
// One module + file per model, created once; pilekit loads the same file.
tp::QNet& torch_qnet() {
  static tp::QNet net = [] {
    torch::manual_seed(kWeightSeed);
    tp::QNet n(QNetworkVariant::kFusion);
    n->eval();
    const std::string path = weights_dir() + "/pilekit_bench_qnet.safetensors";
    write_safetensors(path, tp::export_params(*n));
    tp::load_file(*n, path);
    return n;
  }();
  return net;
}
tp::Scorer& torch_scorer(bool pickable) {
  static tp::Scorer s[2] = {nullptr, nullptr};
  tp::Scorer& r = s[pickable ? 1 : 0];
  if (!r) {
    torch::manual_seed(kWeightSeed);
    r = tp::Scorer(pickable);
    r->eval();
    const std::string path = weights_dir() + (pickable ? "/pilekit_bench_pickable.safetensors"
                                                       : "/pilekit_bench_reorientable.safetensors");
    write_safetensors(path, tp::export_params(*r));
    tp::load_file(*r, path);
  }
  return r;
}
torch::Tensor as_torch(const std::vector<float>& v, std::vector<int64_t> shape) {
  return torch::from_blob(const_cast<float*>(v.data()), shape, torch::kFloat);
}
#endif

// pilekit models: from the same files when LibTorch is there, else from pilekit's own random
// state_dicts (tests/reference), so the pilekit cases run in every build.
const QNetwork& pk_qnet() {
#ifdef PILEKIT_HAVE_TORCH
  torch_qnet();
  static const QNetwork n =
      QNetwork::from_safetensors(weights_dir() + "/pilekit_bench_qnet.safetensors");
#else
  static const QNetwork n(reference::random_qnetwork(QNetworkVariant::kFusion, kWeightSeed));
#endif
  return n;
}

const ReorientScorer& pk_scorer(bool pickable) {
#ifdef PILEKIT_HAVE_TORCH
  torch_scorer(true);
  torch_scorer(false);
  static const ReorientScorer p = ReorientScorer::from_safetensors(
      weights_dir() + "/pilekit_bench_pickable.safetensors", ReorientScorer::Kind::kPickable);
  static const ReorientScorer r =
      ReorientScorer::from_safetensors(weights_dir() + "/pilekit_bench_reorientable.safetensors",
                                       ReorientScorer::Kind::kReorientable);
#else
  static const ReorientScorer p(reference::random_scorer(true, kWeightSeed),
                                ReorientScorer::Kind::kPickable);
  static const ReorientScorer r(reference::random_scorer(false, kWeightSeed),
                                ReorientScorer::Kind::kReorientable);
#endif
  return pickable ? p : r;
}

ActionSet actions(int A) { return A == 486 ? ActionSet::code486() : ActionSet::thesis729(); }

// blas = true: the same pilekit code with its dense products on OpenBLAS instead of pilekit's
// Highway GEMM (the comparison behind third_party_notes/openblas.md).
void BM_FusionNet_pilekit(benchmark::State& st, int A, bool blas = false,
                          Precision precision = Precision::kFP32) {
  const QNetwork& net = pk_qnet();
  cpu::set_gemm_backend(blas ? cpu::GemmBackend::kBlas : cpu::GemmBackend::kHighway);
  const ActionSet a = actions(A);
  QNetworkOptions options;
  options.precision = precision;
  if (precision == Precision::kBF16) st.SetLabel(cpu::bf16_isa_name(cpu::bf16_isa()));
  for (auto _ : st) benchmark::DoNotOptimize(net.score(inputs().ob, a, options));
  cpu::set_gemm_backend(cpu::GemmBackend::kHighway);
  st.SetItemsProcessed(st.iterations() * A);
}

// The same observation and weights with the per-action work on GPU 0.
void BM_FusionNet_cuda(benchmark::State& st, int A) {
  const QNetwork& net = pk_qnet();
  const ActionSet a = actions(A);
  const Device gpu = Device::cuda(0);
  for (auto _ : st)
    benchmark::DoNotOptimize(net.score(inputs().ob, a, QNetworkOptions{}, gpu));  // synchronous
  st.SetItemsProcessed(st.iterations() * A);
}

const int kCudaRegistered = [] {
  if (!Device::cuda(0).is_available()) {
    std::fprintf(stderr,
                 "pilekit_bench: no CUDA device, FusionNet pilekit_cuda benchmarks skipped\n");
    return 0;
  }
  for (int A : {486, 729})
    benchmark::RegisterBenchmark(("FusionNet/" + std::to_string(A) + "/pilekit_cuda").c_str(),
                                 BM_FusionNet_cuda, A)
        ->Unit(benchmark::kMillisecond)
        ->UseRealTime();
  return 0;
}();

#ifdef PILEKIT_HAVE_TORCH
void BM_FusionNet_torch(benchmark::State& st, int A, bool naive) {
  tp::QNet& net = torch_qnet();
  const ActionSet a = actions(A);
  torch::NoGradGuard ng;
  const auto hm = as_torch(inputs().ob.heightmap, {1, 2, 128, 128});
  const auto objs = as_torch(inputs().ob.objects, {kObjects, 50});
  const auto acts = as_torch(a.values, {A, 6});
  for (auto _ : st) benchmark::DoNotOptimize(net->forward(hm, objs, acts, !naive));
  st.SetItemsProcessed(st.iterations() * A);
}
#endif

void BM_Scorer_pilekit(benchmark::State& st, bool pickable, int poses, bool blas = false,
                       Precision precision = Precision::kFP32) {
  const ReorientScorer& s = pk_scorer(pickable);
  cpu::set_gemm_backend(blas ? cpu::GemmBackend::kBlas : cpu::GemmBackend::kHighway);
  const std::vector<float> p(inputs().poses.begin(), inputs().poses.begin() + 7 * poses);
  ScorerOptions options;
  options.precision = precision;
  if (precision == Precision::kBF16) st.SetLabel(cpu::bf16_isa_name(cpu::bf16_isa()));
  for (auto _ : st)
    benchmark::DoNotOptimize(s.score(inputs().hm1, inputs().obj, inputs().grasps, p, options));
  cpu::set_gemm_backend(cpu::GemmBackend::kHighway);
  st.SetItemsProcessed(st.iterations() * poses * kGrasps);
}

#ifdef PILEKIT_HAVE_TORCH
void BM_Scorer_torch(benchmark::State& st, bool pickable, int poses) {
  tp::Scorer& s = torch_scorer(pickable);
  torch::NoGradGuard ng;
  const auto hm = as_torch(inputs().hm1, {1, 1, 128, 128});
  const auto obj = as_torch(inputs().obj.values, {14});
  const auto g = as_torch(inputs().grasps, {kGrasps, 6});
  const auto p = as_torch(inputs().poses, {kPosesFull, 7}).slice(0, 0, poses);
  for (auto _ : st) benchmark::DoNotOptimize(s->forward(hm, obj, g, p));
  st.SetItemsProcessed(st.iterations() * poses * kGrasps);
}
#endif

}  // namespace

BENCHMARK_CAPTURE(BM_FusionNet_pilekit, 486, 486)
    ->Name("FusionNet/486/pilekit_cpu")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_FusionNet_pilekit, 729, 729)
    ->Name("FusionNet/729/pilekit_cpu")
    ->Unit(benchmark::kMillisecond);
// The opt-in BF16 transformer products (QNetworkOptions::precision = kBF16), same inputs.
BENCHMARK_CAPTURE(BM_FusionNet_pilekit, 486h, 486, false, Precision::kBF16)
    ->Name("FusionNet/486/pilekit_cpu/bf16")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_FusionNet_pilekit, 729h, 729, false, Precision::kBF16)
    ->Name("FusionNet/729/pilekit_cpu/bf16")
    ->Unit(benchmark::kMillisecond);
#ifdef PILEKIT_HAVE_TORCH
BENCHMARK_CAPTURE(BM_FusionNet_torch, 486, 486, false)
    ->Name("FusionNet/486/torch")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_FusionNet_torch, 729, 729, false)
    ->Name("FusionNet/729/torch")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_FusionNet_torch, 486n, 486, true)
    ->Name("FusionNet/486/torch_naive")
    ->Unit(benchmark::kMillisecond)
    ->Iterations(2);
BENCHMARK_CAPTURE(BM_FusionNet_torch, 729n, 729, true)
    ->Name("FusionNet/729/torch_naive")
    ->Unit(benchmark::kMillisecond)
    ->Iterations(2);
#endif
BENCHMARK_CAPTURE(BM_Scorer_pilekit, p40960, true, kPosesSmall)
    ->Name("PickableScorer/40960/pilekit_cpu")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_Scorer_pilekit, p1310720, true, kPosesFull)
    ->Name("PickableScorer/1310720/pilekit_cpu")
    ->Unit(benchmark::kMillisecond)
    ->Iterations(3);
BENCHMARK_CAPTURE(BM_Scorer_pilekit, r32000, false, kReorientPoses)
    ->Name("ReorientableScorer/32000/pilekit_cpu")
    ->Unit(benchmark::kMillisecond);
// The opt-in BF16 row MLP (Precision::kBF16; label = AMX, AVX512_BF16 or emulated), same inputs.
BENCHMARK_CAPTURE(BM_Scorer_pilekit, p40960h, true, kPosesSmall, false, Precision::kBF16)
    ->Name("PickableScorer/40960/pilekit_cpu/bf16")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_Scorer_pilekit, p1310720h, true, kPosesFull, false, Precision::kBF16)
    ->Name("PickableScorer/1310720/pilekit_cpu/bf16")
    ->Unit(benchmark::kMillisecond)
    ->Iterations(5);
BENCHMARK_CAPTURE(BM_Scorer_pilekit, r32000h, false, kReorientPoses, false, Precision::kBF16)
    ->Name("ReorientableScorer/32000/pilekit_cpu/bf16")
    ->Unit(benchmark::kMillisecond);
#ifdef PILEKIT_HAVE_TORCH
BENCHMARK_CAPTURE(BM_Scorer_torch, p40960, true, kPosesSmall)
    ->Name("PickableScorer/40960/torch")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_Scorer_torch, p1310720, true, kPosesFull)
    ->Name("PickableScorer/1310720/torch")
    ->Unit(benchmark::kMillisecond)
    ->Iterations(1);
BENCHMARK_CAPTURE(BM_Scorer_torch, r32000, false, kReorientPoses)
    ->Name("ReorientableScorer/32000/torch")
    ->Unit(benchmark::kMillisecond);
#endif
// Last: OpenBLAS keeps its pthread pool spinning after a call, which slows whatever runs next
// (LibTorch shares that OpenBLAS), so these comparison cases run after all the others.
BENCHMARK_CAPTURE(BM_FusionNet_pilekit, 486b, 486, true)
    ->Name("FusionNet/486/pilekit_cpu_openblas")
    ->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_Scorer_pilekit, p40960b, true, kPosesSmall, true)
    ->Name("PickableScorer/40960/pilekit_cpu_openblas")
    ->Unit(benchmark::kMillisecond);
