// CUDA backend of batched kinematics: one thread per configuration (FK) or per target (IK),
// running the same lane-generic kernels as the CPU backend with one double per lane. An IK
// thread tries its target's seeds in order, exactly as a CPU lane does, so both backends pick
// the same attempt (up to rounding differences of sin/cos between the two math libraries).

#include <limits>
#include <vector>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/kinematics_cuda.hpp"
#include "backends/cuda/parallel_for.cuh"

namespace pilekit {
namespace cuda {

using kernels::ScalarLanes;

void forward_kinematics(int device, const kernels::ChainParams& c, std::int64_t B, const double* q,
                        std::int64_t qs, double* pos, std::int64_t ps, double* rot, std::int64_t rs,
                        double* jac, std::int64_t js) {
  DeviceGuard guard(device);
  parallel_for(B, [=] __device__(std::int64_t i) {
    kernels::fk_lanes<ScalarLanes>(c, q + i, qs, pos + i, ps, rot + i, rs, jac ? jac + i : nullptr,
                                   js);
  });
  sync_library_stream();
}

namespace {

template <typename T>
struct DeviceArray {
  explicit DeviceArray(std::size_t n) : n(n) { PK_CUDA_CHECK(cudaMalloc(&ptr, n * sizeof(T) + 1)); }
  ~DeviceArray() { release_status(cudaFree(ptr)); }
  DeviceArray(const DeviceArray&) = delete;
  DeviceArray& operator=(const DeviceArray&) = delete;
  void upload(const T* src) {
    PK_CUDA_CHECK(cudaMemcpy(ptr, src, n * sizeof(T), cudaMemcpyHostToDevice));
  }
  void download(T* dst) const {
    PK_CUDA_CHECK(cudaMemcpy(dst, ptr, n * sizeof(T), cudaMemcpyDeviceToHost));
  }
  T* ptr = nullptr;
  std::size_t n;
};

}  // namespace

void ik_solve(int device, const kernels::IkProblem& p, const kernels::IkOutput& out) {
  DeviceGuard guard(device);
  const std::int64_t T = p.T;
  const int dof = p.chain.dof;
  DeviceArray<double> targets(12 * T), q(static_cast<std::size_t>(dof) * T), perr(T), rerr(T);
  DeviceArray<std::uint8_t> success(T);
  DeviceArray<int> iters(T), seeds(T);
  DeviceArray<double> given(p.n_given > 0 ? static_cast<std::size_t>(dof) * p.n_given : 1);
  DeviceArray<double> reference(dof);
  targets.upload(p.targets);
  if (p.n_given > 0) given.upload(p.given);
  if (p.reference) reference.upload(p.reference);
  const kernels::ChainParams c = p.chain;
  const kernels::IkStepParams o = p.step;
  const int max_it = p.max_iterations, max_seeds = p.max_seeds, seeding = p.seeding, keep = p.keep,
            n_given = p.n_given;
  const std::uint64_t rng = p.rng_seed;
  const double* tg = targets.ptr;
  const double* gv = given.ptr;
  const double* ref = p.reference ? reference.ptr : nullptr;
  double* q_out = q.ptr;
  double* pe = perr.ptr;
  double* re = rerr.ptr;
  std::uint8_t* ok_out = success.ptr;
  int* it_out = iters.ptr;
  int* sd_out = seeds.ptr;
  parallel_for(T, [=] __device__(std::int64_t t) {
    double target[12], qv[kernels::kMaxChainDof], off[kernels::kMaxChainDof], err[2],
        best_q[kernels::kMaxChainDof];
    for (int r = 0; r < 12; ++r) target[r] = tg[r * T + t];
    bool best_ok = false;
    double best_score = 1e300, best_pe = 0, best_re = 0;
    int total_it = 0, k = 0;
    for (; k < max_seeds; ++k) {
      for (int j = 0; j < dof; ++j) {
        qv[j] = kernels::ik_seed_value(seeding, rng, gv, n_given, dof, c, t, k, j);
        off[j] = 0.0;
      }
      bool ok = false;
      for (int it = 0;; ++it) {
        const double may_update = it < max_it ? 1.0 : 0.0;
        kernels::ik_step_lanes<ScalarLanes>(c, o, target, qv, off, err, &may_update, 1);
        ok = err[0] < o.position_tolerance && err[1] < o.rotation_tolerance;
        if (ok || it >= max_it) break;
        ++total_it;
      }
      double score = kernels::ik_error_score(err[0], err[1], o);
      if (ok && keep == 2) score = kernels::ik_reference_distance2(c, qv, 1, ref);
      if (k == 0 || (ok && !best_ok) || (ok == best_ok && score < best_score)) {
        best_ok = ok, best_score = score, best_pe = err[0], best_re = err[1];
        for (int j = 0; j < dof; ++j) best_q[j] = qv[j];
      }
      if (ok && keep == 0) {
        ++k;
        break;
      }
    }
    ok_out[t] = best_ok;
    for (int j = 0; j < dof; ++j) q_out[t * dof + j] = best_q[j];
    pe[t] = best_pe;
    re[t] = best_re;
    it_out[t] = total_it;
    sd_out[t] = k;
  });
  sync_library_stream();
  success.download(out.success);
  q.download(out.q);
  perr.download(out.position_error);
  rerr.download(out.rotation_error);
  iters.download(out.iterations);
  seeds.download(out.seeds_tried);
}

}  // namespace cuda
}  // namespace pilekit
