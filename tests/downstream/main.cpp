// A user's program: builds a heightmap from a few world points through the installed pilekit.
#include <cstdio>
#include <pilekit/pilekit.hpp>
#include <vector>

int main() {
  std::vector<float> pts = {0.001f, 0.001f, 0.10f, 0.002f, 0.001f, 0.20f, -0.1f, -0.1f, 0.05f};
  pilekit::HeightmapSpec spec = pilekit::HeightmapSpec::reorientbot(0.0, 0.0);
  pilekit::Heightmap h =
      pilekit::make_heightmap(pilekit::points_view<const float>(pts.data(), 3), {}, spec);
  const float centre = h.at(64, 64);
  std::printf("pilekit %s, cuda built: %d, centre cell %.3f\n", PILEKIT_VERSION_STRING,
              pilekit::built_with_cuda(), centre);
  try {
    spec.cell_size = -1;
    pilekit::make_heightmap(pilekit::points_view<const float>(pts.data(), 3), {}, spec);
    return 2;
  } catch (const pilekit::Error& e) {
    std::printf("bad spec rejected: %s\n", e.what());
  }
  return centre == 0.20f ? 0 : 1;
}
