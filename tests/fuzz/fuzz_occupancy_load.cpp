// Fuzz target: bytes -> OccupancyMap::load_from_memory, then queries, an update and a save and
// load of whatever loads; bytes that start with the instance map magic go to
// InstanceMap::load_from_memory instead (then a save and load). The first input byte picks the
// mode: odd = the rest is a file body and the target appends its correct CRC-32 (so mutations reach
// the header and payload checks behind the checksum); even = the rest is fed as is (checksum,
// truncation, magic). Any outcome other than a map or a pilekit::Error (a crash, a sanitizer
// report, another exception) is a finding.
#include <unistd.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <memory>
#include <string>
#include <vector>

#include "pilekit/pilekit.hpp"
#include "support/file_bytes.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 1 || size > 1 << 16) return 0;
  const std::vector<unsigned char> bytes = pilekit::testdata::fuzz_file_bytes(data, size);
  try {
    if (bytes.size() >= 6 && std::memcmp(bytes.data(), "PKINSM", 6) == 0) {
      // an instance map file: its grids go through the occupancy loader, then its own checks;
      // the same bytes through a file too (load reads it grid by grid, its checksum last): the
      // two readers must accept and refuse the same inputs
      static const std::string ipath =
          "/tmp/fuzz_occupancy_load_" + std::to_string(::getpid()) + ".pkins";
      {
        std::ofstream f(ipath, std::ios::binary);
        f.write(reinterpret_cast<const char*>(bytes.data()),
                static_cast<std::streamsize>(bytes.size()));
      }
      const std::uint64_t caps[2] = {std::uint64_t{64} << 20, std::uint64_t{16} << 20};
      bool from_file = true;
      try {
        pilekit::InstanceMap::load(ipath, pilekit::Device::cpu(), caps[0], caps[1]);
      } catch (const pilekit::Error&) {
        from_file = false;
      }
      std::remove(ipath.c_str());
      std::unique_ptr<pilekit::InstanceMap> im;
      try {
        im = std::make_unique<pilekit::InstanceMap>(pilekit::InstanceMap::load_from_memory(
            bytes.data(), bytes.size(), pilekit::Device::cpu(), caps[0], caps[1]));
      } catch (const pilekit::Error&) {
      }
      if (from_file != (im != nullptr)) std::abort();
      if (!im) return 0;
      for (int id = 0; id < im->instance_count(); ++id) (void)im->instance(id).observed_voxels();
      im->save(ipath);
      pilekit::InstanceMap::load(ipath);
      std::remove(ipath.c_str());
      return 0;
    }
    // a 64 MiB cap keeps huge dense headers from allocating
    pilekit::OccupancyMap m = pilekit::OccupancyMap::load_from_memory(
        bytes.data(), bytes.size(), pilekit::Device::cpu(), std::uint64_t{64} << 20);
    const std::vector<pilekit::OccupancyVoxel> v = m.observed_voxels();
    for (std::size_t i = 0; i < v.size() && i < 64; ++i) (void)m.state_at(v[i].key);
    (void)m.count(pilekit::VoxelState::kOccupied);
    // one short ray from the map's origin, a few voxels long
    const Eigen::Vector3d o = m.config().origin;
    const double s = m.config().voxel_size;
    const float pt[3] = {static_cast<float>(o[0] + 3.5 * s), static_cast<float>(o[1] + 2.5 * s),
                         static_cast<float>(o[2] + 4.5 * s)};
    m.insert_points(pilekit::points_view(pt, 1), o + Eigen::Vector3d::Constant(0.5 * s));
    static const std::string path =
        "/tmp/fuzz_occupancy_load_" + std::to_string(::getpid()) + ".pkocc";
    m.save(path);
    pilekit::OccupancyMap::load(path);
    std::remove(path.c_str());
  } catch (const pilekit::Error&) {
  }
  return 0;
}
