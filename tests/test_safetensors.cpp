// safetensors reader/writer: round trips in F32/BF16/F16, conversions against the IEEE
// definitions, and every malformed-file case the reader must reject (issue 6, issue 8).

#include <dirent.h>
#include <gtest/gtest.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <limits>
#include <random>
#include <string>

#include "pilekit/pilekit.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"

namespace pilekit {
namespace {

using testdata::ThrowsError;

TensorDict sample_dict(unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> n(0.0f, 2.0f);
  TensorDict d;
  d["a.weight"] = Tensor({3, 4});
  d["a.bias"] = Tensor({4});
  d["scalar"] = Tensor(std::vector<std::int64_t>{});
  d["empty"] = Tensor({0, 5});
  for (auto& kv : d)
    for (float& v : kv.second.data) v = n(rng);
  return d;
}

// An image built by hand from a JSON header and data bytes.
std::vector<std::uint8_t> image(const std::string& header, std::size_t data_bytes,
                                std::uint64_t claimed_len = UINT64_MAX) {
  const std::uint64_t n = claimed_len == UINT64_MAX ? header.size() : claimed_len;
  std::vector<std::uint8_t> b(8 + header.size() + data_bytes, 0);
  for (int i = 0; i < 8; ++i) b[i] = static_cast<std::uint8_t>(n >> (8 * i));
  std::memcpy(b.data() + 8, header.data(), header.size());
  return b;
}

TEST(Safetensors, RoundTripF32IsExact) {
  const TensorDict d = sample_dict(1);
  const auto bytes = serialize_safetensors(d);
  const TensorDict r = parse_safetensors(bytes.data(), bytes.size());
  ASSERT_EQ(r.size(), d.size());
  for (const auto& kv : d) {
    ASSERT_TRUE(r.count(kv.first)) << kv.first;
    EXPECT_EQ(r.at(kv.first).shape, kv.second.shape) << kv.first;
    EXPECT_EQ(r.at(kv.first).data, kv.second.data) << kv.first;
  }
}

TEST(Safetensors, RoundTripHalfTypesMatchTheirRounding) {
  const TensorDict d = sample_dict(2);
  for (StorageDtype dt : {StorageDtype::kBF16, StorageDtype::kF16}) {
    const auto bytes = serialize_safetensors(d, dt);
    const TensorDict r = parse_safetensors(bytes.data(), bytes.size());
    for (const auto& kv : d)
      for (std::size_t i = 0; i < kv.second.data.size(); ++i) {
        const float v = kv.second.data[i], got = r.at(kv.first).data[i];
        // relative error bound of the format: 2^-8 (bf16) and 2^-11 (f16), for normal values
        const float tol = std::fabs(v) * (dt == StorageDtype::kBF16 ? 1.0f / 256 : 1.0f / 2048);
        EXPECT_LE(std::fabs(got - v), tol) << kv.first << "[" << i << "]";
      }
  }
}

TEST(Safetensors, HalfConversionsAreExactOnEveryBitPattern) {
  for (std::uint32_t h = 0; h < 65536; ++h) {
    const auto bits = static_cast<std::uint16_t>(h);
    const float f = f16_to_float(bits);
    const float b = bf16_to_float(bits);
    if (std::isnan(f)) {
      EXPECT_TRUE(std::isnan(f16_to_float(float_to_f16(f))));
    } else {
      EXPECT_EQ(float_to_f16(f), bits) << h;  // every half is a float: round trip is identity
    }
    if (!std::isnan(b)) EXPECT_EQ(float_to_bf16(b), bits) << h;
  }
  // Reference values from the IEEE definitions.
  EXPECT_EQ(f16_to_float(0x3C00), 1.0f);
  EXPECT_EQ(f16_to_float(0x0001), std::ldexp(1.0f, -24));
  EXPECT_EQ(f16_to_float(0x7BFF), 65504.0f);
  EXPECT_EQ(float_to_f16(65520.0f), 0x7C00);                      // rounds to inf
  EXPECT_EQ(float_to_f16(1.0f + std::ldexp(1.0f, -11)), 0x3C00);  // tie to even
  EXPECT_EQ(float_to_bf16(1.0f + std::ldexp(1.0f, -8)), 0x3F80);  // tie to even
}

TEST(Safetensors, ReadsWhatItWritesThroughAFile) {
  const TensorDict d = sample_dict(3);
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_st_roundtrip.safetensors";
  write_safetensors(path, d);
  const TensorDict r = read_safetensors(path);
  EXPECT_EQ(r.at("a.weight").data, d.at("a.weight").data);
  std::remove(path.c_str());
}

TEST(Safetensors, AcceptsMetadataAndAnyTensorOrder) {
  const std::string h =
      R"({"__metadata__":{"format":"pt"},"b":{"dtype":"F32","shape":[1],"data_offsets":[4,8]},)"
      R"("a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}})";
  auto b = image(h, 8);
  const float one = 1.0f, two = 2.0f;
  std::memcpy(b.data() + 8 + h.size(), &one, 4);
  std::memcpy(b.data() + 8 + h.size() + 4, &two, 4);
  const TensorDict r = parse_safetensors(b.data(), b.size());
  EXPECT_EQ(r.at("a").data[0], 1.0f);
  EXPECT_EQ(r.at("b").data[0], 2.0f);
}

TEST(SafetensorsBadInput, TruncatedAndOversizedHeaders) {
  const auto good = serialize_safetensors(sample_dict(4));
  EXPECT_TRUE(
      ThrowsError([&] { parse_safetensors(good.data(), 5); }, ErrorCode::kParseError, "8-byte"));
  // header length past the end of the file
  EXPECT_TRUE(ThrowsError([&] { parse_safetensors(good.data(), 40); }, ErrorCode::kParseError,
                          "past the end"));
  auto past = image("{}", 0, 1000);
  EXPECT_TRUE(ThrowsError([&] { parse_safetensors(past.data(), past.size()); },
                          ErrorCode::kParseError, "past the end"));
  auto huge = image("{}", 0, kMaxSafetensorsHeaderBytes + 1);
  EXPECT_TRUE(ThrowsError([&] { parse_safetensors(huge.data(), huge.size()); },
                          ErrorCode::kResourceLimit, "exceeds the limit"));
  auto max64 = image("{}", 0, UINT64_MAX - 3);
  EXPECT_TRUE(ThrowsError([&] { parse_safetensors(max64.data(), max64.size()); },
                          ErrorCode::kResourceLimit, "exceeds the limit"));
  // truncated data: the last tensor's bytes are cut off
  EXPECT_TRUE(ThrowsError([&] { parse_safetensors(good.data(), good.size() - 1); },
                          ErrorCode::kParseError, "truncated"));
  EXPECT_TRUE(ThrowsError([&] { read_safetensors("/nonexistent/x.safetensors"); },
                          ErrorCode::kIoError, "cannot open"));
  // a corrupt file: the parse error names the file, with the "pilekit: <code>: " prefix once
  {
    const std::string path =
        testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_corrupt.safetensors";
    {
      std::ofstream f(path, std::ios::binary);
      f.write(reinterpret_cast<const char*>(good.data()), static_cast<std::streamsize>(good.size() - 1));
    }
    try {
      read_safetensors(path);
      ADD_FAILURE() << "a truncated file was accepted";
    } catch (const Error& e) {
      const std::string w = e.what();
      EXPECT_EQ(e.code(), ErrorCode::kParseError);
      EXPECT_EQ(w.rfind("pilekit: ParseError: ", 0), 0u) << w;
      EXPECT_EQ(w.find("pilekit:", 1), std::string::npos) << w;
      EXPECT_NE(w.find(path), std::string::npos) << w;
    }
    std::remove(path.c_str());
  }
}

TEST(SafetensorsBadInput, MalformedEntriesNameTheTensor) {
  struct Case {
    std::string header;
    std::size_t data;
    ErrorCode code;
    std::string needle;
  };
  const std::vector<Case> cases = {
      {"not json", 0, ErrorCode::kParseError, "not valid JSON"},
      {"[1,2]", 0, ErrorCode::kParseError, "not a JSON object"},
      {R"({"w":{"dtype":"F64","shape":[1],"data_offsets":[0,8]}})", 8, ErrorCode::kUnsupported,
       "'w'"},
      {R"({"w":{"shape":[1],"data_offsets":[0,4]}})", 4, ErrorCode::kParseError, "'w'"},
      {R"({"w":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}})", 4, ErrorCode::kParseError,
       "'w'"},
      {R"({"w":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}})", 8, ErrorCode::kParseError,
       "'w'"},
      {R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[8,4]}})", 8, ErrorCode::kParseError,
       "'w'"},
      {R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4,8]}})", 8, ErrorCode::kParseError,
       "'w'"},
      {R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})", 4, ErrorCode::kParseError,
       "'w'"},
      {R"({"w":{"dtype":"F32","shape":[65536,65536],"data_offsets":[0,4]}})", 4,
       ErrorCode::kParseError, "'w'"},
      // a dimension beyond a Tensor's 2^31-1 elements, also in an empty tensor (it loaded as
      // [INT64_MAX, 0] for [2^64 - 1, 0] before; found by a review)
      {R"({"w":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,4]}})", 4,
       ErrorCode::kResourceLimit, "'w'"},
      {R"({"w":{"dtype":"F32","shape":[18446744073709551615,0],"data_offsets":[0,0]}})", 0,
       ErrorCode::kResourceLimit, "'w'"},
      {R"({"w":{"dtype":"F32","shape":[2147483648,0],"data_offsets":[0,0]}})", 0,
       ErrorCode::kResourceLimit, "'w'"},
      {R"({"w":{"dtype":"F32","shape":[1,1,1,1,1,1,1,1,1],"data_offsets":[0,4]}})", 4,
       ErrorCode::kResourceLimit, "'w'"},
      {R"({"u":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
       R"("w":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
       12, ErrorCode::kParseError, "overlaps"},
      {R"({"__metadata__":{"a":1}})", 0, ErrorCode::kParseError, "__metadata__"},
      // one name twice: the first entry was dropped unchecked (found by a review)
      {R"({"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},)"
       R"("w":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}})",
       8, ErrorCode::kParseError, "'w' appears twice"},
  };
  for (const Case& c : cases) {
    const auto b = image(c.header, c.data);
    EXPECT_TRUE(ThrowsError([&] { parse_safetensors(b.data(), b.size()); }, c.code, c.needle))
        << c.header;
  }
}

// A tensor name that is not UTF-8 cannot go into the JSON header: a pilekit::Error, not
// nlohmann's exception.
TEST(SafetensorsBadInput, NonUtf8NameIsRefused) {
  TensorDict d;
  d["ok"] = Tensor({1});
  d["bad\xff"] = Tensor({1});
  EXPECT_TRUE(ThrowsError([&] { serialize_safetensors(d); }, ErrorCode::kInvalidArgument, "UTF-8"));
}

// Reading a directory is kIoError (it sized as about 2^63 bytes on some file systems and threw
// std::bad_alloc); writing never touches a user's <path>.tmp (the temporary file is this call's
// own) and leaves no temporary file behind.
TEST(SafetensorsBadInput, DirectoriesAndTemporaryFiles) {
  EXPECT_TRUE(ThrowsError([&] { read_safetensors(::testing::TempDir()); }, ErrorCode::kIoError,
                          "not a regular file"));
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_st_tmp.safetensors";
  {
    std::ofstream user(path + ".tmp");
    user << "the user's file";
  }
  write_safetensors(path, sample_dict(6));
  std::ifstream user(path + ".tmp");
  std::string text;
  std::getline(user, text);
  EXPECT_EQ(text, "the user's file");
  EXPECT_EQ(read_safetensors(path).size(), sample_dict(6).size());
  int leftovers = 0;  // no <path>.tmp.<pid>.<n> stays
  if (DIR* dir = ::opendir(::testing::TempDir().c_str())) {
    const std::string prefix = path.substr(path.rfind('/') + 1) + ".tmp.";
    while (const dirent* e = ::readdir(dir))
      leftovers += std::string(e->d_name).rfind(prefix, 0) == 0;
    ::closedir(dir);
  }
  EXPECT_EQ(leftovers, 0);
  std::remove((path + ".tmp").c_str());
  std::remove(path.c_str());
}

TEST(SafetensorsBadInput, FailedWriteLeavesTheOldFile) {
  const std::string path =
      testdata::unique_temp_prefix(::testing::TempDir()) + "pilekit_st_keep.safetensors";
  const TensorDict d = sample_dict(5);
  write_safetensors(path, d);
  TensorDict bad = d;
  bad["bad"].shape = {3};  // 0 values for 3 elements
  EXPECT_TRUE(
      ThrowsError([&] { write_safetensors(path, bad); }, ErrorCode::kShapeMismatch, "'bad'"));
  EXPECT_EQ(read_safetensors(path).at("a.weight").data, d.at("a.weight").data);
  std::remove(path.c_str());
}

}  // namespace
}  // namespace pilekit

namespace pilekit {

// Found while writing tests/fuzz/fuzz_network_args: Tensor(shape) with a negative dimension
// threw std::length_error (a vector of 2^64 - 1 floats), and a shape whose product overflows
// ([2^32, 2^32] wraps to 0 elements) passed the layers' checks with empty data.
TEST(TensorBadInput, NegativeAndOverflowingShapes) {
  using pilekit::testdata::ThrowsError;
  EXPECT_TRUE(ThrowsError([] { Tensor t({-1}); }, ErrorCode::kInvalidArgument, "negative"));
  EXPECT_TRUE(ThrowsError([] { Tensor t({2, -3}, {}); }, ErrorCode::kInvalidArgument, "[2, -3]"));
  EXPECT_TRUE(ThrowsError([] { Tensor t({65536, 65536}); }, ErrorCode::kResourceLimit, "2^31"));
  const std::int64_t big = std::int64_t{1} << 32;
  EXPECT_TRUE(ThrowsError([&] { Tensor t({big, big}, {}); }, ErrorCode::kResourceLimit, "2^31"));
  EXPECT_EQ(Tensor({0, big}).numel(), 0);  // empty: nothing to allocate
  // a zero after an overflowing product: empty too (numel saturated here and the constructor
  // asked for 2^63 floats: std::length_error, found by fuzz_network_args)
  const Tensor late_zero({big, big, 0});
  EXPECT_EQ(late_zero.numel(), 0);
  EXPECT_TRUE(late_zero.data.empty());
  EXPECT_EQ(Tensor({big, big, 0}, {}).numel(), 0);
  Tensor wrapped;
  wrapped.shape = {big, big};  // the public fields, set by hand
  EXPECT_EQ(wrapped.numel(), std::numeric_limits<std::int64_t>::max());
  // both wrapped to "0 elements" and matched their empty data, so linear went on to a
  // 2^32 x 2^32 product; now the size check refuses x
  EXPECT_TRUE(ThrowsError([&] { nn::linear(wrapped, wrapped, Tensor()); },
                          ErrorCode::kShapeMismatch, "linear: x"));
}

}  // namespace pilekit
