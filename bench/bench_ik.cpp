// Inverse / forward kinematics benchmarks on the Franka Panda (flange, panda_link8). Names follow
// <Kernel>/<case>/<impl>, impl = pilekit_cpu | pilekit_cuda | kdl_lma | kdl_nr_jl | kdl, so
// bench/ratio_table.py can compute any ratio from --benchmark_format=json. Every case sets
// items_per_second = targets (or configurations) attempted per second, which makes ratios
// comparable although the KDL cases run on a prefix of the targets only.
// Not like for like, and stated with the figures: KDL runs on one thread (its solvers are serial)
// while pilekit_cpu uses every core (counter threads); and KDL's solvers keep their defaults
// (LMA: eps 1e-5, 500 iterations; NR_JL: eps 1e-6, 100 iterations), stricter than pilekit's
// default success test (1 mm / 1 degree, 50 iterations per seed) and so slower on seeds that
// fail. IK/panda_10k_targets_strict/pilekit_cpu (1e-5 m / 1e-5 rad) is the closer comparison.

#include <benchmark/benchmark.h>

#include <chrono>
#include <cstdio>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include "support/data.hpp"

#ifdef PILEKIT_HAVE_KDL
#include <kdl/chain.hpp>
#include <kdl/chainfksolverpos_recursive.hpp>
#include <kdl/chainiksolverpos_lma.hpp>
#include <kdl/chainiksolverpos_nr_jl.hpp>
#include <kdl/chainiksolvervel_pinv.hpp>
#include <kdl/chainjnttojacsolver.hpp>
#include <kdl/tree.hpp>
#include <kdl_parser/kdl_parser.hpp>
#endif

using namespace pilekit;

namespace {

// Scenario constants: do not change, or results stop being comparable with bench/RESULTS.md.
constexpr unsigned kTargetSeed = 7;       // std::mt19937 seed of the generating configurations
constexpr int kNumTargets = 10000;        // reachable targets: FK of uniform in-limit configs
constexpr int kNumTargetsCuda = 16384;    // the CUDA case (its first 10,000 are the same)
constexpr int kNumTargetsKdl = 500;       // the KDL cases run on the first 500 targets
constexpr double kPosTol = 1e-3;          // 1 mm
constexpr double kRotTol = M_PI / 180.0;  // 1 degree
constexpr int kFkBatch = 4096;            // configurations per FK call
constexpr unsigned kFkSeed = 11;          // configurations of the FK cases
constexpr unsigned kKdlRestartSeed = 1;   // random restarts of the KDL cases
// Panda flange (panda_link8), datasheet joint limits: KinematicChain::panda().

const KinematicChain& chain() {
  static const KinematicChain c = KinematicChain::panda();
  return c;
}

Eigen::MatrixXd random_configs(int n, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  const KinematicChain& c = chain();
  Eigen::MatrixXd q(c.dof(), n);
  for (int i = 0; i < n; ++i)
    for (int j = 0; j < c.dof(); ++j)
      q(j, i) = c.lower()[j] + u(rng) * (c.upper()[j] - c.lower()[j]);
  return q;
}

/// kNumTargetsCuda targets; the first kNumTargets are the CPU scenario.
const std::vector<Transform>& all_targets() {
  static const std::vector<Transform> t = [] {
    const Eigen::MatrixXd q = random_configs(kNumTargetsCuda, kTargetSeed);
    std::vector<Transform> v;
    for (int i = 0; i < q.cols(); ++i) v.push_back(chain().fk(q.col(i)));
    return v;
  }();
  return t;
}
std::vector<Transform> targets(int n) {
  return std::vector<Transform>(all_targets().begin(), all_targets().begin() + n);
}

double rotation_angle(const Eigen::Matrix3d& A, const Eigen::Matrix3d& B) {
  return Eigen::AngleAxisd(Eigen::Quaterniond(A.transpose() * B).normalized()).angle();
}

/// Independent success check: within the datasheet limits and fk(q) within the tolerances.
bool meets(const Eigen::VectorXd& q, const Transform& T, double pos_tol, double rot_tol) {
  const KinematicChain& c = chain();
  if (!q.allFinite()) return false;
  for (int j = 0; j < c.dof(); ++j)
    if (!(q[j] >= c.lower()[j] && q[j] <= c.upper()[j])) return false;
  const Transform F = c.fk(q);
  return (F.translation() - T.translation()).norm() <= pos_tol &&
         rotation_angle(F.linear(), T.linear()) <= rot_tol;
}

void set_target_counters(benchmark::State& st, std::int64_t n, std::int64_t solved) {
  st.SetItemsProcessed(st.iterations() * n);
  st.counters["targets_per_second"] = benchmark::Counter(
      static_cast<double>(solved) * st.iterations(), benchmark::Counter::kIsRate);
  st.counters["success_rate"] = static_cast<double>(solved) / n;
  st.counters["s_per_target"] =
      benchmark::Counter(static_cast<double>(n) * st.iterations(),
                         benchmark::Counter::kIsRate | benchmark::Counter::kInvert);
  st.counters["targets"] = static_cast<double>(n);
}

void BM_ik_pilekit(benchmark::State& st, IkOptions options, Device device, int n) {
  const std::vector<Transform> t = targets(n);
  const IkSolver solver(chain(), options, device);
  std::int64_t solved = 0, independent = 0;
  IkResult r;
  for (auto _ : st) {
    r = solver.solve(t);
    benchmark::DoNotOptimize(r.q.data());
  }
  solved = r.solved();
  for (int i = 0; i < n; ++i)
    independent += r.success[i] &&
                   meets(r.q.col(i), t[i], options.position_tolerance, options.rotation_tolerance);
  set_target_counters(st, n, solved);
  // Successes that fail the independent check (should be 0).
  st.counters["failed_check"] = static_cast<double>(solved - independent);
  st.counters["threads"] = device.is_cpu() ? cpu_thread_count() : 0;
}

#ifdef PILEKIT_HAVE_KDL
std::string urdf_path() { return testdata::data_dir() + "/panda/panda.urdf"; }
bool have_urdf() { return static_cast<bool>(std::ifstream(urdf_path())); }

KDL::Chain kdl_chain() {
  KDL::Tree tree;
  KDL::Chain c;
  if (!kdl_parser::treeFromFile(urdf_path(), tree) ||
      !tree.getChain("panda_link0", "panda_link8", c))
    throw std::runtime_error("kdl_parser: cannot build panda_link0 -> panda_link8 from " +
                             urdf_path());
  return c;
}
KDL::Frame to_kdl(const Transform& T) {
  KDL::Frame f;
  for (int r = 0; r < 3; ++r) {
    f.p(r) = T.translation()[r];
    for (int k = 0; k < 3; ++k) f.M(r, k) = T.linear()(r, k);
  }
  return f;
}

enum class KdlIk { kLma, kNrJl };

// Same seeds protocol as IkSeeding::kMidThenRandom: first the middle of the datasheet limits,
// then uniform random restarts, up to IkOptions::max_seeds; success only when the answer is
// within the datasheet limits and meets 1 mm / 1 degree (checked with KinematicChain::fk).
void BM_ik_kdl(benchmark::State& st, KdlIk which) {
  const KDL::Chain kc = kdl_chain();
  const KinematicChain& c = chain();
  const std::vector<Transform> t = targets(kNumTargetsKdl);
  std::vector<KDL::Frame> goals;
  for (const auto& T : t) goals.push_back(to_kdl(T));
  const int max_seeds = IkOptions{}.max_seeds;
  KDL::JntArray lo(7), hi(7);
  lo.data = c.lower();
  hi.data = c.upper();
  KDL::ChainIkSolverPos_LMA lma(kc);  // KDL defaults: eps 1e-5, 500 iterations
  KDL::ChainFkSolverPos_recursive fk(kc);
  KDL::ChainIkSolverVel_pinv vel(kc);
  KDL::ChainIkSolverPos_NR_JL nr_jl(kc, lo, hi, fk, vel);  // KDL defaults: 100 iterations, eps 1e-6
  KDL::ChainIkSolverPos& solver = which == KdlIk::kLma ? static_cast<KDL::ChainIkSolverPos&>(lma)
                                                       : static_cast<KDL::ChainIkSolverPos&>(nr_jl);
  std::int64_t solved = 0, seeds = 0;
  for (auto _ : st) {
    std::mt19937 rng(kKdlRestartSeed);
    std::uniform_real_distribution<double> u(0.0, 1.0);
    solved = 0;
    seeds = 0;
    KDL::JntArray seed(7), out(7);
    for (int i = 0; i < kNumTargetsKdl; ++i) {
      for (int s = 0; s < max_seeds; ++s) {
        if (s == 0)
          seed.data = c.mid_limits();
        else
          for (int j = 0; j < 7; ++j)
            seed(j) = c.lower()[j] + u(rng) * (c.upper()[j] - c.lower()[j]);
        ++seeds;
        solver.CartToJnt(seed, goals[i], out);
        if (meets(out.data, t[i], kPosTol, kRotTol)) {
          ++solved;
          break;
        }
      }
    }
  }
  set_target_counters(st, kNumTargetsKdl, solved);
  st.counters["seeds_per_target"] = static_cast<double>(seeds) / kNumTargetsKdl;
}

void BM_fk_kdl(benchmark::State& st) {
  const KDL::Chain kc = kdl_chain();
  KDL::ChainFkSolverPos_recursive fk(kc);
  KDL::ChainJntToJacSolver jac(kc);
  const Eigen::MatrixXd q = random_configs(kFkBatch, kFkSeed);
  std::vector<KDL::JntArray> qs(kFkBatch, KDL::JntArray(7));
  for (int i = 0; i < kFkBatch; ++i) qs[i].data = q.col(i);
  KDL::Frame f;
  KDL::Jacobian J(7);
  std::int64_t configs = 0;
  const auto t0 = std::chrono::steady_clock::now();
  for (auto _ : st) {
    for (int i = 0; i < kFkBatch; ++i) {
      fk.JntToCart(qs[i], f);
      jac.JntToJac(qs[i], J);
      benchmark::DoNotOptimize(f.p.data);
      benchmark::DoNotOptimize(J.data.data());
    }
    configs += kFkBatch;
  }
  const double ns =
      std::chrono::duration<double, std::nano>(std::chrono::steady_clock::now() - t0).count();
  st.SetItemsProcessed(configs);
  st.counters["ns_per_config"] = ns / static_cast<double>(configs);
}
#endif

void BM_fk_pilekit(benchmark::State& st) {
  const KinematicChain& c = chain();
  const int n = c.dof();
  const Eigen::MatrixXd qm = random_configs(kFkBatch, kFkSeed);
  std::vector<double> q(static_cast<std::size_t>(n) * kFkBatch), pos(3 * kFkBatch),
      rot(9 * kFkBatch), jac(static_cast<std::size_t>(6 * n) * kFkBatch);
  for (int j = 0; j < n; ++j)
    for (int b = 0; b < kFkBatch; ++b) q[j * kFkBatch + b] = qm(j, b);
  const auto qv = image_view<const double>(q.data(), n, kFkBatch);
  const auto pv = image_view(pos.data(), 3, kFkBatch), rv = image_view(rot.data(), 9, kFkBatch),
             jv = image_view(jac.data(), 6 * n, kFkBatch);
  std::int64_t configs = 0;
  const auto t0 = std::chrono::steady_clock::now();
  for (auto _ : st) {
    forward_kinematics(c, qv, pv, rv, jv);
    benchmark::DoNotOptimize(jac.data());
    configs += kFkBatch;
  }
  const double ns =
      std::chrono::duration<double, std::nano>(std::chrono::steady_clock::now() - t0).count();
  st.SetItemsProcessed(configs);
  st.counters["ns_per_config"] = ns / static_cast<double>(configs);
  st.counters["threads"] = cpu_thread_count();
}

const int kRegistered = [] {
  IkOptions defaults;
  benchmark::RegisterBenchmark("IK/panda_10k_targets/pilekit_cpu", BM_ik_pilekit, defaults,
                               Device::cpu(), kNumTargets)
      ->Unit(benchmark::kMillisecond)
      ->UseRealTime();
  benchmark::RegisterBenchmark("IK/panda_10k_targets_strict/pilekit_cpu", BM_ik_pilekit,
                               IkOptions::strict(), Device::cpu(), kNumTargets)
      ->Unit(benchmark::kMillisecond)
      ->UseRealTime();
  benchmark::RegisterBenchmark("FK/panda_jacobian_batch_4096/pilekit_cpu", BM_fk_pilekit)
      ->Unit(benchmark::kMicrosecond)
      ->UseRealTime();
#ifdef PILEKIT_HAVE_KDL
  if (have_urdf()) {
    // Each KDL iteration solves all 500 targets (seconds): one iteration is enough.
    benchmark::RegisterBenchmark("IK/panda_10k_targets/kdl_lma", BM_ik_kdl, KdlIk::kLma)
        ->Unit(benchmark::kMillisecond)
        ->Iterations(1);
    benchmark::RegisterBenchmark("IK/panda_10k_targets/kdl_nr_jl", BM_ik_kdl, KdlIk::kNrJl)
        ->Unit(benchmark::kMillisecond)
        ->Iterations(1);
    benchmark::RegisterBenchmark("FK/panda_jacobian_batch_4096/kdl", BM_fk_kdl)
        ->Unit(benchmark::kMicrosecond);
  } else {
    std::fprintf(stderr, "pilekit_bench: Panda URDF not found at %s, KDL IK/FK cases skipped\n",
                 urdf_path().c_str());
  }
#else
  std::fprintf(stderr,
               "pilekit_bench: Orocos KDL not found at configure time, KDL cases skipped\n");
#endif
  if (Device::cuda(0).is_available())
    benchmark::RegisterBenchmark("IK/panda_16k_targets/pilekit_cuda", BM_ik_pilekit, defaults,
                                 Device::cuda(0), kNumTargetsCuda)
        ->Unit(benchmark::kMillisecond)
        ->UseRealTime();
  return 0;
}();

}  // namespace
