// CPU backend of batched kinematics: Highway vectors of doubles, one configuration per lane,
// over the lane-generic kernels (kernels/kinematics_lanes.inc). IK keeps a block of lanes busy:
// a lane whose attempt ends (converged or out of iterations) takes the target's next seed or the
// next target, so no lane idles while work remains. oneTBB spreads blocks of targets over threads.

#include <limits>

#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/kinematics_cpu.cpp"
// foreach_target.h must come first, then highway.h, then the -inl headers.
// clang-format off
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
#include <hwy/contrib/math/math-inl.h>
// clang-format on

#include "kernels/kinematics.hpp"

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

using kernels::ChainParams;
using kernels::IkStepParams;
using kernels::kMaxChainDof;

// Lane traits over a full vector of doubles.
struct VecLanes {
  using D = hn::ScalableTag<double>;
  using V = hn::Vec<D>;
  using M = hn::Mask<D>;
  static HWY_INLINE V set(double x) { return hn::Set(D(), x); }
  static HWY_INLINE V load(const double* p) { return hn::LoadU(D(), p); }
  static HWY_INLINE void store(V v, double* p) { hn::StoreU(v, D(), p); }
  static HWY_INLINE V sqrt(V x) { return hn::Sqrt(x); }
  static HWY_INLINE V abs(V x) { return hn::Abs(x); }
  static HWY_INLINE V floor(V x) { return hn::Floor(x); }
  static HWY_INLINE V min(V a, V b) { return hn::Min(a, b); }
  static HWY_INLINE V max(V a, V b) { return hn::Max(a, b); }
  static HWY_INLINE V atan(V x) { return hn::Atan(D(), x); }
  static HWY_INLINE void sincos(V x, V* s, V* c) {
    // Highway's range reduction converts x / pi to an integer: NaN, infinite or huge lanes would
    // make that conversion undefined (UBSan finds it on the emulated target) or saturate it.
    // Lanes beyond 1e6 rad up to 1e15 (joints with "no limit" limits of 1e10, as some URDFs
    // write, seed there) are first reduced by whole turns, x - 2 pi round(x / 2 pi), in double:
    // within |x| 1e-16 of the exact reduction, which at 1e15 is 0.1 rad, about what one ulp of
    // such a joint value already is. Lanes beyond 1e15 rad, NaN and infinite ones are evaluated
    // at 0 and come out NaN.
    const V ax = hn::Abs(x);
    const M finite = hn::Le(ax, hn::Set(D(), 1e15));  // (false for NaN)
    const M big = hn::And(finite, hn::Gt(ax, hn::Set(D(), 1e6)));
    const V two_pi = hn::Set(D(), 6.283185307179586),
            inv_two_pi = hn::Set(D(), 1.0 / 6.283185307179586);
    const V turns = hn::Round(hn::Mul(hn::IfThenElseZero(big, x), inv_two_pi));
    const V xr = hn::IfThenElse(big, hn::NegMulAdd(turns, two_pi, x), x);
    const V xs = hn::IfThenElseZero(finite, xr);
    const V nan = hn::Set(D(), std::numeric_limits<double>::quiet_NaN());
    *s = hn::IfThenElse(finite, hn::Sin(D(), xs), nan);
    *c = hn::IfThenElse(finite, hn::Cos(D(), xs), nan);
  }
  static HWY_INLINE M lt(V a, V b) { return hn::Lt(a, b); }
  static HWY_INLINE M le(V a, V b) { return hn::Le(a, b); }
  static HWY_INLINE M land(M a, M b) { return hn::And(a, b); }
  static HWY_INLINE M lor(M a, M b) { return hn::Or(a, b); }
  static HWY_INLINE V select(M m, V a, V b) { return hn::IfThenElse(m, a, b); }
};

// The shared lane-generic math, compiled for this target (see the .inc file's header). Calls
// are qualified: ADL would also find the pilekit::kernels instantiation of the same templates.
#include "kernels/kinematics_lanes.inc"

std::size_t Lanes() { return hn::Lanes(hn::ScalableTag<double>()); }

// FK of configurations [0, n) (n a multiple of Lanes()).
void FkBlock(const ChainParams& c, std::int64_t n, const double* q, std::int64_t qs, double* pos,
             std::int64_t ps, double* rot, std::int64_t rs, double* jac, std::int64_t js) {
  const std::int64_t N = static_cast<std::int64_t>(Lanes());
  for (std::int64_t i = 0; i + N <= n; i += N)
    HWY_NAMESPACE::fk_lanes<VecLanes>(c, q + i, qs, pos + i, ps, rot + i, rs,
                                      jac ? jac + i : nullptr, js);
}

// One IK iteration over `n` lanes (a multiple of Lanes()) stored with row stride `stride`.
void IkStepBlock(const ChainParams& c, const IkStepParams& o, const double* target, double* q,
                 double* prev_off, double* err, const double* may_update, std::int64_t n,
                 std::int64_t stride) {
  const std::int64_t N = static_cast<std::int64_t>(Lanes());
  for (std::int64_t i = 0; i + N <= n; i += N)
    HWY_NAMESPACE::ik_step_lanes<VecLanes>(c, o, target + i, q + i, prev_off + i, err + i,
                                           may_update + i, stride);
}

}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
#include <algorithm>
#include <limits>
#include <vector>

#include "backends/cpu/kinematics_cpu.hpp"
#include "backends/cpu/parallel_for.hpp"

namespace pilekit {
namespace cpu {

HWY_EXPORT(Lanes);
HWY_EXPORT(FkBlock);
HWY_EXPORT(IkStepBlock);

void forward_kinematics(const kernels::ChainParams& c, std::int64_t B, const double* q,
                        std::int64_t qs, double* pos, std::int64_t ps, double* rot, std::int64_t rs,
                        double* jac, std::int64_t js) {
  const std::int64_t N = static_cast<std::int64_t>(HWY_DYNAMIC_DISPATCH(Lanes)());
  const std::int64_t full = B / N * N;
  constexpr std::int64_t kGrain = 256;
  parallel_chunks(
      full / N,
      std::max(1, static_cast<int>(std::min<std::int64_t>(thread_count(), full / kGrain + 1))),
      [&](int, std::int64_t b, std::int64_t e) {
        const std::int64_t i0 = b * N, n = (e - b) * N;
        HWY_DYNAMIC_DISPATCH(FkBlock)
        (c, n, q + i0, qs, pos + i0, ps, rot + i0, rs, jac ? jac + i0 : nullptr, js);
      });
  // The tail (B % N configurations) runs as one vector too, padded with copies of its last
  // configuration: the vector sine and cosine (Highway's) differ from libm's in the last bits,
  // so a scalar tail made a configuration's result depend on its place in the batch (found by
  // a review).
  const std::int64_t t = B - full;
  if (t == 0) return;
  const int dof = c.dof;
  // Scratch on the stack for up to 16 lanes (AVX-512 has 8 doubles): no allocation per call
  // for small batches; wider targets take the heap.
  constexpr std::int64_t kStackLanes = 16;
  constexpr std::size_t kStack = (kernels::kMaxChainDof + 3 + 9 + 6 * kernels::kMaxChainDof) *
                                 static_cast<std::size_t>(kStackLanes);
  alignas(64) double stack[kStack];
  std::vector<double> heap;
  const std::size_t need = static_cast<std::size_t>(dof + 3 + 9 + 6 * dof) * N;
  double* tq = stack;
  if (N > kStackLanes || need > kStack) {
    heap.resize(need);
    tq = heap.data();
  }
  double* tp = tq + static_cast<std::size_t>(dof) * N;
  double* tr = tp + 3 * N;
  double* tj = tr + 9 * N;
  for (int j = 0; j < dof; ++j)
    for (std::int64_t l = 0; l < N; ++l) tq[j * N + l] = q[j * qs + full + std::min(l, t - 1)];
  HWY_DYNAMIC_DISPATCH(FkBlock)(c, N, tq, N, tp, N, tr, N, jac ? tj : nullptr, N);
  for (std::int64_t l = 0; l < t; ++l) {
    for (int r = 0; r < 3; ++r) pos[r * ps + full + l] = tp[r * N + l];
    for (int k = 0; k < 9; ++k) rot[k * rs + full + l] = tr[k * N + l];
    if (jac)
      for (int r = 0; r < 6 * dof; ++r) jac[r * js + full + l] = tj[r * N + l];
  }
}

namespace {

// A block of lanes working through targets [t_begin, t_end).
class IkLaneBlock {
 public:
  IkLaneBlock(const kernels::IkProblem& p, const kernels::IkOutput& out, std::int64_t t_begin,
              std::int64_t t_end, int lanes, int vector_lanes)
      : p_(p),
        out_(out),
        next_(t_begin),
        end_(t_end),
        L_(lanes),
        n_(lanes),
        N_(vector_lanes),
        dof_(p.chain.dof) {
    q_.assign(static_cast<std::size_t>(dof_) * L_, 0.0);
    off_.assign(q_.size(), 0.0);
    tgt_.assign(12 * static_cast<std::size_t>(L_), 0.0);
    err_.assign(2 * static_cast<std::size_t>(L_), 0.0);
    upd_.assign(static_cast<std::size_t>(L_), 1.0);
    lane_t_.assign(L_, -1);
    lane_k_.assign(L_, 0);
    lane_it_.assign(L_, 0);
    for (int i = 0; i < L_; ++i) start_next_target(i);
  }

  void run() {
    while (active_ > 0) {
      for (int i = 0; i < n_; ++i) upd_[i] = lane_it_[i] < p_.max_iterations ? 1.0 : 0.0;
      HWY_DYNAMIC_DISPATCH(IkStepBlock)
      (p_.chain, p_.step, tgt_.data(), q_.data(), off_.data(), err_.data(), upd_.data(), n_, L_);
      for (int i = 0; i < n_; ++i)
        if (lane_t_[i] >= 0) after_step(i);
      // Out of new targets: pack the lanes still working into the first vectors, so the long
      // tail of hard targets does not drag idle lanes through every iteration.
      if (next_ >= end_ && active_ <= n_ - N_) compact();
    }
  }

 private:
  struct Best {
    bool success = false;
    double score = std::numeric_limits<double>::infinity();
    double perr = 0, rerr = 0;
    std::vector<double> q;
  };

  void compact() {
    int k = 0;
    for (int i = 0; i < n_; ++i) {
      if (lane_t_[i] < 0) continue;
      if (k != i) {
        for (int j = 0; j < dof_; ++j)
          q_[j * L_ + k] = q_[j * L_ + i], off_[j * L_ + k] = off_[j * L_ + i];
        for (int r = 0; r < 12; ++r) tgt_[r * L_ + k] = tgt_[r * L_ + i];
        lane_t_[k] = lane_t_[i], lane_k_[k] = lane_k_[i], lane_it_[k] = lane_it_[i];
        best_[k] = std::move(best_[i]);
        iters_[k] = iters_[i];
        lane_t_[i] = -1;
      }
      ++k;
    }
    n_ = (k + N_ - 1) / N_ * N_;
  }

  void start_next_target(int i) {
    if (next_ >= end_) {
      if (lane_t_[i] >= 0) --active_;
      lane_t_[i] = -1;
      return;
    }
    if (lane_t_[i] < 0) ++active_;
    const std::int64_t t = next_++;
    lane_t_[i] = t;
    lane_k_[i] = 0;
    for (int r = 0; r < 12; ++r) tgt_[r * L_ + i] = p_.targets[r * p_.T + t];
    best_[i] = Best();
    iters_[i] = 0;
    start_attempt(i);
  }

  void start_attempt(int i) {
    const std::int64_t t = lane_t_[i];
    for (int j = 0; j < dof_; ++j) {
      q_[j * L_ + i] = kernels::ik_seed_value(p_.seeding, p_.rng_seed, p_.given, p_.n_given, dof_,
                                              p_.chain, t, lane_k_[i], j);
      off_[j * L_ + i] = 0.0;
    }
    lane_it_[i] = 0;
  }

  void after_step(int i) {
    const double perr = err_[i], rerr = err_[L_ + i];
    const bool ok = perr < p_.step.position_tolerance && rerr < p_.step.rotation_tolerance;
    const bool out_of_iterations = lane_it_[i] >= p_.max_iterations;
    if (!ok && !out_of_iterations) {
      ++lane_it_[i];
      ++iters_[i];
      return;
    }
    // The attempt ends: q (not updated when ok) is the attempt's result.
    Best& b = best_[i];
    double score = kernels::ik_error_score(perr, rerr, p_.step);  // smallest (scaled) error kept
    if (ok) {
      if (p_.keep == 2) score = kernels::ik_reference_distance2(p_.chain, &q_[i], L_, p_.reference);
    }
    // The first attempt is always kept, so a result exists even if no error is finite.
    if (lane_k_[i] == 0 || (ok && !b.success) || (ok == b.success && score < b.score)) {
      b.success = ok;
      b.score = score;
      b.perr = perr;
      b.rerr = rerr;
      b.q.resize(dof_);
      for (int j = 0; j < dof_; ++j) b.q[j] = q_[j * L_ + i];
    }
    ++lane_k_[i];
    const bool more = lane_k_[i] < p_.max_seeds && !(ok && p_.keep == 0);
    if (more) {
      start_attempt(i);
      return;
    }
    const std::int64_t t = lane_t_[i];
    out_.success[t] = b.success;
    for (int j = 0; j < dof_; ++j) out_.q[t * dof_ + j] = b.q[j];
    out_.position_error[t] = b.perr;
    out_.rotation_error[t] = b.rerr;
    out_.iterations[t] = iters_[i];
    out_.seeds_tried[t] = lane_k_[i];
    start_next_target(i);
  }

  const kernels::IkProblem& p_;
  const kernels::IkOutput& out_;
  std::int64_t next_, end_;
  int L_, n_, N_, dof_;  // lane capacity (row stride), lanes stepped, vector width, joints
  int active_ = 0;
  std::vector<double> q_, off_, tgt_, err_, upd_;
  std::vector<std::int64_t> lane_t_;
  std::vector<int> lane_k_, lane_it_;
  std::vector<Best> best_ = std::vector<Best>(static_cast<std::size_t>(L_));
  std::vector<int> iters_ = std::vector<int>(static_cast<std::size_t>(L_), 0);
};

}  // namespace

void ik_solve(const kernels::IkProblem& p, const kernels::IkOutput& out) {
  const int N = static_cast<int>(HWY_DYNAMIC_DISPATCH(Lanes)());
  const int lanes = std::max(N, 64 / N * N);  // a block of 64 lanes (or one vector if wider)
  // One block per thread: refilling lanes keeps them busy, so finer tasks would only add tails.
  const std::int64_t tasks =
      std::max<std::int64_t>(1, std::min<std::int64_t>(thread_count(), p.T / lanes));
  parallel_chunks(p.T, static_cast<int>(tasks), [&](int, std::int64_t b, std::int64_t e) {
    IkLaneBlock block(p, out, b, e, lanes, N);
    block.run();
  });
}

}  // namespace cpu
}  // namespace pilekit
#endif  // HWY_ONCE
