// Fuzz target: URDF text -> KinematicChain (urdfdom parsing, path search, limits) -> FK.
// Any outcome other than a chain or a pilekit::Error (a crash, a sanitizer report, another
// exception type) is a finding.

#include <cstdint>
#include <string>
#include <vector>

#include "pilekit/pilekit.hpp"

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size > 1 << 16) return 0;
  const std::string xml(reinterpret_cast<const char*>(data), size);
  // Link names to try: the first two name="..." values in the text, plus fixed guesses.
  std::vector<std::string> names;
  for (std::size_t p = xml.find("name=\""); p != std::string::npos && names.size() < 4;
       p = xml.find("name=\"", p + 1)) {
    const std::size_t e = xml.find('"', p + 6);
    if (e == std::string::npos) break;
    names.push_back(xml.substr(p + 6, e - p - 6));
  }
  names.push_back("base");
  names.push_back("tip");
  for (std::size_t i = 0; i + 1 < names.size(); ++i) {
    try {
      const pilekit::KinematicChain c =
          pilekit::KinematicChain::from_urdf_string(xml, names[i], names[i + 1]);
      c.fk(c.mid_limits());
      c.jacobian(c.lower());
    } catch (const pilekit::Error&) {
    }
  }
  return 0;
}
