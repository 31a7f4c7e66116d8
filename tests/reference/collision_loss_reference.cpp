#include "reference/collision_loss_reference.hpp"

#include <algorithm>
#include <cmath>
#include <random>

namespace pilekit {
namespace reference {

std::vector<CollisionObject> Scene::objects() const {
  std::vector<CollisionObject> o(N);
  for (int n = 0; n < N; ++n) {
    const auto k = static_cast<std::int64_t>(sdf[n].size());
    o[n].points = points_view(points[n].data(), k);
    o[n].sdf = array_view(sdf[n].data(), k);
    o[n].quaternion_xyzw = q[n];
    o[n].translation = t[n];
    o[n].grid = grids[n];
  }
  return o;
}

std::vector<FusedGrids> Scene::fused() const {
  std::vector<FusedGrids> f(N);
  for (int n = 0; n < N; ++n) {
    f[n].self = grid_view(self[n].data(), G, G, G);
    if (use_other) f[n].other = grid_view(other[n].data(), G, G, G);
    if (use_free) f[n].free = grid_view(free[n].data(), G, G, G);
  }
  return f;
}

std::vector<double> scene_poses(const Scene& s) {
  std::vector<double> p(7 * s.N);
  for (int n = 0; n < s.N; ++n) {
    for (int i = 0; i < 4; ++i) p[7 * n + i] = s.q[n][i];
    for (int i = 0; i < 3; ++i) p[7 * n + 4 + i] = s.t[n][i];
  }
  return p;
}

namespace {

template <typename T>
void rotation(const T* q, T R[9]) {
  // Independent form: R = (w^2 - v.v) I + 2 v v^T + 2 w [v]x, divided by |q|^2.
  const T x = q[0], y = q[1], z = q[2], w = q[3];
  const T n2 = x * x + y * y + z * z + w * w;
  const T d = w * w - (x * x + y * y + z * z);
  const T v[3] = {x, y, z};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) R[3 * i + j] = (i == j ? d : T(0)) + T(2) * v[i] * v[j];
  R[1] -= T(2) * w * z;
  R[2] += T(2) * w * y;
  R[3] += T(2) * w * z;
  R[5] -= T(2) * w * x;
  R[6] -= T(2) * w * y;
  R[7] += T(2) * w * x;
  for (int i = 0; i < 9; ++i) R[i] /= n2;
}

template <typename T>
std::vector<T> transform(const std::vector<float>& pts, const T* pose) {
  T R[9];
  rotation(pose, R);
  std::vector<T> w(pts.size());
  for (std::size_t i = 0; i < pts.size() / 3; ++i)
    for (int a = 0; a < 3; ++a)
      w[3 * i + a] = R[3 * a] * T(pts[3 * i]) + R[3 * a + 1] * T(pts[3 * i + 1]) +
                     R[3 * a + 2] * T(pts[3 * i + 2]) + pose[4 + a];
  return w;
}

}  // namespace

template <typename T>
void naive_voxelize(const std::vector<T>& world, const VoxelGridSpec& g, bool dense,
                    std::vector<T>& value, std::vector<int>& arg) {
  const int G = g.size;
  const int n = static_cast<int>(world.size() / 3);
  value.assign(static_cast<std::size_t>(G) * G * G, T(0));
  arg.assign(value.size(), -1);
  // Continuous index with voxel centres at integers; the window of a point is the voxels within
  // 1 (windowed) of its nearest centre, per axis. Dense: all voxels.
  std::vector<T> l(world.size());
  for (int q = 0; q < n; ++q)
    for (int a = 0; a < 3; ++a)
      l[3 * q + a] = (world[3 * q + a] - T(g.origin[a])) / T(g.pitch) - T(0.5);
  for (int i = 0; i < G; ++i)
    for (int j = 0; j < G; ++j)
      for (int k = 0; k < G; ++k) {
        const std::size_t v = (static_cast<std::size_t>(i) * G + j) * G + k;
        T best = T(4);
        int best_q = -1;
        for (int q = 0; q < n; ++q) {
          const int idx[3] = {i, j, k};
          bool in_window = true;
          T d2 = 0;
          for (int a = 0; a < 3; ++a) {
            const int c = static_cast<int>(std::floor(l[3 * q + a] + T(0.5)));
            if (!dense && std::abs(c - idx[a]) > 1) in_window = false;
            const T d = l[3 * q + a] - T(idx[a]);
            d2 += d * d;
          }
          if (!in_window) continue;
          if (d2 < best) best = d2, best_q = q;
        }
        arg[v] = best_q;
        if (best_q < 0) continue;
        const T d = std::sqrt(best);
        value[v] = dense ? std::min(std::max(T(2) - d, T(0)), T(1)) : T(1) - d / T(2);
      }
}

template <typename T>
T naive_collision_loss(const Scene& s, const std::vector<T>& poses,
                       const CollisionLossOptions& options) {
  const bool dense = options.variant == VoxelizeVariant::kDense;
  const int N = s.N;
  std::vector<std::vector<T>> world(N);
  for (int n = 0; n < N; ++n) world[n] = transform(s.points[n], &poses[7 * n]);
  std::vector<T> pn(N), pd(N), nn(N), nd(N);
  for (int m = 0; m < N; ++m) {
    // weights
    const auto& sd = s.sdf[m];
    T mx = 0;
    for (float v : sd) mx = std::max(mx, std::max(T(v) + T(options.sdf_offset), T(0)));
    std::vector<T> self_v;
    std::vector<int> self_a;
    naive_voxelize(world[m], s.grids[m], dense, self_v, self_a);
    std::vector<T> nontarget(self_v.size(), T(0));
    for (int n = 0; n < N; ++n) {
      if (n == m) continue;
      std::vector<T> v;
      std::vector<int> a;
      naive_voxelize(world[n], s.grids[m], dense, v, a);
      for (std::size_t k = 0; k < v.size(); ++k) nontarget[k] = std::max(nontarget[k], v[k]);
    }
    T a = 0, b = 0, c = 0, d = 0;
    for (std::size_t k = 0; k < self_v.size(); ++k) {
      T w_in = 0, w_surf = 0;
      if (self_a[k] >= 0) {
        const T val = T(sd[self_a[k]]) + T(options.sdf_offset);
        w_in = mx > 0 ? std::max(val, T(0)) / mx : T(0);
        w_surf = val >= 0 ? T(1) - w_in : T(0);
      }
      T impen = 0;
      if (s.use_other) impen = std::max(impen, T(s.other[m][k]));
      if (s.use_free) impen = std::max(impen, T(s.free[m][k]));
      const T noentry = std::max(nontarget[k], impen);
      const T inside = self_v[k] * w_in, surface = self_v[k] * w_surf;
      a += inside * noentry;
      b += inside;
      c += surface * T(s.self[m][k]);
      d += T(s.self[m][k]);
    }
    pn[m] = a, pd[m] = b, nn[m] = c, nd[m] = d;
  }
  T loss = 0;
  if (options.normalization == LossNormalization::kBatchSum) {
    T A = 0, B = 0, C = 0, D = 0;
    for (int m = 0; m < N; ++m) A += pn[m], B += pd[m], C += nn[m], D += nd[m];
    if (B > 0) loss += A / B;
    if (D > 0) loss -= C / D;
  } else {
    for (int m = 0; m < N; ++m) {
      if (pd[m] > 0) loss += pn[m] / pd[m] / T(N);
      if (nd[m] > 0) loss -= nn[m] / nd[m] / T(N);
    }
  }
  return loss;
}

template void naive_voxelize<float>(const std::vector<float>&, const VoxelGridSpec&, bool,
                                    std::vector<float>&, std::vector<int>&);
template void naive_voxelize<double>(const std::vector<double>&, const VoxelGridSpec&, bool,
                                     std::vector<double>&, std::vector<int>&);
template float naive_collision_loss<float>(const Scene&, const std::vector<float>&,
                                           const CollisionLossOptions&);
template double naive_collision_loss<double>(const Scene&, const std::vector<double>&,
                                             const CollisionLossOptions&);

Scene random_scene(int N, int points_per_object, int G, std::uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> U(-1, 1);
  Scene s;
  s.N = N;
  s.G = G;
  s.points.resize(N);
  s.sdf.resize(N);
  s.self.resize(N);
  s.other.resize(N);
  s.free.resize(N);
  const double spacing = 0.06;
  for (int n = 0; n < N; ++n) {
    // a box of half extents h (m); points uniform inside, sdf = distance to the nearest face
    const double h[3] = {0.03 + 0.01 * U(rng), 0.03 + 0.01 * U(rng), 0.025 + 0.01 * U(rng)};
    for (int i = 0; i < points_per_object; ++i) {
      double x[3], sd = 1e9;
      for (int a = 0; a < 3; ++a) {
        x[a] = h[a] * U(rng);
        sd = std::min(sd, h[a] - std::fabs(x[a]));
      }
      for (int a = 0; a < 3; ++a) s.points[n].push_back(static_cast<float>(x[a]));
      s.sdf[n].push_back(static_cast<float>(sd));
    }
    {
      // order the points like a voxel lattice (x, then y, then z in 5 mm cells), as
      // model_points_from_mesh returns them: memory locality of the scatter depends on it
      std::vector<int> idx(points_per_object);
      for (int i = 0; i < points_per_object; ++i) idx[i] = i;
      auto key = [&](int i) {
        long k = 0;
        for (int a = 0; a < 3; ++a)
          k = k * 1000 + static_cast<long>(std::floor(s.points[n][3 * i + a] / 0.005 + 500));
        return k;
      };
      std::stable_sort(idx.begin(), idx.end(), [&](int a, int b) { return key(a) < key(b); });
      std::vector<float> p(3 * points_per_object), d(points_per_object);
      for (int i = 0; i < points_per_object; ++i) {
        for (int a = 0; a < 3; ++a) p[3 * i + a] = s.points[n][3 * idx[i] + a];
        d[i] = s.sdf[n][idx[i]];
      }
      s.points[n] = p;
      s.sdf[n] = d;
    }
    // poses: a row of boxes closer than their size, so neighbours interpenetrate
    Eigen::Vector4d q(0.3 * U(rng), 0.3 * U(rng), 0.3 * U(rng), 1.0);
    q *= 1.0 + 0.2 * U(rng);  // unnormalised on purpose
    s.q.push_back(q);
    s.t.emplace_back(spacing * (n % 5) + 0.005 * U(rng), spacing * (n / 5) + 0.005 * U(rng),
                     0.03 + 0.005 * U(rng));
    const double diam = 2.0 * std::sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2]);
    s.grids.push_back(VoxelGridSpec::centered(s.t[n], diam * 1.25 / G, G));
  }
  const std::size_t nv = static_cast<std::size_t>(G) * G * G;
  for (int n = 0; n < N; ++n) {
    // self: the object voxelized at a slightly different ("observed") pose
    std::vector<double> pose = {s.q[n][0],
                                s.q[n][1],
                                s.q[n][2],
                                s.q[n][3],
                                s.t[n][0] + 0.004 * U(rng),
                                s.t[n][1] + 0.004 * U(rng),
                                s.t[n][2] + 0.004 * U(rng)};
    const std::vector<double> wd = transform(s.points[n], pose.data());
    const std::vector<float> w(wd.begin(), wd.end());
    std::vector<float> v(nv);
    voxelize_points(points_view(w.data(), static_cast<std::int64_t>(w.size() / 3)), {}, s.grids[n],
                    {}, {grid_view(v.data(), G, G, G), {}, {}});
    s.self[n].resize(nv);
    for (std::size_t k = 0; k < nv; ++k) s.self[n][k] = v[k] > 0.5 ? 1.0f : 0.0f;
    s.other[n].assign(nv, 0.0f);
    s.free[n].assign(nv, 0.0f);
    for (std::size_t k = 0; k < nv; ++k) {
      const double r = 0.5 * (U(rng) + 1);
      if (r < 0.03)
        s.other[n][k] = 1.0f;
      else if (r < 0.08)
        s.free[n][k] = 1.0f;
    }
  }
  return s;
}

}  // namespace reference
}  // namespace pilekit
