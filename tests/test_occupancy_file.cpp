// OccupancyMap::save / load: the same voxels bit for bit (dense and block-sparse), later updates
// equal to the saved map's, the configuration restored, and every kind of bad file refused with
// a clear error (truncated, corrupted, foreign, inconsistent header, blocks out of order or
// outside the map, log-odds outside the clamps, over the cap, not a regular file).

#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <vector>

#include "pilekit/occupancy.hpp"
#include "pilekit/tsdf.hpp"
#include "support/data.hpp"
#include "support/expect_error.hpp"
#include "support/file_bytes.hpp"

using namespace pilekit;
using testdata::ThrowsError;

namespace {

OccupancyMapConfig map_config(OccupancyStorage storage) {
  OccupancyMapConfig c;
  c.voxel_size = 0.01;
  c.origin = Eigen::Vector3d(-0.3, -0.25, -0.06);
  c.storage = storage;
  c.dense_dims = Eigen::Vector3i(60, 52, 45);  // rounded up to 64 x 56 x 48
  c.model.prob_hit = 0.75;                     // not the defaults: the file must carry them
  c.model.clamp_max = 0.95;
  c.model.occupied_threshold = 0.55;
  return c;
}

testdata::SyntheticScene view(unsigned seed, const Eigen::Vector3d& eye) {
  testdata::SyntheticScene s = testdata::make_synthetic_scene(seed, 120, 160);
  s.T_W_C = testdata::look_at(eye, Eigen::Vector3d(0, 0, 0));
  testdata::render_scene(s);
  return s;
}

void insert(OccupancyMap& m, const testdata::SyntheticScene& s, bool projective = false) {
  OccupancyUpdateOptions o;
  if (projective) o.mode = OccupancyUpdateMode::kProjective;
  m.insert_depth(DepthImage(s.depth_f32()), s.K, s.T_W_C, o);
}

::testing::AssertionResult SameVoxels(const OccupancyMap& a, const OccupancyMap& b) {
  const std::vector<OccupancyVoxel> x = a.observed_voxels(), y = b.observed_voxels();
  if (x.size() != y.size())
    return ::testing::AssertionFailure() << x.size() << " observed voxels vs " << y.size();
  for (std::size_t i = 0; i < x.size(); ++i)
    if (x[i].key != y[i].key || std::memcmp(&x[i].log_odds, &y[i].log_odds, 4) != 0)
      return ::testing::AssertionFailure()
             << "voxel " << i << " (" << x[i].key.transpose() << ") = " << x[i].log_odds << " vs ("
             << y[i].key.transpose() << ") = " << y[i].log_odds;
  return ::testing::AssertionSuccess();
}

using testdata::read_file_bytes;
using testdata::with_value;

OccupancyMap load(const std::vector<unsigned char>& b) {
  return OccupancyMap::load_from_memory(b.data(), b.size());
}

constexpr std::size_t kHeader = 128, kBlock = 16 + 512 * 4;

}  // namespace

TEST(OccupancyFile, RoundTripKeepsEveryVoxelAndLaterUpdatesAgree) {
  const Eigen::Vector3d eyes[3] = {{0.05, -0.12, 0.75}, {0.6, 0.3, 0.5}, {-0.5, -0.4, 0.6}};
  for (const OccupancyStorage storage :
       {OccupancyStorage::kDense, OccupancyStorage::kBlockSparse}) {
    const std::string what = storage == OccupancyStorage::kDense ? "dense" : "sparse";
    const OccupancyMapConfig c = map_config(storage);
    OccupancyMap m(c);
    insert(m, view(1, eyes[0]));
    insert(m, view(2, eyes[1]), /*projective=*/true);
    const std::string path =
        testdata::unique_temp_path(::testing::TempDir(), "pk_occ_roundtrip_") + what + ".pkocc";
    m.save(path);
    OccupancyMap back = OccupancyMap::load(path);
    EXPECT_GT(m.observed_voxels().size(), 10000u) << what;
    EXPECT_TRUE(SameVoxels(back, m)) << what;
    const OccupancyMapConfig& b = back.config();
    EXPECT_EQ(b.storage, c.storage) << what;
    EXPECT_EQ(b.voxel_size, c.voxel_size) << what;
    EXPECT_EQ(b.origin, c.origin) << what;
    EXPECT_EQ(b.dense_dims, c.dense_dims) << what;
    EXPECT_EQ(b.model.prob_hit, c.model.prob_hit) << what;
    EXPECT_EQ(b.model.prob_miss, c.model.prob_miss) << what;
    EXPECT_EQ(b.model.clamp_min, c.model.clamp_min) << what;
    EXPECT_EQ(b.model.clamp_max, c.model.clamp_max) << what;
    EXPECT_EQ(b.model.occupied_threshold, c.model.occupied_threshold) << what;
    EXPECT_EQ(back.log_odds_max(), m.log_odds_max()) << what;
    for (const VoxelState st : {VoxelState::kOccupied, VoxelState::kFree})
      EXPECT_EQ(back.count(st), m.count(st)) << what;
    // A sparse map's blocks come back all, also those without an observed voxel (the projective
    // mode updates every allocated block in view).
    EXPECT_EQ(back.block_count(), m.block_count()) << what;
    // The loaded map goes on as the saved one (a sparse one with its blocks in another storage
    // order), in both update modes.
    insert(m, view(3, eyes[2]));
    insert(back, view(3, eyes[2]));
    insert(m, view(4, eyes[0]), true);
    insert(back, view(4, eyes[0]), true);
    EXPECT_TRUE(SameVoxels(back, m)) << what << " after more updates";
    // Saving the loaded map gives the same bytes as saving the saved one (after the same
    // updates, the sparse blocks sorted by coordinates).
    const std::string path2 = path + ".2";
    m.save(path);
    back.save(path2);
    EXPECT_EQ(read_file_bytes(path), read_file_bytes(path2)) << what;
    std::remove(path.c_str());
    std::remove(path2.c_str());
  }
}

TEST(OccupancyFile, EmptyMapsRoundTrip) {
  for (const OccupancyStorage storage :
       {OccupancyStorage::kDense, OccupancyStorage::kBlockSparse}) {
    const std::string path = testdata::unique_temp_path(::testing::TempDir(), "pk_occ_empty.pkocc");
    OccupancyMap(map_config(storage)).save(path);
    EXPECT_EQ(read_file_bytes(path).size(), kHeader + 4);
    OccupancyMap back = OccupancyMap::load(path);
    EXPECT_EQ(back.observed_voxels().size(), 0u);
    EXPECT_EQ(back.config().storage, storage);
    std::remove(path.c_str());
  }
}

TEST(OccupancyFile, BadFilesAreRefused) {
  OccupancyMap m(map_config(OccupancyStorage::kBlockSparse));
  insert(m, view(1, Eigen::Vector3d(0.05, -0.12, 0.75)));
  const std::string path = testdata::unique_temp_path(::testing::TempDir(), "pk_occ_bad.pkocc");
  m.save(path);
  const std::vector<unsigned char> bytes = read_file_bytes(path);
  const std::size_t nblocks = (bytes.size() - kHeader - 4) / kBlock;
  ASSERT_GE(nblocks, 2u);
  ASSERT_EQ(bytes.size(), kHeader + nblocks * kBlock + 4);
  // the untouched bytes load; the test's CRC is the file's
  EXPECT_TRUE(SameVoxels(load(bytes), m));
  ASSERT_EQ(with_value<std::uint32_t>(bytes, 8, 1), bytes) << "version word or checksum moved";
  const auto parse = [](const std::vector<unsigned char>& b, const char* needle) {
    return ThrowsError([&] { load(b); }, ErrorCode::kParseError, needle);
  };
  // truncated, a flipped payload byte, another file kind, too short, another version
  EXPECT_TRUE(parse(std::vector<unsigned char>(bytes.begin(), bytes.end() - 100), "checksum"));
  std::vector<unsigned char> flip = bytes;
  flip[flip.size() / 2] ^= 0x10;
  EXPECT_TRUE(parse(flip, "checksum"));
  std::vector<unsigned char> foreign = bytes;
  foreign[0] = 'X';
  EXPECT_TRUE(parse(foreign, "magic"));
  EXPECT_TRUE(parse(std::vector<unsigned char>(bytes.begin(), bytes.begin() + 20), "short"));
  EXPECT_TRUE(parse(with_value<std::uint32_t>(bytes, 8, 2), "version 2"));
  // header fields that no map has: storage 2, flags, voxel size 0, a clamp above 1, padding
  EXPECT_TRUE(parse(with_value<std::uint32_t>(bytes, 16, 2), "storage"));
  EXPECT_TRUE(parse(with_value<std::uint32_t>(bytes, 20, 1), "flags"));
  EXPECT_TRUE(parse(with_value<double>(bytes, 24, 0.0), "voxel_size"));
  EXPECT_TRUE(parse(with_value<double>(bytes, 80, 1.5), "clamp_max"));
  EXPECT_TRUE(parse(with_value<std::uint32_t>(bytes, 124, 7), "padding"));
  // a block count the payload does not hold
  EXPECT_TRUE(parse(with_value<std::uint64_t>(bytes, 112, nblocks + 1), "block count"));
  // blocks out of order (the second block's coordinates set to the first's), outside the key
  // range, non-zero block padding
  std::vector<unsigned char> dup = bytes;
  std::memcpy(dup.data() + kHeader + kBlock, dup.data() + kHeader, 12);
  EXPECT_TRUE(parse(with_value<std::uint8_t>(dup, 0, 'P'), "increasing"));
  // the key range's blocks are [-2^17, 2^17) (keys |i| < 2^20)
  EXPECT_TRUE(parse(with_value<std::int32_t>(bytes, kHeader, 1 << 17), "key range"));
  EXPECT_TRUE(parse(with_value<std::int32_t>(bytes, kHeader, -(1 << 17) - 1), "key range"));
  EXPECT_EQ(load(with_value<std::int32_t>(bytes, kHeader, -(1 << 17))).block_count(),
            static_cast<std::int64_t>(nblocks));
  EXPECT_TRUE(parse(with_value<std::uint32_t>(bytes, kHeader + 12, 1), "block padding"));
  // log-odds beyond the clamps, and infinity
  EXPECT_TRUE(parse(with_value<float>(bytes, kHeader + 16, 3.0f), "clamps"));  // lmax = 2.944
  EXPECT_TRUE(parse(with_value<float>(bytes, kHeader + 16, -1e30f), "clamps"));
  // any NaN is unknown: the first block's first voxel set to a NaN of other bits
  std::int32_t bc[3];
  std::memcpy(bc, bytes.data() + kHeader, 12);
  const Eigen::Vector3i k0(bc[0] * 8, bc[1] * 8, bc[2] * 8);
  const OccupancyMap nan_map = load(with_value<float>(bytes, kHeader + 16, std::nanf("7")));
  EXPECT_TRUE(std::isnan(nan_map.log_odds_at(k0)));
  EXPECT_EQ(nan_map.state_at(k0), VoxelState::kUnknown);
  // ... stored as the one quiet NaN of unknown voxels: saved again, the voxel's bytes are those
  // of a fresh map's unknown voxel, not the file's
  const std::string nan_path = path + ".nan";
  nan_map.save(nan_path);
  const std::vector<unsigned char> again = read_file_bytes(nan_path);
  std::remove(nan_path.c_str());
  const float quiet = std::numeric_limits<float>::quiet_NaN();
  ASSERT_GE(again.size(), kHeader + 20);
  EXPECT_EQ(std::memcmp(again.data() + kHeader + 16, &quiet, 4), 0);
  // a TSDF volume file is not an occupancy map, nor the other way round
  TsdfConfig tc;
  tc.voxel_size = 0.01;
  const std::string tsdf_path =
      testdata::unique_temp_path(::testing::TempDir(), "pk_occ_bad.pktsdf");
  TsdfVolume(tc).save(tsdf_path);
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap::load(tsdf_path); }, ErrorCode::kParseError,
                          "not a pilekit occupancy map file"));
  EXPECT_TRUE(ThrowsError([&] { TsdfVolume::load(path); }, ErrorCode::kParseError, "magic"));
  std::remove(tsdf_path.c_str());
  // a null pointer with bytes, a missing file, a directory
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap::load_from_memory(nullptr, 10); },
                          ErrorCode::kNullPointer, "data"));
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap::load(path + ".missing"); }, ErrorCode::kIoError,
                          "cannot open"));
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap::load(::testing::TempDir()); }, ErrorCode::kIoError,
                          "regular file"));
  std::remove(path.c_str());
}

TEST(OccupancyFile, DenseBlocksMustLieInTheBox) {
  OccupancyMap m(map_config(OccupancyStorage::kDense));
  insert(m, view(1, Eigen::Vector3d(0.05, -0.12, 0.75)));
  const std::string path =
      testdata::unique_temp_path(::testing::TempDir(), "pk_occ_dense_box.pkocc");
  m.save(path);
  const std::vector<unsigned char> bytes = read_file_bytes(path);
  std::remove(path.c_str());
  // block x = 8 is the first past the 64-voxel box; -1 the first before it
  for (const std::int32_t bx : {8, -1})
    EXPECT_TRUE(ThrowsError([&] { load(with_value<std::int32_t>(bytes, kHeader, bx)); },
                            ErrorCode::kParseError, "dense box"));
  EXPECT_TRUE(SameVoxels(load(bytes), m));
}

TEST(OccupancyFile, LoadHonoursTheCapAndSaveErrorsWriteNothing) {
  OccupancyMap m(map_config(OccupancyStorage::kBlockSparse));
  insert(m, view(1, Eigen::Vector3d(0.05, -0.12, 0.75)));
  const std::string path = testdata::unique_temp_path(::testing::TempDir(), "pk_occ_cap.pkocc");
  m.save(path);
  const std::uint64_t size = read_file_bytes(path).size();
  const std::uint64_t blocks = (size - kHeader - 4) / kBlock;
  // a cap that holds the file's bytes but not its blocks' memory (2,244 bytes a block and the
  // table's 12 KiB)
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap::load(path, Device::cpu(), size); },
                          ErrorCode::kResourceLimit, "the map in the file has"));
  // a file longer than any map within the cap can need: refused before it is read
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap::load(path, Device::cpu(), size / 2); },
                          ErrorCode::kResourceLimit, "can need"));
  // a cap below one block of a sparse map
  EXPECT_TRUE(ThrowsError(
      [&] {
        const std::vector<unsigned char> b = read_file_bytes(path);
        OccupancyMap::load_from_memory(b.data(), b.size(), Device::cpu(), 1000);
      },
      ErrorCode::kInvalidArgument, "memory_cap_bytes"));
  const std::uint64_t enough = 12 * 1024 + blocks * 2244;
  OccupancyMap back = OccupancyMap::load(path, Device::cpu(), enough);
  EXPECT_EQ(back.config().memory_cap_bytes, enough);
  EXPECT_LE(back.memory_bytes(), enough);
  EXPECT_TRUE(SameVoxels(back, m));
  // a dense box above the caller's cap
  OccupancyMap dense(map_config(OccupancyStorage::kDense));
  dense.save(path);
  EXPECT_TRUE(ThrowsError([&] { OccupancyMap::load(path, Device::cpu(), 200000); },
                          ErrorCode::kResourceLimit, "memory_cap_bytes"));
  // save: an empty path, a missing directory (nothing written, the old file kept)
  EXPECT_TRUE(ThrowsError([&] { m.save(""); }, ErrorCode::kInvalidArgument, "path"));
  EXPECT_TRUE(ThrowsError([&] { m.save("/nonexistent-dir/x.pkocc"); }, ErrorCode::kIoError,
                          "/nonexistent-dir/x.pkocc"));
  EXPECT_EQ(OccupancyMap::load(path).config().storage, OccupancyStorage::kDense);
  std::remove(path.c_str());
}
