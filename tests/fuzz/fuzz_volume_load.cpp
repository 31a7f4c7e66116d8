// Fuzz target: bytes -> TsdfVolume::load_from_memory, then mesh, ray cast and save of whatever
// loads. The first input byte picks the mode: odd = the rest is a file body and the target
// appends its correct CRC-32 (so mutations reach the header and payload checks behind the
// checksum); even = the rest is fed as is (checksum, truncation, magic). Any outcome other than a
// volume or a pilekit::Error (a crash, a sanitizer report, another exception) is a finding.
#include <unistd.h>

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <string>
#include <vector>

#include "pilekit/pilekit.hpp"
#include "support/file_bytes.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 1 || size > 1 << 16) return 0;
  const std::vector<unsigned char> bytes = pilekit::testdata::fuzz_file_bytes(data, size);
  try {
    // a 64 MiB cap keeps huge dense headers from allocating
    pilekit::TsdfVolume v = pilekit::TsdfVolume::load_from_memory(
        bytes.data(), bytes.size(), pilekit::Device::cpu(), std::size_t{64} << 20);
    const pilekit::TsdfMesh m = v.extract_mesh();
    (void)m;
    pilekit::Transform T = pilekit::Transform::Identity();
    T.translation() = v.config().origin;
    // a short range in voxels keeps tiny-voxel files from marching for seconds
    const double range = std::min(2.0, 200 * v.config().voxel_size);
    v.raycast(pilekit::CameraIntrinsics{20, 20, 8, 6}, T, 12, 16, 0.0, range);
    static const std::string path =
        "/tmp/fuzz_volume_load_" + std::to_string(::getpid()) + ".pktsdf";
    v.save(path);
    pilekit::TsdfVolume::load(path);
    std::remove(path.c_str());
  } catch (const pilekit::Error&) {
  }
  return 0;
}
