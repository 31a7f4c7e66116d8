// PkCompress and PkCompressStore (backends/cpu/hwy_lanes.inc), which every compress of the CPU
// backend goes through, against what a compress means, for every mask of every 32-bit lane type,
// on every Highway target this machine runs. On AVX2, SSE4 and SSSE3 they are pilekit's own
// static table (Highway 1.0.3 rebuilds its table on the stack at each call there); elsewhere
// Highway's compress. The kernels' reference tests use them only with the masks their data give.
// clang-format off
#undef HWY_TARGET_INCLUDE
#define HWY_TARGET_INCLUDE "tests/test_simd_compress.cpp"
#include <hwy/foreach_target.h>  // IWYU pragma: keep
#include <hwy/highway.h>
// clang-format on

#include <cstddef>
#include <cstdint>
#include <cstring>

HWY_BEFORE_NAMESPACE();
namespace pilekit {
namespace testsimd {
namespace HWY_NAMESPACE {
namespace hn = hwy::HWY_NAMESPACE;
#include "backends/cpu/hwy_lanes.inc"

namespace {
/// Wrong results of PkCompress and PkCompressStore of lanes of type T over every mask of a
/// vector of up to kCap lanes (below a full vector: Highway's compress on every target).
template <typename T, std::size_t kCap>
std::int64_t CheckType() {
  const hn::CappedTag<T, kCap> d;
  const hn::RebindToUnsigned<decltype(d)> du;
  const std::size_t n = hn::Lanes(d);
  alignas(64) T in[16], out[32], stored[32];
  for (std::size_t l = 0; l < n; ++l) in[l] = static_cast<T>(100 + 3 * l);
  const auto v = hn::Load(d, in);
  const auto lane_bit = hn::Set(du, 1u) << hn::Iota(du, 0);
  std::int64_t bad = 0;
  for (std::uint32_t m = 0; m < (1u << n); ++m) {
    const auto mask = hn::RebindMask(
        d, hn::Ne(hn::And(hn::Set(du, m), lane_bit), hn::Zero(du)));
    hn::StoreU(PkCompress(v, mask), d, out);
    std::memset(stored, 0, sizeof(stored));
    const std::size_t count = PkCompressStore(v, mask, d, stored);
    std::size_t k = 0;
    for (std::size_t l = 0; l < n; ++l) {
      if (!((m >> l) & 1u)) continue;
      if (!(out[k] == in[l])) ++bad;
      if (!(stored[k] == in[l])) ++bad;
      ++k;
    }
    if (count != k) ++bad;
  }
  return bad;
}
}  // namespace

/// The number of wrong results (0 when right); the target that ran in *target.
std::int64_t CheckCompress(std::int64_t* target) {
  *target = HWY_TARGET;
  std::int64_t bad = 0;
  bad += CheckType<std::int32_t, 16>() + CheckType<std::uint32_t, 16>() + CheckType<float, 16>();
  bad += CheckType<std::int32_t, 8>() + CheckType<float, 8>();
  bad += CheckType<std::int32_t, 4>() + CheckType<float, 4>();
  return bad;
}

// NOLINTNEXTLINE(google-readability-namespace-comments)
}  // namespace HWY_NAMESPACE
}  // namespace testsimd
}  // namespace pilekit
HWY_AFTER_NAMESPACE();

#if HWY_ONCE
#include <gtest/gtest.h>
#include <hwy/targets.h>

namespace pilekit {
namespace testsimd {
HWY_EXPORT(CheckCompress);

TEST(SimdCompress, EveryMaskOfEveryLaneTypeOnEveryTarget) {
  std::int64_t ran_all = 0;
  for (int b = 0; b < 63; ++b) {
    const std::int64_t t = std::int64_t{1} << b;
    if (!(hwy::SupportedTargets() & HWY_TARGETS & t)) continue;
    hwy::SetSupportedTargetsForTest(t);
    std::int64_t ran = 0;
    const std::int64_t bad = HWY_DYNAMIC_DISPATCH(CheckCompress)(&ran);
    hwy::SetSupportedTargetsForTest(0);
    EXPECT_EQ(bad, 0) << hwy::TargetName(ran);
    EXPECT_EQ(ran, t) << "asked for " << hwy::TargetName(t) << ", ran " << hwy::TargetName(ran);
    ran_all |= ran;
  }
  // The table path runs wherever the CPU has AVX2 (every x86 machine this project is built on).
  if (hwy::SupportedTargets() & HWY_AVX2) EXPECT_TRUE(ran_all & HWY_AVX2);
  EXPECT_NE(ran_all, 0);
}

}  // namespace testsimd
}  // namespace pilekit
#endif
