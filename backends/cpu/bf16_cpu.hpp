#pragma once
// Reduced-precision (BF16) products of the network layers on the CPU (the opt-in
// Precision::kBF16 of pilekit/network.hpp). Weights and activations are rounded to BF16 (round to
// nearest even), products are summed in FP32. Three implementations, picked at run time:
//  - AMX tiles (TDPBF16PS), when the CPU has AMX-TILE + AMX-BF16 + AVX512-BF16 and Linux grants
//    this process the tile data state (arch_prctl ARCH_REQ_XCOMP_PERM, asked once);
//  - AVX512-BF16 (VDPBF16PS), when the CPU has AVX512F/BW + AVX512-BF16 and the OS saves ZMM state;
//  - emulated: the same BF16-rounded values in FP32 fused multiply-adds (pilekit's Highway GEMM).
//    Products of two BF16 values are exact in FP32, so the emulation differs from the hardware
//    paths only in how the FP32 sums are rounded (and in denormals, which the BF16 instructions
//    flush to zero): a few FP32 ulps, not bit-identical (tests/test_network.cpp measures it).
// The code for AMX / AVX512-BF16 is compiled with function-level target attributes in
// bf16_cpu.cpp, so the library still loads and runs on CPUs without them.

#include <cstdint>
#include <cstring>
#include <vector>

namespace pilekit {
namespace cpu {

/// Instruction sets of the BF16 products, in increasing preference.
enum class Bf16Isa { kEmulated = 0, kAvx512Bf16 = 1, kAmx = 2 };

/// The best BF16 instruction set this CPU and OS allow (detected once; AMX asks Linux for the
/// tile permission the first time).
Bf16Isa bf16_isa_supported();
/// The one the BF16 products use: the supported one, capped by set_bf16_isa_limit.
Bf16Isa bf16_isa();
/// Caps the instruction set (tests and benchmarks compare the paths); not thread-safe to change
/// while products run. kAmx (the default) means "no cap".
void set_bf16_isa_limit(Bf16Isa limit);
/// "AMX", "AVX512_BF16" or "emulated".
const char* bf16_isa_name(Bf16Isa isa);

/// float -> BF16, round to nearest even; NaN stays NaN (quiet), infinities stay infinite.
inline std::uint16_t to_bf16(float x) {
  std::uint32_t u;
  std::memcpy(&u, &x, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<std::uint16_t>((u >> 16) | 0x40u);
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<std::uint16_t>(u >> 16);
}
/// BF16 -> float (exact).
inline float from_bf16(std::uint16_t b) {
  const std::uint32_t u = static_cast<std::uint32_t>(b) << 16;
  float x;
  std::memcpy(&x, &u, 4);
  return x;
}
inline float round_bf16(float x) { return from_bf16(to_bf16(x)); }

/// A Linear weight W (n x k, PyTorch layout) rounded to BF16, packed once for the products.
/// n and k are padded with zeros to multiples of 32 (np, kp). `packed` is the VNNI layout both
/// AMX and VDPBF16PS read: blocks of 16 output columns, in each kp/2 rows of 16 (k even, k odd)
/// pairs; `rounded_t` holds the same BF16 values as floats, kp x np (for the emulated path).
struct Bf16Weight {
  int n = 0, k = 0, np = 0, kp = 0;
  std::vector<std::uint16_t> packed;
  std::vector<float> rounded_t;
  static Bf16Weight pack(const float* w, int n, int k);
};

/// Y (M x w.np floats, row stride ldy) = A W^T (Y += A W^T when `accumulate`) on the calling
/// thread. A is M x w.kp BF16, row-major (values already rounded; columns past w.k zero); M must
/// be a multiple of 32 (all M rows of Y are written).
void bf16_gemm_serial(std::int64_t M, const std::uint16_t* A, const Bf16Weight& w, float* Y,
                      std::int64_t ldy, bool accumulate = false);

/// Rounds `n` floats of each of `rows` rows to BF16 after y = relu(x + bias) (bias may be null;
/// relu optional): src row stride lds floats, dst row stride ldd values.
void bf16_round_rows(std::int64_t rows, int n, const float* src, std::int64_t lds,
                     const float* bias, bool relu, std::uint16_t* dst, std::int64_t ldd);

/// The scorers' candidate-row MLP in BF16 (ReorientScorer with Precision::kBF16): row r = p * G + g
/// gets h1 = relu(pt[p] + gt[g]) (FP32 first-layer terms, H wide), rounded to BF16; h2 =
/// relu(h1 W2^T + b2) rounded to BF16; h3 = relu(h2 W3^T + b3) kept in FP32; out[r] = h3 head^T +
/// head_b (FP32), sigmoid on its first `sig` of `outs` values. H must be w2.kp = w2.np = w3.kp =
/// w3.np. Fixed chunks of rows on the worker threads.
void scorer_mlp_bf16(const float* pt, std::int64_t P, const float* gt, std::int64_t G, int H,
                     const Bf16Weight& w2, const float* b2, const Bf16Weight& w3, const float* b3,
                     const float* head_w, const float* head_b, int outs, int sig, float* out);

}  // namespace cpu
}  // namespace pilekit
