#pragma once
// Whole files as bytes, and edits of the library's checked file formats with the trailing CRC-32
// rewritten (so that an edit reaches the checks behind the checksum); shared by the file tests
// and the loader fuzzers. The CRC-32 here is written out bit by bit, independently of the
// library's table-driven one.

#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

namespace pilekit {
namespace testdata {

inline std::uint32_t crc32_bitwise(const unsigned char* p, std::size_t n) {
  std::uint32_t c = 0xFFFFFFFFu;
  for (std::size_t i = 0; i < n; ++i) {
    c ^= p[i];
    for (int k = 0; k < 8; ++k) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
  }
  return c ^ 0xFFFFFFFFu;
}

/// dir/<pid>_name: a temporary file name of this process's own (the sanitizer and normal test
/// binaries may run at the same time, e.g. under make -j).
inline std::string unique_temp_path(const std::string& dir, const std::string& name) {
  return dir + "/" + std::to_string(::getpid()) + "_" + name;
}

/// dir/<pid>_: the prefix of unique_temp_path(dir, name).
inline std::string unique_temp_prefix(const std::string& dir) { return unique_temp_path(dir, ""); }

/// The bytes of the file at `path` (empty when it cannot be read).
inline std::vector<unsigned char> read_file_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::vector<unsigned char>((std::istreambuf_iterator<char>(in)),
                                    std::istreambuf_iterator<char>());
}

/// `b` with its last 4 bytes replaced by the CRC-32 of the bytes before them.
inline std::vector<unsigned char> with_crc(std::vector<unsigned char> b) {
  if (b.size() < 4) return b;
  const std::uint32_t c = crc32_bitwise(b.data(), b.size() - 4);
  std::memcpy(b.data() + b.size() - 4, &c, 4);
  return b;
}

/// `b` with the value v written at byte `at`, the trailing CRC-32 recomputed.
template <typename T>
std::vector<unsigned char> with_value(std::vector<unsigned char> b, std::size_t at, T v) {
  std::memcpy(b.data() + at, &v, sizeof(T));
  return with_crc(std::move(b));
}

/// The loader fuzzers' input: byte 0 odd = the rest is a file body and its CRC-32 is appended
/// (mutations then reach the checks behind the checksum); even = the rest as it is.
inline std::vector<unsigned char> fuzz_file_bytes(const std::uint8_t* data, std::size_t size) {
  std::vector<unsigned char> bytes(data + 1, data + size);
  if (data[0] & 1) {
    const std::uint32_t c = crc32_bitwise(bytes.data(), bytes.size());
    for (int k = 0; k < 4; ++k) bytes.push_back(static_cast<unsigned char>(c >> (8 * k)));
  }
  return bytes;
}

}  // namespace testdata
}  // namespace pilekit
