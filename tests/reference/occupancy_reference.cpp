#include "reference/occupancy_reference.hpp"

#include <cmath>
#include <set>

namespace pilekit {
namespace reference {

namespace {
int ifloor(float x) { return static_cast<int>(std::floor(x)); }
float upd(float l, float d, float lo, float hi) {
  float r = (std::isnan(l) ? 0.0f : l) + d;
  return std::min(std::max(r, lo), hi);
}
}  // namespace

RefOccupancy::RefOccupancy(const OccupancyMapConfig& c) {
  for (int a = 0; a < 3; ++a) origin[a] = static_cast<float>(c.origin[a]);
  voxel = static_cast<float>(c.voxel_size);
  auto lo = [](double p) { return static_cast<float>(std::log(p / (1 - p))); };
  hit = lo(c.model.prob_hit);
  miss = lo(c.model.prob_miss);
  lmin = lo(c.model.clamp_min);
  lmax = lo(c.model.clamp_max);
  occ = lo(c.model.occupied_threshold);
  if (c.storage == OccupancyStorage::kDense)
    for (int a = 0; a < 3; ++a) dims[a] = (c.dense_dims[a] + 7) / 8 * 8;
}

bool RefOccupancy::inside(const Key& k) const {
  if (dims[0] < 0) return true;
  for (int a = 0; a < 3; ++a)
    if (k[a] < 0 || k[a] >= dims[a]) return false;
  return true;
}

std::vector<Key> ray_voxels(const float q0[3], const float q1[3]) {
  std::vector<Key> out;
  Key k{ifloor(q0[0]), ifloor(q0[1]), ifloor(q0[2])};
  const Key e{ifloor(q1[0]), ifloor(q1[1]), ifloor(q1[2])};
  if (k == e) return out;
  out.push_back(k);
  int step[3];
  float tmax[3], tdelta[3];
  for (int a = 0; a < 3; ++a) {
    const float d = q1[a] - q0[a];
    step[a] = d > 0 ? 1 : (d < 0 ? -1 : 0);
    if (step[a] == 1) {
      tmax[a] = (static_cast<float>(k[a] + 1) - q0[a]) / d;
      tdelta[a] = 1.0f / d;
    } else if (step[a] == -1) {
      tmax[a] = (static_cast<float>(k[a]) - q0[a]) / d;
      tdelta[a] = -1.0f / d;
    } else {
      tmax[a] = tdelta[a] = 3.0e38f;
    }
  }
  const int limit = std::abs(e[0] - k[0]) + std::abs(e[1] - k[1]) + std::abs(e[2] - k[2]) + 3;
  for (int it = 0; it < limit; ++it) {
    const int dim = tmax[0] < tmax[1] ? (tmax[0] < tmax[2] ? 0 : 2) : (tmax[1] < tmax[2] ? 1 : 2);
    k[dim] += step[dim];
    tmax[dim] += tdelta[dim];
    if (k == e) break;
    if (std::min(std::min(tmax[0], tmax[1]), tmax[2]) > 1.0f) break;
    out.push_back(k);
  }
  return out;
}

void insert_points(RefOccupancy& m, const std::vector<float>& pts, const float origin[3],
                   float max_range, bool discretize) {
  const float inv = 1.0f / m.voxel;
  auto grid = [&](const float* p, float q[3]) {
    for (int a = 0; a < 3; ++a) {
      q[a] = (p[a] - m.origin[a]) * inv;
      if (!(std::fabs(q[a]) < static_cast<float>(1 << 20))) return false;
    }
    return true;
  };
  float o[3];
  if (!grid(origin, o)) return;
  std::vector<std::array<float, 3>> ends;
  std::set<Key> seen;
  for (std::size_t i = 0; 3 * i + 2 < pts.size(); ++i) {
    float q[3];
    if (!grid(&pts[3 * i], q)) continue;
    if (discretize) {
      const Key k{ifloor(q[0]), ifloor(q[1]), ifloor(q[2])};
      if (!seen.insert(k).second) continue;
      for (int a = 0; a < 3; ++a) q[a] = static_cast<float>(k[a]) + 0.5f;
    }
    ends.push_back({q[0], q[1], q[2]});
  }
  const float mr = max_range > 0 ? max_range * inv : -1.0f;
  std::set<Key> free_cells, occupied;
  for (const auto& p : ends) {
    float q1[3] = {p[0], p[1], p[2]};
    const float dx = p[0] - o[0], dy = p[1] - o[1], dz = p[2] - o[2];
    const float len2 = dx * dx + dy * dy + dz * dz;
    bool is_hit = true;
    if (mr > 0 && len2 > mr * mr) {
      const float f = mr / std::sqrt(len2);
      q1[0] = o[0] + dx * f;
      q1[1] = o[1] + dy * f;
      q1[2] = o[2] + dz * f;
      is_hit = false;
    }
    for (const Key& k : ray_voxels(o, q1)) free_cells.insert(k);
    if (is_hit) occupied.insert(Key{ifloor(q1[0]), ifloor(q1[1]), ifloor(q1[2])});
  }
  for (const Key& k : occupied) free_cells.erase(k);
  for (const Key& k : free_cells)
    if (m.inside(k)) {
      auto it = m.L.find(k);
      const float l = it == m.L.end() ? NAN : it->second;
      m.L[k] = upd(l, m.miss, m.lmin, m.lmax);
    }
  for (const Key& k : occupied)
    if (m.inside(k)) {
      auto it = m.L.find(k);
      const float l = it == m.L.end() ? NAN : it->second;
      m.L[k] = upd(l, m.hit, m.lmin, m.lmax);
    }
}

void insert_points_labelled(RefOccupancy& m, const std::vector<float>& pts,
                            const std::vector<std::uint8_t>& end_free, const float origin[3]) {
  const float inv = 1.0f / m.voxel;
  float o[3];
  for (int a = 0; a < 3; ++a) o[a] = (origin[a] - m.origin[a]) * inv;
  std::set<Key> free_cells, occupied;
  for (std::size_t i = 0; 3 * i + 2 < pts.size(); ++i) {
    float q[3];
    for (int a = 0; a < 3; ++a) q[a] = (pts[3 * i + a] - m.origin[a]) * inv;
    for (const Key& k : ray_voxels(o, q)) free_cells.insert(k);
    const Key e{ifloor(q[0]), ifloor(q[1]), ifloor(q[2])};
    if (end_free[i])
      free_cells.insert(e);
    else
      occupied.insert(e);
  }
  for (const Key& k : occupied) free_cells.erase(k);
  for (const Key& k : free_cells) {
    auto it = m.L.find(k);
    m.L[k] = upd(it == m.L.end() ? NAN : it->second, m.miss, m.lmin, m.lmax);
  }
  for (const Key& k : occupied) {
    auto it = m.L.find(k);
    m.L[k] = upd(it == m.L.end() ? NAN : it->second, m.hit, m.lmin, m.lmax);
  }
}

void insert_hits(RefOccupancy& m, const std::vector<float>& pts) {
  const float inv = 1.0f / m.voxel;
  std::set<Key> occupied;
  for (std::size_t i = 0; 3 * i + 2 < pts.size(); ++i)
    occupied.insert(Key{ifloor((pts[3 * i] - m.origin[0]) * inv),
                        ifloor((pts[3 * i + 1] - m.origin[1]) * inv),
                        ifloor((pts[3 * i + 2] - m.origin[2]) * inv)});
  for (const Key& k : occupied) {
    auto it = m.L.find(k);
    m.L[k] = upd(it == m.L.end() ? NAN : it->second, m.hit, m.lmin, m.lmax);
  }
}

std::vector<OccupancyVoxel> voxels_of(const RefOccupancy& m) {
  std::vector<OccupancyVoxel> out;
  for (const auto& kv : m.L)
    out.push_back({Eigen::Vector3i(kv.first[0], kv.first[1], kv.first[2]), kv.second});
  return out;
}

std::vector<std::uint8_t> render_mask(const RefOccupancy& m, const std::vector<float>& depth,
                                      int rows, int cols, const CameraIntrinsics& K,
                                      const Transform& T_W_C, int stride, float factor,
                                      float invalid_range) {
  std::vector<std::uint8_t> out(static_cast<std::size_t>(rows) * cols, 0);
  const float inv = 1.0f / m.voxel;
  float r[9], t[3], o[3];
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) r[3 * a + b] = static_cast<float>(T_W_C.linear()(a, b));
    t[a] = static_cast<float>(T_W_C.translation()(a));
    o[a] = (t[a] - m.origin[a]) * inv;
  }
  auto occupied = [&](const Key& k) {
    auto it = m.L.find(k);
    return it != m.L.end() && it->second > m.occ;
  };
  for (int v = 0; v < rows; v += stride)
    for (int u = 0; u < cols; u += stride) {
      const float d = depth[static_cast<std::size_t>(v) * cols + u];
      const float z = d > 0 ? d * factor : invalid_range;
      const float x = (float(u) - float(K.cx)) / float(K.fx),
                  y = (float(v) - float(K.cy)) / float(K.fy);
      float q[3];
      for (int a = 0; a < 3; ++a)
        q[a] = ((r[3 * a] * x + (r[3 * a + 1] * y + r[3 * a + 2])) * z + t[a] - m.origin[a]) * inv;
      bool hit = occupied(Key{ifloor(q[0]), ifloor(q[1]), ifloor(q[2])});
      for (const Key& k : ray_voxels(o, q)) hit = hit || occupied(k);
      if (hit) out[static_cast<std::size_t>(v) * cols + u] = 1;
    }
  return out;
}

void projective_update(RefOccupancy& m, const std::vector<float>& depth, int rows, int cols,
                       const CameraIntrinsics& K, const Transform& T_W_C, float band,
                       float max_range, const Key& lo, const Key& hi) {
  float R[3][3], t[3];
  for (int a = 0; a < 3; ++a) {
    for (int b = 0; b < 3; ++b) R[a][b] = static_cast<float>(T_W_C.linear()(b, a));  // R^T
  }
  const float tw[3] = {static_cast<float>(T_W_C.translation()(0)),
                       static_cast<float>(T_W_C.translation()(1)),
                       static_cast<float>(T_W_C.translation()(2))};
  for (int a = 0; a < 3; ++a) t[a] = -(R[a][0] * tw[0] + (R[a][1] * tw[1] + R[a][2] * tw[2]));
  const float fx = static_cast<float>(K.fx), fy = static_cast<float>(K.fy),
              cx = static_cast<float>(K.cx), cy = static_cast<float>(K.cy);
  for (int x = lo[0]; x <= hi[0]; ++x)
    for (int y = lo[1]; y <= hi[1]; ++y)
      for (int z = lo[2]; z <= hi[2]; ++z) {
        const Key k{x, y, z};
        if (!m.inside(k)) continue;
        const float c[3] = {m.origin[0] + (static_cast<float>(x) + 0.5f) * m.voxel,
                            m.origin[1] + (static_cast<float>(y) + 0.5f) * m.voxel,
                            m.origin[2] + (static_cast<float>(z) + 0.5f) * m.voxel};
        float p[3];
        for (int a = 0; a < 3; ++a)
          p[a] = (R[a][0] * c[0] + (R[a][1] * c[1] + R[a][2] * c[2])) + t[a];
        if (!(p[2] > 0)) continue;
        const float u = fx * p[0] / p[2] + cx, v = fy * p[1] / p[2] + cy;
        if (!(u > -0.5f && u < cols - 0.5f && v > -0.5f && v < rows - 0.5f)) continue;
        const int col = ifloor(u + 0.5f), row = ifloor(v + 0.5f);
        if (col < 0 || col >= cols || row < 0 || row >= rows) continue;
        const float d = depth[static_cast<std::size_t>(row) * cols + col];
        if (!(d > 0)) continue;
        int r = 0;
        const float dist = std::sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
        if (max_range > 0 && d * (dist / p[2]) > max_range)  // max_range along the ray
          r = dist < max_range ? 2 : 0;
        else if (p[2] < d - band)
          r = 2;
        else if (p[2] <= d + band)
          r = 1;
        if (r == 0) continue;
        auto it = m.L.find(k);
        const float l = it == m.L.end() ? NAN : it->second;
        m.L[k] = upd(l, r == 1 ? m.hit : m.miss, m.lmin, m.lmax);
      }
}

}  // namespace reference
}  // namespace pilekit
