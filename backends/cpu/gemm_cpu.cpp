// Dense products of the network layers on the CPU: Y = X Wt (+ bias) (then ReLU), Wt K x N
// row-major. Highway vectors with runtime dispatch (AVX-512 / AVX2 / SSE4): register blocks of
// 4 rows x 4 vectors (8 x 2 for narrow outputs), fused multiply-add along K, oneTBB over (row
// block, column block) tiles. Each output's sum runs over k in order inside one tile, so results do
// not depend on the thread count. (OpenBLAS, the alternative, is selectable for comparison: see
// network_cpu.hpp.)

// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "backends/cpu/gemm_cpu.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <cstdint>

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace cpu {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;

template <int R, int V, class D>
HWY_INLINE void Block(D d, const float* HWY_RESTRICT X, std::int64_t ldx,
                      const float* HWY_RESTRICT Wt, int K, int N, int j0, float* HWY_RESTRICT Y,
                      std::int64_t ldy, const float* HWY_RESTRICT bias, bool relu,
                      bool accumulate) {
  using VF = hn::Vec<D>;
  const size_t L = hn::Lanes(d);
  VF acc[R][V];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < V; ++v) acc[r][v] = hn::Zero(d);
  for (int k = 0; k < K; ++k) {
    VF w[V];
    for (int v = 0; v < V; ++v)
      w[v] = hn::LoadU(d, Wt + static_cast<std::int64_t>(k) * N + j0 + v * L);
    for (int r = 0; r < R; ++r) {
      const VF x = hn::Set(d, X[r * ldx + k]);
      for (int v = 0; v < V; ++v) acc[r][v] = hn::MulAdd(x, w[v], acc[r][v]);
    }
  }
  const VF zero = hn::Zero(d);
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < V; ++v) {
      float* y = Y + r * ldy + j0 + v * L;
      VF val = acc[r][v];
      if (accumulate) val = hn::Add(hn::LoadU(d, y), val);
      if (bias) val = hn::Add(val, hn::LoadU(d, bias + j0 + v * L));
      if (relu) val = hn::IfThenElse(hn::Lt(val, zero), zero, val);  // NaN stays NaN
      hn::StoreU(val, d, y);
    }
}

template <int R>
HWY_INLINE void RowBlock(const float* HWY_RESTRICT X, std::int64_t ldx,
                         const float* HWY_RESTRICT Wt, int K, int N, int c0, int c1,
                         float* HWY_RESTRICT Y, std::int64_t ldy, const float* HWY_RESTRICT bias,
                         bool relu, bool accumulate) {
  const hn::ScalableTag<float> d;
  const int L = static_cast<int>(hn::Lanes(d));
  int j = c0;
  if constexpr (R <= 4)
    for (; j + 4 * L <= c1; j += 4 * L)
      Block<R, 4>(d, X, ldx, Wt, K, N, j, Y, ldy, bias, relu, accumulate);
  for (; j + 2 * L <= c1; j += 2 * L)
    Block<R, 2>(d, X, ldx, Wt, K, N, j, Y, ldy, bias, relu, accumulate);
  for (; j + L <= c1; j += L) Block<R, 1>(d, X, ldx, Wt, K, N, j, Y, ldy, bias, relu, accumulate);
  for (; j < c1; ++j)
    for (int r = 0; r < R; ++r) {
      float s = 0.0f;
      for (int k = 0; k < K; ++k) s += X[r * ldx + k] * Wt[static_cast<std::int64_t>(k) * N + j];
      float v = accumulate ? Y[r * ldy + j] + s : s;
      if (bias) v += bias[j];
      if (relu) v = v < 0.0f ? 0.0f : v;
      Y[r * ldy + j] = v;
    }
}

void GemmTile(const float* HWY_RESTRICT X, std::int64_t ldx, const float* HWY_RESTRICT Wt, int K,
              int N, std::int64_t r0, std::int64_t r1, int c0, int c1, float* HWY_RESTRICT Y,
              std::int64_t ldy, const float* HWY_RESTRICT bias, bool relu, bool accumulate) {
  std::int64_t r = r0;
  // Narrow outputs (at most two vectors wide, e.g. the Q-network's 32 features on AVX-512): 8-row
  // blocks, so that each loaded weight vector feeds 8 FMAs.
  const hn::ScalableTag<float> d;
  if (c1 - c0 <= static_cast<int>(2 * hn::Lanes(d)))
    for (; r + 8 <= r1; r += 8)
      RowBlock<8>(X + r * ldx, ldx, Wt, K, N, c0, c1, Y + r * ldy, ldy, bias, relu, accumulate);
  for (; r + 4 <= r1; r += 4)
    RowBlock<4>(X + r * ldx, ldx, Wt, K, N, c0, c1, Y + r * ldy, ldy, bias, relu, accumulate);
  for (; r < r1; ++r)
    RowBlock<1>(X + r * ldx, ldx, Wt, K, N, c0, c1, Y + r * ldy, ldy, bias, relu, accumulate);
}

}  // namespace HWY_NAMESPACE
}  // namespace cpu
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
#include <cblas.h>

#include <algorithm>

#include "backends/cpu/network_cpu.hpp"
#include "backends/cpu/parallel_for.hpp"

namespace pilekit {
namespace cpu {

HWY_EXPORT(GemmTile);

void gemm_wt(std::int64_t M, int N, int K, const float* X, std::int64_t ldx, const float* Wt,
             const float* bias, float* Y, std::int64_t ldy, bool relu, bool accumulate) {
  if (M <= 0 || N <= 0) return;
  // Tiles of 64 rows x 512 columns (whole rows when N is small): enough tasks for the threads,
  // each long enough to amortise the dispatch.
  constexpr std::int64_t kRows = 64;
  constexpr int kCols = 512;
  const std::int64_t row_tiles = (M + kRows - 1) / kRows;
  const int col_tiles = (N + kCols - 1) / kCols;
  parallel_for(
      row_tiles * col_tiles,
      [&](std::int64_t t) {
        const std::int64_t rt = t / col_tiles;
        const int ct = static_cast<int>(t % col_tiles);
        const std::int64_t r0 = rt * kRows, r1 = std::min(M, r0 + kRows);
        const int c0 = ct * kCols, c1 = std::min(N, c0 + kCols);
        HWY_DYNAMIC_DISPATCH(GemmTile)
        (X, ldx, Wt, K, N, r0, r1, c0, c1, Y, ldy, bias, relu, accumulate);
      },
      1);
}

void gemm_wt_serial(std::int64_t M, int N, int K, const float* X, std::int64_t ldx, const float* Wt,
                    const float* bias, float* Y, std::int64_t ldy, bool relu, bool accumulate) {
  if (M <= 0 || N <= 0) return;
  if (gemm_backend() == GemmBackend::kBlas) {  // the comparison path (OpenBLAS, its own threads)
    cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasNoTrans, static_cast<int>(M), N, K, 1.0f, X,
                static_cast<int>(ldx), Wt, N, accumulate ? 1.0f : 0.0f, Y, static_cast<int>(ldy));
    for (std::int64_t r = 0; r < M; ++r)
      for (int j = 0; j < N; ++j) {
        float v = Y[r * ldy + j];
        if (bias) v += bias[j];
        if (relu) v = v < 0.0f ? 0.0f : v;
        Y[r * ldy + j] = v;
      }
    return;
  }
  HWY_DYNAMIC_DISPATCH(GemmTile)(X, ldx, Wt, K, N, 0, M, 0, N, Y, ldy, bias, relu, accumulate);
}

}  // namespace cpu
}  // namespace pilekit
#endif  // HWY_ONCE
