#pragma once
// Marching cubes on a grid of voxel centres. The case table is generated, not typed in: each cube
// edge with a sign change carries a vertex; on each face the vertices are joined so that every
// inside corner (tsdf < 0) is cut off on its own (the rule depends only on the face's corners, so
// neighbouring cubes agree and the mesh is watertight); the joined segments form closed loops,
// each fanned into triangles oriented so the normal points to the outside (tsdf >= 0).
// Corner k of a cube is at offset (k & 1, (k >> 1) & 1, (k >> 2) & 1); edge e runs along axis
// e / 4 from corner mc_edge_corner(e, 0) to mc_edge_corner(e, 1).
#include <cstdint>

#include "kernels/pk_hd.hpp"

namespace pilekit {
namespace kernels {

constexpr int kMcMaxIndices = 30;  ///< at most 10 triangles per cube with this rule

/// Case table: tri[c][...] lists edge ids, 3 per triangle, terminated by -1.
struct McTable {
  std::int8_t tri[256][kMcMaxIndices + 1];
};

/// The lower corner of edge e (end 0) or the upper one (end 1).
PK_HD int mc_edge_corner(int e, int end) {
  const int axis = e >> 2, j = e & 3;
  // the j-th corner (0..3) whose `axis` bit is clear
  const int lo = j & ((1 << axis) - 1);
  const int hi = (j >> axis) << (axis + 1);
  const int a = lo | hi;
  return end ? (a | (1 << axis)) : a;
}

/// Fills the table (host code, run once).
inline void mc_build_table(McTable* t) {
  auto edge_of = [](int a, int b) {
    const int lo = a < b ? a : b, hi = a < b ? b : a;
    const int axis = (hi ^ lo) == 1 ? 0 : (hi ^ lo) == 2 ? 1 : 2;
    for (int e = axis * 4; e < axis * 4 + 4; ++e)
      if (mc_edge_corner(e, 0) == lo) return e;
    return -1;
  };
  for (int c = 0; c < 256; ++c) {
    auto inside = [c](int k) { return (c >> k) & 1; };
    int nb[12][2];
    int deg[12] = {0};
    for (int ax = 0; ax < 3; ++ax) {
      const int p = (ax + 1) % 3, q = (ax + 2) % 3;
      for (int side = 0; side < 2; ++side) {
        int cs[4];
        const int pq[4][2] = {{0, 0}, {1, 0}, {1, 1}, {0, 1}};
        for (int j = 0; j < 4; ++j) cs[j] = (side << ax) | (pq[j][0] << p) | (pq[j][1] << q);
        int es[4];
        int active = 0;
        for (int j = 0; j < 4; ++j) {
          es[j] = edge_of(cs[j], cs[(j + 1) & 3]);
          active += inside(cs[j]) != inside(cs[(j + 1) & 3]);
        }
        auto join = [&](int e0, int e1) {
          nb[e0][deg[e0]++] = e1;
          nb[e1][deg[e1]++] = e0;
        };
        auto act = [&](int j) { return inside(cs[j]) != inside(cs[(j + 1) & 3]); };
        if (active == 2) {
          int a = -1, b = -1;
          for (int j = 0; j < 4; ++j)
            if (act(j)) (a < 0 ? a : b) = es[j];
          join(a, b);
        } else if (active == 4) {
          for (int j = 0; j < 4; ++j)
            if (inside(cs[j])) join(es[(j + 3) & 3], es[j]);
        }
      }
    }
    int n = 0;
    bool seen[12] = {false};
    for (int e0 = 0; e0 < 12; ++e0) {
      if (deg[e0] == 0 || seen[e0]) continue;
      int loop[12];
      int len = 0, prev = -1, cur = e0;
      do {
        seen[cur] = true;
        loop[len++] = cur;
        const int next = nb[cur][0] != prev ? nb[cur][0] : nb[cur][1];
        prev = cur;
        cur = next;
      } while (cur != e0 && len < 12);
      // orientation: Newell normal of the loop through edge midpoints vs inside -> outside
      float mid[12][3];
      float g[3] = {0, 0, 0};
      for (int i = 0; i < len; ++i) {
        const int a = mc_edge_corner(loop[i], 0), b = mc_edge_corner(loop[i], 1);
        for (int d = 0; d < 3; ++d) {
          const float pa = static_cast<float>((a >> d) & 1), pb = static_cast<float>((b >> d) & 1);
          mid[i][d] = 0.5f * (pa + pb);
          g[d] += inside(a) ? pb - pa : pa - pb;
        }
      }
      float nrm[3] = {0, 0, 0};
      for (int i = 0; i < len; ++i) {
        const float* u = mid[i];
        const float* v = mid[(i + 1) % len];
        nrm[0] += (u[1] - v[1]) * (u[2] + v[2]);
        nrm[1] += (u[2] - v[2]) * (u[0] + v[0]);
        nrm[2] += (u[0] - v[0]) * (u[1] + v[1]);
      }
      const bool flip = nrm[0] * g[0] + nrm[1] * g[1] + nrm[2] * g[2] < 0;
      for (int i = 1; i + 1 < len; ++i) {
        t->tri[c][n++] = static_cast<std::int8_t>(loop[0]);
        t->tri[c][n++] = static_cast<std::int8_t>(loop[flip ? i + 1 : i]);
        t->tri[c][n++] = static_cast<std::int8_t>(loop[flip ? i : i + 1]);
      }
    }
    t->tri[c][n] = -1;
  }
}

/// Position parameter of the zero crossing on an edge with end values f0, f1 of opposite sign.
PK_HD float mc_edge_t(float f0, float f1) {
  const float den = f0 - f1;
  return den != 0.0f ? f0 / den : 0.5f;
}

}  // namespace kernels
}  // namespace pilekit
