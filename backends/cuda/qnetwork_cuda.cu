// CUDA backend of the Q-network's per-action work (see qnetwork_cuda.hpp). One warp per action,
// lanes = the 32 model features; a warp's n <= 8 tokens, their q|k|v projections and the
// attention / feed-forward activations live in the warp's own shared memory, so the only
// synchronisation is __syncwarp between phases. Weights are packed transposed (W^T, k-major)
// in global memory, so that at every step the 32 lanes of a warp read 32 consecutive floats.
// Per-element math is kernels/network.hpp's (dot, dot_column, relu, attention_row,
// layer_norm_row), the same functions the CPU backend and its tests use.

#include <algorithm>
#include <cstdint>
#include <string>
#include <vector>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/qnetwork_cuda.hpp"
#include "kernels/network.hpp"

namespace pilekit {
namespace cuda {
namespace {

constexpr int kE = 32, kHeads = 4, kHeadDim = kE / kHeads, kF = 64, kLayers = 4;
constexpr int kMaxTokens = 8;
constexpr int kWarpsPerBlock = 4;  // 4 x 6 KB of shared memory per block
constexpr std::int64_t kChunkActions = std::int64_t{1} << 20;  // 24 MB of actions, 8 MB of Q
constexpr int kMaxBlocks = 1 << 14;                            // grid-stride beyond that

// Offsets (floats) of one layer's packed weights.
constexpr int kInT = 0;                   // 32 x 96: in_t[k * 96 + j] = in_proj_w[j][k]
constexpr int kInB = kInT + kE * 3 * kE;  // 96
constexpr int kOutT = kInB + 3 * kE;      // 32 x 32
constexpr int kOutB = kOutT + kE * kE;    // 32
constexpr int kL1T = kOutB + kE;          // 32 x 64
constexpr int kL1B = kL1T + kE * kF;      // 64
constexpr int kL2T = kL1B + kF;           // 64 x 32
constexpr int kL2B = kL2T + kF * kE;      // 32
constexpr int kN1G = kL2B + kE;           // 32 each
constexpr int kN1B = kN1G + kE;
constexpr int kN2G = kN1B + kE;
constexpr int kN2B = kN2G + kE;
constexpr int kLayerFloats = kN2B + kE;
// Offsets of the per-network weights, after the layers.
constexpr int kActW = kLayers * kLayerFloats;       // 32 x 6, PyTorch layout (row per lane)
constexpr int kFuseT = kActW + kE * 6;              // 32 x 32 transposed (zeros without fuse)
constexpr int kFuseTerm = kFuseT + kE * kE;         // 32
constexpr int kTokenTerms = kFuseTerm + kE;         // 8 x 32 (n rows used)
constexpr int kQW = kTokenTerms + kMaxTokens * kE;  // 2 x 32, PyTorch layout
constexpr int kQB = kQW + 2 * kE;                   // 2
constexpr int kPackedFloats = kQB + 2;

struct LayerEps {
  float v[kLayers];
};

// Writes W (rows x cols, row-major) transposed into dst (cols x rows).
void pack_transposed(const float* W, int rows, int cols, float* dst) {
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c) dst[c * rows + r] = W[r * cols + c];
}

std::vector<float> pack(const QNetCudaArgs& a) {
  std::vector<float> p(kPackedFloats, 0.0f);
  for (int l = 0; l < kLayers; ++l) {
    const QNetLayerHost& w = a.layers[l];
    float* d = p.data() + l * kLayerFloats;
    pack_transposed(w.in_proj_w, 3 * kE, kE, d + kInT);
    std::copy(w.in_proj_b, w.in_proj_b + 3 * kE, d + kInB);
    pack_transposed(w.out_proj_w, kE, kE, d + kOutT);
    std::copy(w.out_proj_b, w.out_proj_b + kE, d + kOutB);
    pack_transposed(w.linear1_w, kF, kE, d + kL1T);
    std::copy(w.linear1_b, w.linear1_b + kF, d + kL1B);
    pack_transposed(w.linear2_w, kE, kF, d + kL2T);
    std::copy(w.linear2_b, w.linear2_b + kE, d + kL2B);
    std::copy(w.norm1_g, w.norm1_g + kE, d + kN1G);
    std::copy(w.norm1_b, w.norm1_b + kE, d + kN1B);
    std::copy(w.norm2_g, w.norm2_g + kE, d + kN2G);
    std::copy(w.norm2_b, w.norm2_b + kE, d + kN2B);
  }
  std::copy(a.act_w, a.act_w + kE * 6, p.data() + kActW);
  if (a.fuse) {
    pack_transposed(a.fuse_w, kE, kE, p.data() + kFuseT);
    std::copy(a.fuse_term, a.fuse_term + kE, p.data() + kFuseTerm);
  }
  std::copy(a.token_terms, a.token_terms + a.n * kE, p.data() + kTokenTerms);
  std::copy(a.q_w, a.q_w + 2 * kE, p.data() + kQW);
  std::copy(a.q_b, a.q_b + 2, p.data() + kQB);
  return p;
}

// ---- the per-action computation, as phases of lane-parallel work. Between two phases every
// lane must see the others' writes (__syncwarp on the device); within a phase a lane writes only
// what no other lane reads or writes in that phase. `Exec` runs one phase: on the device for
// the calling lane then __syncwarp, in the host emulation for all 32 lanes in turn.

// Shared scratch of one warp (one action at a time).
struct WarpScratch {
  float* x;    // kMaxTokens x 32: the tokens (residual stream)
  float* qkv;  // kMaxTokens x 96
  float* h;    // kMaxTokens x 64: token activations, attention output, hidden layer, the mean
};

// One post-norm encoder layer over the n tokens in s.x, in place.
template <class Exec>
PK_HD void encoder_layer(const Exec& exec, const float* __restrict__ w, float eps, int n,
                         const WarpScratch& s) {
  float* x = s.x;
  float* qkv = s.qkv;
  float* h = s.h;
  // q | k | v = x in_proj^T + b: lane computes features lane, lane + 32, lane + 64.
  exec([&](int lane) {
    for (int i = 0; i < n; ++i)
      for (int r = 0; r < 3; ++r) {
        const int j = r * kE + lane;
        qkv[i * 3 * kE + j] =
            w[kInB + j] + kernels::dot_column(x + i * kE, w + kInT, kE, 3 * kE, j);
      }
  });
  // Attention: lane = (token, head), n * 4 <= 32 of them; output into h (n x 32).
  exec([&](int lane) {
    if (lane < n * kHeads) {
      const int i = lane / kHeads, hd = lane % kHeads;
      const float scale = 1.0f / sqrtf(static_cast<float>(kHeadDim));
      kernels::attention_row(qkv + i * 3 * kE + hd * kHeadDim, qkv + kE + hd * kHeadDim,
                             qkv + 2 * kE + hd * kHeadDim, 3 * kE, kHeadDim, n, nullptr, scale,
                             h + i * kE + hd * kHeadDim);
    }
  });
  // x += out_proj(att); lane owns feature `lane` of every token.
  exec([&](int lane) {
    for (int i = 0; i < n; ++i)
      x[i * kE + lane] +=
          w[kOutB + lane] + kernels::dot_column(h + i * kE, w + kOutT, kE, kE, lane);
  });
  exec([&](int lane) {
    if (lane < n) kernels::layer_norm_row(x + lane * kE, kE, w + kN1G, w + kN1B, eps);
  });
  // h = relu(linear1(x)): features lane and lane + 32 (h is n x 64 now).
  exec([&](int lane) {
    for (int i = 0; i < n; ++i)
      for (int r = 0; r < 2; ++r) {
        const int j = r * kE + lane;
        h[i * kF + j] =
            kernels::relu(w[kL1B + j] + kernels::dot_column(x + i * kE, w + kL1T, kE, kF, j));
      }
  });
  exec([&](int lane) {
    for (int i = 0; i < n; ++i)
      x[i * kE + lane] += w[kL2B + lane] + kernels::dot_column(h + i * kF, w + kL2T, kF, kE, lane);
  });
  exec([&](int lane) {
    if (lane < n) kernels::layer_norm_row(x + lane * kE, kE, w + kN2G, w + kN2B, eps);
  });
}

// Q values (2 floats into q) of one action (6 floats) from the packed weights w.
template <class Exec>
PK_HD void score_action(const Exec& exec, const float* __restrict__ w, int n, int fuse,
                        const LayerEps& eps, const float* __restrict__ action, float* q,
                        const WarpScratch& s) {
  float* x = s.x;
  float* h = s.h;
  // Tokens: relu(token term + action term), then (fuse) relu(fc_fuse) over [token, raw].
  exec([&](int lane) {
    const float act = kernels::dot(action, w + kActW + lane * 6, 6);
    float* tok = fuse ? h : x;
    for (int i = 0; i < n; ++i)
      tok[i * kE + lane] = kernels::relu(w[kTokenTerms + i * kE + lane] + act);
  });
  if (fuse)
    exec([&](int lane) {
      for (int i = 0; i < n; ++i)
        x[i * kE + lane] = kernels::relu(w[kFuseTerm + lane] +
                                         kernels::dot_column(h + i * kE, w + kFuseT, kE, kE, lane));
    });
  for (int l = 0; l < kLayers; ++l) encoder_layer(exec, w + l * kLayerFloats, eps.v[l], n, s);
  // Mean over the n present tokens into h[0..31], then fc_q by lanes 0 and 1.
  exec([&](int lane) {
    float m = 0.0f;
    for (int i = 0; i < n; ++i) m += x[i * kE + lane];
    h[lane] = m / static_cast<float>(n);
  });
  exec([&](int lane) {
    if (lane < 2) q[lane] = w[kQB + lane] + kernels::dot(w + kQW + lane * kE, h, kE);
  });  // the trailing sync: h is overwritten by the warp's next action
}

// Device: the calling lane does its part of the phase, then the warp synchronises (every lane
// of the warp reaches each __syncwarp: phases are called warp-uniformly). Both executors are
// declared __host__ __device__ so that the __host__ __device__ phase templates may call them;
// WarpExec runs only on the device, HostExec only on the host.
struct WarpExec {
  int lane;
  template <class F>
  PK_HD void operator()(const F& f) const {
    f(lane);
#ifdef __CUDA_ARCH__
    __syncwarp();
#endif
  }
};

// Host emulation: the whole phase, lane by lane.
struct HostExec {
  bool reverse;
  template <class F>
  PK_HD void operator()(const F& f) const {
    for (int k = 0; k < 32; ++k) f(reverse ? 31 - k : k);
  }
};

// Grid-stride over actions, one warp each (the loop condition is warp-uniform). q gets A x 2.
__global__ void __launch_bounds__(kWarpsPerBlock * 32)
    qnetwork_kernel(const float* __restrict__ w, int n, int fuse, LayerEps eps,
                    const float* __restrict__ actions, std::int64_t A, float* __restrict__ q) {
  __shared__ float s_x[kWarpsPerBlock][kMaxTokens * kE];
  __shared__ float s_qkv[kWarpsPerBlock][kMaxTokens * 3 * kE];
  __shared__ float s_h[kWarpsPerBlock][kMaxTokens * kF];
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  const WarpScratch s{s_x[warp], s_qkv[warp], s_h[warp]};
  const WarpExec exec{lane};
  const std::int64_t stride = static_cast<std::int64_t>(gridDim.x) * kWarpsPerBlock;
  for (std::int64_t a = static_cast<std::int64_t>(blockIdx.x) * kWarpsPerBlock + warp; a < A;
       a += stride)
    score_action(exec, w, n, fuse, eps, actions + a * 6, q + a * 2, s);
}

void check_args(const QNetCudaArgs& args) {
  if (args.n < 1 || args.n > kMaxTokens)
    throw Error(ErrorCode::kInvalidArgument,
                "cuda::qnetwork_score: n = " + std::to_string(args.n) + " tokens, expected 1..8");
  if (!args.token_terms || !args.act_w || !args.q_w || !args.q_b ||
      (args.fuse && (!args.fuse_w || !args.fuse_term)))
    throw Error(ErrorCode::kNullPointer, "cuda::qnetwork_score: a weight pointer is null");
}

LayerEps layer_eps(const QNetCudaArgs& args) {
  LayerEps eps{};
  for (int l = 0; l < kLayers; ++l) eps.v[l] = args.layers[l].eps;
  return eps;
}

}  // namespace

void qnetwork_score(int device, const QNetCudaArgs& args, const float* actions, std::int64_t A,
                    float* q) {
  check_args(args);
  if (A <= 0) return;
  const std::vector<float> packed = pack(args);
  const LayerEps eps = layer_eps(args);
  DeviceGuard guard(device);
  DeviceFloats d_w(packed.size());
  PK_CUDA_CHECK(
      cudaMemcpy(d_w.ptr, packed.data(), packed.size() * sizeof(float), cudaMemcpyHostToDevice));
  const std::int64_t chunk = std::min(A, kChunkActions);
  DeviceFloats d_a(static_cast<std::size_t>(chunk) * 6), d_q(static_cast<std::size_t>(chunk) * 2);
  for (std::int64_t a0 = 0; a0 < A; a0 += chunk) {
    const std::int64_t m = std::min(chunk, A - a0);
    PK_CUDA_CHECK(cudaMemcpy(d_a.ptr, actions + a0 * 6,
                             static_cast<std::size_t>(m) * 6 * sizeof(float),
                             cudaMemcpyHostToDevice));
    const int blocks = static_cast<int>(
        std::min<std::int64_t>((m + kWarpsPerBlock - 1) / kWarpsPerBlock, kMaxBlocks));
    qnetwork_kernel<<<blocks, kWarpsPerBlock * 32>>>(d_w.ptr, args.n, args.fuse ? 1 : 0, eps,
                                                     d_a.ptr, m, d_q.ptr);
    PK_CUDA_CHECK(cudaGetLastError());
    // The copy waits for the kernel and reports its errors too.
    PK_CUDA_CHECK(cudaMemcpy(q + a0 * 2, d_q.ptr, static_cast<std::size_t>(m) * 2 * sizeof(float),
                             cudaMemcpyDeviceToHost));
  }
}

void qnetwork_score_emulated(const QNetCudaArgs& args, const float* actions, std::int64_t A,
                             float* q, bool reverse_lanes) {
  check_args(args);
  const std::vector<float> packed = pack(args);
  const LayerEps eps = layer_eps(args);
  std::vector<float> x(kMaxTokens * kE), qkv(kMaxTokens * 3 * kE), h(kMaxTokens * kF);
  const WarpScratch s{x.data(), qkv.data(), h.data()};
  const HostExec exec{reverse_lanes};
  for (std::int64_t a = 0; a < A; ++a)
    score_action(exec, packed.data(), args.n, args.fuse ? 1 : 0, eps, actions + a * 6, q + a * 2,
                 s);
}

}  // namespace cuda
}  // namespace pilekit
