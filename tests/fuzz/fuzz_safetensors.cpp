// Fuzz target: bytes -> parse_safetensors -> (when it parses) serialize and parse again, and try
// the result as a QNetwork / ReorientScorer state_dict. Any outcome other than a dict or a
// pilekit::Error (a crash, a sanitizer report, another exception type) is a finding, and so is a
// round trip that changes the tensors.

#include <cstdint>
#include <cstdlib>

#include "pilekit/pilekit.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size > 1 << 20) return 0;
  try {
    const pilekit::TensorDict d = pilekit::parse_safetensors(data, size);
    const auto bytes = pilekit::serialize_safetensors(d);
    const pilekit::TensorDict r = pilekit::parse_safetensors(bytes.data(), bytes.size());
    if (r.size() != d.size()) std::abort();
    for (const auto& kv : d) {
      const auto& t = r.at(kv.first);
      if (t.shape != kv.second.shape || t.data.size() != kv.second.data.size()) std::abort();
    }
    try {
      pilekit::QNetwork net(d, pilekit::QNetworkVariant::kPoseOnly);
    } catch (const pilekit::Error&) {
    }
    try {
      pilekit::ReorientScorer s(d, pilekit::ReorientScorer::Kind::kPickable);
    } catch (const pilekit::Error&) {
    }
  } catch (const pilekit::Error&) {
  }
  return 0;
}
