#pragma once
// Content digests for the bad-input matrix: an object's (or output buffer's) state before and
// after a refused call must hash the same. FNV-1a 64 over the raw bytes.

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

namespace pilekit {
namespace testdata {

class Digest {
 public:
  Digest& bytes(const void* p, std::size_t n) {
    const auto* b = static_cast<const unsigned char*>(p);
    for (std::size_t i = 0; i < n; ++i) h_ = (h_ ^ b[i]) * 1099511628211ull;
    return *this;
  }
  template <typename T>
  Digest& pod(const T& v) {
    return bytes(&v, sizeof(T));
  }
  template <typename T>
  Digest& vec(const std::vector<T>& v) {
    pod(v.size());
    return bytes(v.data(), v.size() * sizeof(T));
  }
  Digest& str(const std::string& s) {
    pod(s.size());
    return bytes(s.data(), s.size());
  }
  std::uint64_t value() const { return h_; }

 private:
  std::uint64_t h_ = 1469598103934665603ull;
};

}  // namespace testdata
}  // namespace pilekit
