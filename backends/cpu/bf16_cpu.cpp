// BF16 products on the CPU: AMX tiles, AVX512-BF16 or an FP32 emulation (see bf16_cpu.hpp).
// The AMX and AVX-512 functions carry their own target attributes; nothing here is compiled
// for those instruction sets globally, so only the dispatch below decides what runs.

#include "backends/cpu/bf16_cpu.hpp"

#include <algorithm>
#include <atomic>
#include <mutex>

#include "backends/cpu/network_cpu.hpp"
#include "backends/cpu/parallel_for.hpp"
#include "kernels/network.hpp"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define PILEKIT_BF16_X86 1
#include <cpuid.h>
#include <immintrin.h>
#ifdef __linux__
#include <sys/syscall.h>
#include <unistd.h>
#endif
// GCC 12 warns about the deliberately undefined vectors inside its own AVX-512 intrinsics.
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#define PK_TARGET_AVX512BF16 \
  __attribute__((target("avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,fma")))
#define PK_TARGET_AMX \
  __attribute__((target("avx512f,avx512bw,avx512dq,avx512vl,avx512bf16,fma,amx-tile,amx-bf16")))
#endif

namespace pilekit {
namespace cpu {

namespace {

#ifdef PILEKIT_BF16_X86
std::uint64_t xgetbv0() {
  std::uint32_t lo, hi;
  __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
  return (static_cast<std::uint64_t>(hi) << 32) | lo;
}
#endif

Bf16Isa detect_isa() {
#ifdef PILEKIT_BF16_X86
  unsigned a = 0, b = 0, c = 0, d = 0;
  if (!__get_cpuid(1, &a, &b, &c, &d) || !(c & (1u << 27))) return Bf16Isa::kEmulated;  // OSXSAVE
  const std::uint64_t xcr0 = xgetbv0();
  if ((xcr0 & 0xe6) != 0xe6) return Bf16Isa::kEmulated;  // OS saves SSE, AVX, opmask, ZMM state
  if (__get_cpuid_max(0, nullptr) < 7) return Bf16Isa::kEmulated;
  __cpuid_count(7, 0, a, b, c, d);
  const bool avx512 = (b >> 16 & 1) && (b >> 17 & 1) && (b >> 30 & 1) && (b >> 31 & 1);
  const bool amx = (d >> 24 & 1) && (d >> 22 & 1);  // AMX-TILE, AMX-BF16
  unsigned a1 = 0, b1 = 0, c1 = 0, d1 = 0;
  __cpuid_count(7, 1, a1, b1, c1, d1);
  const bool avx512bf16 = a1 >> 5 & 1;
  if (!avx512 || !avx512bf16) return Bf16Isa::kEmulated;
  const std::uint64_t tile_state = 3ull << 17;  // XTILECFG, XTILEDATA
  if (amx && (xcr0 & tile_state) == tile_state) {
#ifdef __linux__
    // Linux hands out the (large) tile data state only on request, once per process.
    constexpr long kArchReqXcompPerm = 0x1023, kXfeatureXtiledata = 18;
    if (syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) == 0) return Bf16Isa::kAmx;
#endif
  }
  return Bf16Isa::kAvx512Bf16;
#else
  return Bf16Isa::kEmulated;
#endif
}

std::atomic<int> g_limit{static_cast<int>(Bf16Isa::kAmx)};

// ---- emulated path (any CPU) -----------------------------------------------------------------
void gemm_emulated(std::int64_t M, const std::uint16_t* A, const Bf16Weight& w, float* Y,
                   std::int64_t ldy, bool accumulate) {
  thread_local std::vector<float> af;
  af.resize(static_cast<std::size_t>(M) * w.kp);
  for (std::size_t i = 0; i < af.size(); ++i) af[i] = from_bf16(A[i]);
  gemm_wt_serial(M, w.np, w.kp, af.data(), w.kp, w.rounded_t.data(), nullptr, Y, ldy, false,
                 accumulate);
}

void round_rows_scalar(std::int64_t rows, int n, const float* src, std::int64_t lds,
                       const float* bias, bool relu, std::uint16_t* dst, std::int64_t ldd) {
  for (std::int64_t r = 0; r < rows; ++r)
    for (int j = 0; j < n; ++j) {
      float v = src[r * lds + j] + (bias ? bias[j] : 0.0f);
      if (relu) v = kernels::relu(v);
      dst[r * ldd + j] = to_bf16(v);
    }
}

// h1 rows: relu(pt[p] + gt[g]) rounded, for rows r0 .. r0 + m.
void form_rows_scalar(std::int64_t r0, std::int64_t m, const float* pt, const float* gt,
                      std::int64_t G, int H, std::uint16_t* a) {
  for (std::int64_t i = 0; i < m; ++i) {
    const std::int64_t r = r0 + i;
    const float* pa = pt + (r / G) * H;
    const float* gb = gt + (r % G) * H;
    for (int j = 0; j < H; ++j) a[i * H + j] = to_bf16(kernels::relu(pa[j] + gb[j]));
  }
}

// out rows = relu(c + b3) head^T + head_b, sigmoid on the first `sig`.
void head_scalar(std::int64_t m, const float* c, int H, const float* b3, const float* hw,
                 const float* hb, int outs, int sig, float* out) {
  for (std::int64_t i = 0; i < m; ++i)
    for (int k = 0; k < outs; ++k) {
      float acc = 0.0f;
      for (int j = 0; j < H; ++j) acc += kernels::relu(c[i * H + j] + b3[j]) * hw[k * H + j];
      const float v = acc + hb[k];
      out[i * outs + k] = k < sig ? kernels::sigmoid(v) : v;
    }
}

#ifdef PILEKIT_BF16_X86
// ---- AVX512-BF16 -------------------------------------------------------------------------------
PK_TARGET_AVX512BF16 inline __m512i round_pair(__m512 lo, __m512 hi) {
  return reinterpret_cast<__m512i>(_mm512_cvtne2ps_pbh(hi, lo));  // low half from lo
}

PK_TARGET_AVX512BF16 void round_rows_avx512(std::int64_t rows, int n, const float* src,
                                            std::int64_t lds, const float* bias, bool relu,
                                            std::uint16_t* dst, std::int64_t ldd) {
  const __m512 zero = _mm512_setzero_ps();
  for (std::int64_t r = 0; r < rows; ++r) {
    const float* s = src + r * lds;
    std::uint16_t* o = dst + r * ldd;
    int j = 0;
    for (; j + 32 <= n; j += 32) {
      __m512 lo = _mm512_loadu_ps(s + j), hi = _mm512_loadu_ps(s + j + 16);
      if (bias) {
        lo = _mm512_add_ps(lo, _mm512_loadu_ps(bias + j));
        hi = _mm512_add_ps(hi, _mm512_loadu_ps(bias + j + 16));
      }
      if (relu) {  // max(0, x) returns x when x is NaN: NaN stays NaN, like kernels::relu
        lo = _mm512_max_ps(zero, lo);
        hi = _mm512_max_ps(zero, hi);
      }
      _mm512_storeu_si512(o + j, round_pair(lo, hi));
    }
    for (; j < n; ++j) {
      float v = s[j] + (bias ? bias[j] : 0.0f);
      if (relu) v = kernels::relu(v);
      o[j] = to_bf16(v);
    }
  }
}

PK_TARGET_AVX512BF16 void form_rows_avx512(std::int64_t r0, std::int64_t m, const float* pt,
                                           const float* gt, std::int64_t G, int H,
                                           std::uint16_t* a) {
  const __m512 zero = _mm512_setzero_ps();
  std::int64_t p = r0 / G, g = r0 % G;
  for (std::int64_t i = 0; i < m; ++i) {
    const float* pa = pt + p * H;
    const float* gb = gt + g * H;
    std::uint16_t* o = a + i * H;
    for (int j = 0; j < H; j += 32) {  // H is a multiple of 32
      const __m512 lo =
          _mm512_max_ps(zero, _mm512_add_ps(_mm512_loadu_ps(pa + j), _mm512_loadu_ps(gb + j)));
      const __m512 hi = _mm512_max_ps(
          zero, _mm512_add_ps(_mm512_loadu_ps(pa + j + 16), _mm512_loadu_ps(gb + j + 16)));
      _mm512_storeu_si512(o + j, round_pair(lo, hi));
    }
    if (++g == G) {
      g = 0;
      ++p;
    }
  }
}

PK_TARGET_AVX512BF16 void head_avx512(std::int64_t m, const float* c, int H, const float* b3,
                                      const float* hw, const float* hb, int outs, int sig,
                                      float* out) {
  const __m512 zero = _mm512_setzero_ps();
  for (std::int64_t i = 0; i < m; ++i) {
    __m512 acc[4] = {zero, zero, zero, zero};
    for (int j = 0; j < H; j += 16) {
      const __m512 h = _mm512_max_ps(
          zero, _mm512_add_ps(_mm512_loadu_ps(c + i * H + j), _mm512_loadu_ps(b3 + j)));
      for (int k = 0; k < outs; ++k)
        acc[k] = _mm512_fmadd_ps(h, _mm512_loadu_ps(hw + k * H + j), acc[k]);
    }
    for (int k = 0; k < outs; ++k) {
      const float v = _mm512_reduce_add_ps(acc[k]) + hb[k];
      out[i * outs + k] = k < sig ? kernels::sigmoid(v) : v;
    }
  }
}

// Register blocks of 4 rows x V vectors of 16 columns; one VDPBF16PS per (row, vector, k pair).
template <int V>
PK_TARGET_AVX512BF16 inline void dp_block(const std::uint16_t* A, int kp, const std::uint16_t* B,
                                          int half, float* Y, std::int64_t ldy, bool accumulate) {
  __m512 acc[4][V];
  for (int r = 0; r < 4; ++r)
    for (int v = 0; v < V; ++v)
      acc[r][v] = accumulate ? _mm512_loadu_ps(Y + r * ldy + v * 16) : _mm512_setzero_ps();
  for (int q = 0; q < half; ++q) {
    __m512bh w[V];
    for (int v = 0; v < V; ++v)
      w[v] = reinterpret_cast<__m512bh>(
          _mm512_loadu_si512(B + (static_cast<std::int64_t>(v) * half + q) * 32));
    for (int r = 0; r < 4; ++r) {
      std::int32_t pair;
      std::memcpy(&pair, A + static_cast<std::int64_t>(r) * kp + 2 * q, 4);
      const __m512bh x = reinterpret_cast<__m512bh>(_mm512_set1_epi32(pair));
      for (int v = 0; v < V; ++v) acc[r][v] = _mm512_dpbf16_ps(acc[r][v], x, w[v]);
    }
  }
  for (int r = 0; r < 4; ++r)
    for (int v = 0; v < V; ++v) _mm512_storeu_ps(Y + r * ldy + v * 16, acc[r][v]);
}

PK_TARGET_AVX512BF16 void gemm_avx512bf16(std::int64_t M, const std::uint16_t* A,
                                          const Bf16Weight& w, float* Y, std::int64_t ldy,
                                          bool accumulate) {
  const int half = w.kp / 2, blocks = w.np / 16;  // blocks is even (np is a multiple of 32)
  for (std::int64_t m0 = 0; m0 < M; m0 += 4) {
    int nb = 0;
    for (; nb + 4 <= blocks; nb += 4)
      dp_block<4>(A + m0 * w.kp, w.kp, w.packed.data() + static_cast<std::int64_t>(nb) * half * 32,
                  half, Y + m0 * ldy + nb * 16, ldy, accumulate);
    for (; nb < blocks; nb += 2)
      dp_block<2>(A + m0 * w.kp, w.kp, w.packed.data() + static_cast<std::int64_t>(nb) * half * 32,
                  half, Y + m0 * ldy + nb * 16, ldy, accumulate);
  }
}

// ---- AMX -------------------------------------------------------------------------------------
struct alignas(64) TileConfig {
  std::uint8_t palette_id;
  std::uint8_t start_row;
  std::uint8_t reserved[14];
  std::uint16_t colsb[16];
  std::uint8_t rows[16];
};

// Blocks of 32 rows x 32 columns: tiles 0-3 accumulate (2 x 2 of 16 x 16 FP32), 4-5 hold two
// 16-row slices of A (32 BF16 of k each), 6-7 two 16-column slices of W (16 k pairs each).
PK_TARGET_AMX void gemm_amx(std::int64_t M, const std::uint16_t* A, const Bf16Weight& w, float* Y,
                            std::int64_t ldy, bool accumulate) {
  TileConfig cfg;
  std::memset(&cfg, 0, sizeof cfg);
  cfg.palette_id = 1;
  for (int t = 0; t < 8; ++t) {
    cfg.rows[t] = 16;
    cfg.colsb[t] = 64;
  }
  _tile_loadconfig(&cfg);
  const int kp = w.kp, half = kp / 2;
  const long lda = static_cast<long>(kp) * 2, ldc = static_cast<long>(ldy) * 4;
  for (std::int64_t m0 = 0; m0 < M; m0 += 32) {
    const std::uint16_t* a0 = A + m0 * kp;
    const std::uint16_t* a1 = a0 + 16 * static_cast<std::int64_t>(kp);
    for (int n0 = 0; n0 < w.np; n0 += 32) {
      const std::uint16_t* b0 = w.packed.data() + static_cast<std::int64_t>(n0 / 16) * half * 32;
      const std::uint16_t* b1 = b0 + static_cast<std::int64_t>(half) * 32;
      float* y = Y + m0 * ldy + n0;
      if (accumulate) {
        _tile_loadd(0, y, ldc);
        _tile_loadd(1, y + 16, ldc);
        _tile_loadd(2, y + 16 * ldy, ldc);
        _tile_loadd(3, y + 16 * ldy + 16, ldc);
      } else {
        _tile_zero(0);
        _tile_zero(1);
        _tile_zero(2);
        _tile_zero(3);
      }
      for (int k0 = 0; k0 < kp; k0 += 32) {
        _tile_loadd(4, a0 + k0, lda);
        _tile_loadd(5, a1 + k0, lda);
        _tile_loadd(6, b0 + k0 * 16, 64);
        _tile_loadd(7, b1 + k0 * 16, 64);
        _tile_dpbf16ps(0, 4, 6);
        _tile_dpbf16ps(1, 4, 7);
        _tile_dpbf16ps(2, 5, 6);
        _tile_dpbf16ps(3, 5, 7);
      }
      _tile_stored(0, y, ldc);
      _tile_stored(1, y + 16, ldc);
      _tile_stored(2, y + 16 * ldy, ldc);
      _tile_stored(3, y + 16 * ldy + 16, ldc);
    }
  }
  _tile_release();
}
#endif  // PILEKIT_BF16_X86

}  // namespace

Bf16Isa bf16_isa_supported() {
  static const Bf16Isa isa = detect_isa();
  return isa;
}

Bf16Isa bf16_isa() {
  return static_cast<Bf16Isa>(std::min(static_cast<int>(bf16_isa_supported()), g_limit.load()));
}

void set_bf16_isa_limit(Bf16Isa limit) { g_limit.store(static_cast<int>(limit)); }

const char* bf16_isa_name(Bf16Isa isa) {
  switch (isa) {
    case Bf16Isa::kAmx:
      return "AMX";
    case Bf16Isa::kAvx512Bf16:
      return "AVX512_BF16";
    default:
      return "emulated";
  }
}

Bf16Weight Bf16Weight::pack(const float* w, int n, int k) {
  Bf16Weight p;
  p.n = n;
  p.k = k;
  p.np = (n + 31) / 32 * 32;
  p.kp = (k + 31) / 32 * 32;
  const int half = p.kp / 2;
  p.packed.assign(static_cast<std::size_t>(p.np) * p.kp, 0);
  p.rounded_t.assign(static_cast<std::size_t>(p.np) * p.kp, 0.0f);
  for (int j = 0; j < n; ++j)
    for (int i = 0; i < k; ++i) {
      const std::uint16_t b = to_bf16(w[static_cast<std::int64_t>(j) * k + i]);
      p.packed[((static_cast<std::size_t>(j / 16) * half + i / 2) * 16 + j % 16) * 2 + i % 2] = b;
      p.rounded_t[static_cast<std::size_t>(i) * p.np + j] = from_bf16(b);
    }
  return p;
}

void bf16_gemm_serial(std::int64_t M, const std::uint16_t* A, const Bf16Weight& w, float* Y,
                      std::int64_t ldy, bool accumulate) {
  if (M <= 0) return;
#ifdef PILEKIT_BF16_X86
  switch (bf16_isa()) {
    case Bf16Isa::kAmx:
      return gemm_amx(M, A, w, Y, ldy, accumulate);
    case Bf16Isa::kAvx512Bf16:
      return gemm_avx512bf16(M, A, w, Y, ldy, accumulate);
    default:
      break;
  }
#endif
  gemm_emulated(M, A, w, Y, ldy, accumulate);
}

void bf16_round_rows(std::int64_t rows, int n, const float* src, std::int64_t lds,
                     const float* bias, bool relu, std::uint16_t* dst, std::int64_t ldd) {
#ifdef PILEKIT_BF16_X86
  if (bf16_isa() != Bf16Isa::kEmulated)
    return round_rows_avx512(rows, n, src, lds, bias, relu, dst, ldd);
#endif
  round_rows_scalar(rows, n, src, lds, bias, relu, dst, ldd);
}

void scorer_mlp_bf16(const float* pt, std::int64_t P, const float* gt, std::int64_t G, int H,
                     const Bf16Weight& w2, const float* b2, const Bf16Weight& w3, const float* b3,
                     const float* head_w, const float* head_b, int outs, int sig, float* out) {
  const std::int64_t rows = P * G;
  constexpr std::int64_t kSub = 256;  // rows per step: 64 KB of BF16 + 128 KB of FP32, in L2
  const bool simd = bf16_isa() != Bf16Isa::kEmulated;
  const int chunks =
      static_cast<int>(std::min<std::int64_t>((rows + kSub - 1) / kSub, 4 * thread_count()));
  parallel_chunks(rows, chunks, [&](int, std::int64_t b, std::int64_t e) {
    std::vector<std::uint16_t> a(static_cast<std::size_t>(kSub) * H, 0);
    std::vector<float> c(static_cast<std::size_t>(kSub) * H);
    for (std::int64_t r0 = b; r0 < e; r0 += kSub) {
      const std::int64_t m = std::min(kSub, e - r0), mp = (m + 31) / 32 * 32;
      if (mp > m) std::fill(a.begin() + m * H, a.begin() + mp * H, std::uint16_t{0});
#ifdef PILEKIT_BF16_X86
      if (simd)
        form_rows_avx512(r0, m, pt, gt, G, H, a.data());
      else
#endif
        form_rows_scalar(r0, m, pt, gt, G, H, a.data());
      bf16_gemm_serial(mp, a.data(), w2, c.data(), H);
      bf16_round_rows(m, H, c.data(), H, b2, true, a.data(), H);
      bf16_gemm_serial(mp, a.data(), w3, c.data(), H);
#ifdef PILEKIT_BF16_X86
      if (simd)
        head_avx512(m, c.data(), H, b3, head_w, head_b, outs, sig, out + r0 * outs);
      else
#endif
        head_scalar(m, c.data(), H, b3, head_w, head_b, outs, sig, out + r0 * outs);
    }
  });
}

}  // namespace cpu
}  // namespace pilekit
