// PNG output of rendered views: colour, depth (uint16 mm) and instance masks (one colour each).
#pragma once

#include <string>

#include "examples/sim/renderer.hpp"

namespace pilekit_sim {

/// Writes <prefix>_color.png, <prefix>_depth.png (uint16 mm) and <prefix>_mask.png. Throws
/// std::runtime_error naming the file that cannot be written.
void write_rgbd_pngs(const RgbdFrame& f, const std::string& prefix);

}  // namespace pilekit_sim
