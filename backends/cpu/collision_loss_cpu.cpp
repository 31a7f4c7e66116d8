// CPU backend of the collision loss. One task per target grid m does, sequentially and in a fixed
// order, everything that grid needs: the arg-min voxelization of object m itself, the arg-min
// voxelization of the union of all other objects that can reach the grid (equal to the max over
// the other objects' separate voxelizations, see kernels/collision_loss.hpp), the loss sums and
// the backward pass into per-grid pose accumulators. The accumulators are then summed over grids
// in grid order, so results are bit-identical for any number of threads and no float atomics
// are needed. Only voxels touched by a point are reset, summed and differentiated.
//
// The per-voxel arg-min scatter has data-dependent conflicts, so it is left scalar (no Highway):
// the point transform is the only dense arithmetic and is a small share of the time.

#include "backends/cpu/collision_loss_cpu.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

#include "backends/cpu/parallel_for.hpp"

namespace pilekit {
namespace cpu {

using kernels::kNoPoint;
using kernels::VoxGrid;

namespace {

constexpr float kFar = kernels::kTruncationVoxels * kernels::kTruncationVoxels;

std::int64_t voxels(const VoxGrid& g) { return std::int64_t{g.n} * g.n * g.n; }

// Scatter points [b, e) (world xyz, ids = their global index) into an arg-min grid. When `need`
// is given (see mark_needed), points whose window cannot reach a voxel with inside weight are
// skipped: only those voxels enter the loss.
void scatter(const VoxGrid& g, kernels::VoxelizeMode mode, const float* world, std::int32_t b,
             std::int32_t e, float* d2, std::int32_t* arg, std::vector<std::int32_t>& touched,
             const std::uint8_t* need = nullptr, const int* box_lo = nullptr,
             const int* box_hi = nullptr) {
  const int h = mode.half_window(), n = g.n;
  for (std::int32_t q = b; q < e; ++q) {
    float l[3];
    kernels::continuous_index(g, world[3 * q], world[3 * q + 1], world[3 * q + 2], l);
    if (!kernels::window_reaches_grid(g, mode, l)) continue;
    const int c0 = kernels::round_index(l[0]), c1 = kernels::round_index(l[1]),
              c2 = kernels::round_index(l[2]);
    if (c0 < -h || c1 < -h || c2 < -h || c0 >= n + h || c1 >= n + h || c2 >= n + h) continue;
    if (need) {
      // the window's voxels all lie within h of the centre voxel, so it reaches an inside voxel
      // iff the (clamped) centre voxel is marked in the h-dilated mask
      // (a centre outside the grid is clamped: the window's voxels inside the grid stay within
      // h of the clamped centre)
      const int k0 = std::min(std::max(c0, 0), n - 1), k1 = std::min(std::max(c1, 0), n - 1),
                k2 = std::min(std::max(c2, 0), n - 1);
      if (k0 < box_lo[0] || k1 < box_lo[1] || k2 < box_lo[2] || k0 > box_hi[0] || k1 > box_hi[1] ||
          k2 > box_hi[2])
        continue;
      if (!need[(k0 * n + k1) * n + k2]) continue;
    }
    if (c0 - h >= 0 && c1 - h >= 0 && c2 - h >= 0 && c0 + h < n && c1 + h < n && c2 + h < n) {
      // whole window inside the grid: no bounds checks
      float dz2[5];
      for (int c = -h; c <= h; ++c) {
        const float dz = l[2] - float(c2 + c);
        dz2[c + h] = dz * dz;
      }
      for (int a = -h; a <= h; ++a) {
        const float dx = l[0] - float(c0 + a);
        const float dx2 = dx * dx;
        for (int bb = -h; bb <= h; ++bb) {
          const float dy = l[1] - float(c1 + bb);
          const float dxy = dx2 + dy * dy;
          if (!(dxy < kFar)) continue;
          const int row = ((c0 + a) * n + (c1 + bb)) * n + c2;
          for (int c = -h; c <= h; ++c) {
            const float dd = dxy + dz2[c + h];
            const int k = row + c;
            if (dd < kFar && dd < d2[k]) {
              if (arg[k] == kNoPoint) touched.push_back(k);
              d2[k] = dd;
              arg[k] = q;
            }
          }
        }
      }
      continue;
    }
    kernels::for_each_window_voxel(g, mode, l, [&](int k, float dd) {
      if (dd < kFar && dd < d2[k]) {
        if (arg[k] == kNoPoint) touched.push_back(k);
        d2[k] = dd;
        arg[k] = q;
      }
    });
  }
}

// Voxels whose window (half width h) reaches a voxel with inside weight > 0: the inside voxels
// dilated by h (separable max filter over the bounding box of the self-touched voxels).
// Returns false when there is no such voxel. lo/hi: the box of `need` (inclusive).
bool mark_needed(const VoxGrid& g, int h, const std::vector<std::int32_t>& touched,
                 const std::int32_t* arg, const float* w_in, std::vector<std::uint8_t>& tmp,
                 std::vector<std::uint8_t>& need, int lo[3], int hi[3]) {
  const int n = g.n;
  const std::size_t nv = static_cast<std::size_t>(n) * n * n;
  if (need.size() != nv) need.assign(nv, 0), tmp.assign(nv, 0);
  // clear the previous box
  for (int a = lo[0]; a <= hi[0]; ++a)
    for (int b = lo[1]; b <= hi[1]; ++b)
      std::fill_n(&need[(static_cast<std::size_t>(a) * n + b) * n + lo[2]],
                  std::max(0, hi[2] - lo[2] + 1), std::uint8_t{0});
  lo[0] = lo[1] = lo[2] = n;
  hi[0] = hi[1] = hi[2] = -1;
  for (std::int32_t k : touched) {
    if (!(w_in[arg[k]] > 0)) continue;
    const int c[3] = {k / (n * n), (k / n) % n, k % n};
    for (int a = 0; a < 3; ++a) lo[a] = std::min(lo[a], c[a]), hi[a] = std::max(hi[a], c[a]);
    need[k] = 1;
  }
  if (hi[0] < 0) {
    lo[0] = lo[1] = lo[2] = 0;
    hi[0] = hi[1] = hi[2] = -1;
    return false;
  }
  for (int a = 0; a < 3; ++a) lo[a] = std::max(0, lo[a] - h), hi[a] = std::min(n - 1, hi[a] + h);
  const std::int64_t stride[3] = {std::int64_t{n} * n, n, 1};
  for (int axis = 0; axis < 3; ++axis) {
    // tmp = need dilated along `axis`, then copied back
    for (int a = lo[0]; a <= hi[0]; ++a)
      for (int b = lo[1]; b <= hi[1]; ++b)
        for (int c = lo[2]; c <= hi[2]; ++c) {
          const int idx[3] = {a, b, c};
          const std::int64_t k = a * stride[0] + b * stride[1] + c;
          std::uint8_t v = 0;
          for (int d = std::max(lo[axis], idx[axis] - h); d <= std::min(hi[axis], idx[axis] + h);
               ++d)
            v |= need[k + (d - idx[axis]) * stride[axis]];
          tmp[k] = v;
        }
    for (int a = lo[0]; a <= hi[0]; ++a)
      for (int b = lo[1]; b <= hi[1]; ++b) {
        const std::size_t k = (static_cast<std::size_t>(a) * n + b) * n + lo[2];
        std::copy_n(&tmp[k], hi[2] - lo[2] + 1, &need[k]);
      }
  }
  return true;
}

// Can object n's points (bounding sphere centre c, radius r) reach grid g's voxels?
bool sphere_reaches_grid(const VoxGrid& g, const double c[3], double r, int half_window) {
  const double margin = (half_window + 1.0) * g.pitch + r;
  const double lo[3] = {g.ox, g.oy, g.oz};
  for (int a = 0; a < 3; ++a) {
    const double hi = lo[a] + double(g.n) * g.pitch;
    if (c[a] < lo[a] - margin || c[a] > hi + margin) return false;
  }
  return true;
}

void add_point_gradient(double* acc, const float* x_model, const float gp[3]) {
  for (int i = 0; i < 3; ++i) {
    acc[i] += gp[i];
    for (int j = 0; j < 3; ++j) acc[3 + 3 * i + j] += double(gp[i]) * double(x_model[j]);
  }
}

}  // namespace

void CollisionWorkspace::prepare(const CollisionScene& s) {
  world.resize(s.points.size());
  grids.resize(s.N);
  for (int m = 0; m < s.N; ++m) {
    Grid& G = grids[m];
    const std::size_t nv = static_cast<std::size_t>(voxels(s.grids[m]));
    if (G.d2_self.size() != nv) {
      G.d2_self.assign(nv, kFar);
      G.d2_other.assign(nv, kFar);
      G.arg_self.assign(nv, kNoPoint);
      G.arg_other.assign(nv, kNoPoint);
      G.touched_self.clear();
      G.touched_other.clear();
    }
    G.acc.assign(static_cast<std::size_t>(s.N) * 12, 0.0);
  }
}

double collision_loss(const CollisionScene& s, const double* poses, double* grad,
                      kernels::LossSums* sums, CollisionWorkspace& ws) {
  const int N = s.N;
  ws.prepare(s);
  const kernels::VoxelizeMode mode = s.mode;
  // 1. Transform every object's points to the world (float, as the kernels).
  std::vector<float> R(9 * N), t(3 * N);
  for (int n = 0; n < N; ++n) {
    const float q[4] = {float(poses[7 * n]), float(poses[7 * n + 1]), float(poses[7 * n + 2]),
                        float(poses[7 * n + 3])};
    kernels::rotation_from_quaternion(q, &R[9 * n]);
    for (int a = 0; a < 3; ++a) t[3 * n + a] = float(poses[7 * n + 4 + a]);
  }
  const std::int32_t P = s.offsets[N];
  parallel_for(
      P,
      [&](std::int64_t q) {
        const int n = s.point_object[q];
        const float* Rn = &R[9 * n];
        const float* x = &s.points[3 * q];
        for (int a = 0; a < 3; ++a)
          ws.world[3 * q + a] =
              Rn[3 * a] * x[0] + Rn[3 * a + 1] * x[1] + Rn[3 * a + 2] * x[2] + t[3 * n + a];
      },
      4096);

  // 2. Per grid: voxelize, sum, differentiate.
  const bool want_grad = grad != nullptr;
  parallel_for(
      N,
      [&](std::int64_t mi) {
        const int m = static_cast<int>(mi);
        CollisionWorkspace::Grid& G = ws.grids[m];
        const VoxGrid& g = s.grids[m];
        // reset what the previous evaluation touched
        for (std::int32_t k : G.touched_self) G.d2_self[k] = kFar, G.arg_self[k] = kNoPoint;
        for (std::int32_t k : G.touched_other) G.d2_other[k] = kFar, G.arg_other[k] = kNoPoint;
        G.touched_self.clear();
        G.touched_other.clear();
        scatter(g, mode, ws.world.data(), s.offsets[m], s.offsets[m + 1], G.d2_self.data(),
                G.arg_self.data(), G.touched_self);
        const bool any_inside =
            mark_needed(g, mode.half_window(), G.touched_self, G.arg_self.data(), s.w_in.data(),
                        G.mask_tmp, G.mask_need, G.mask_lo, G.mask_hi);
        for (int n = 0; n < N && any_inside; ++n) {
          if (n == m) continue;
          const double c[3] = {t[3 * n], t[3 * n + 1], t[3 * n + 2]};
          if (!sphere_reaches_grid(g, c, s.radius[n], mode.half_window())) continue;
          scatter(g, mode, ws.world.data(), s.offsets[n], s.offsets[n + 1], G.d2_other.data(),
                  G.arg_other.data(), G.touched_other, G.mask_need.data(), G.mask_lo, G.mask_hi);
        }
        const float* self = s.self[m];
        const float* other = s.other[m];
        const float* fr = s.free[m];
        kernels::LossSums& S = G.sums;
        S = kernels::LossSums{};
        S.neg_den = s.self_sum[m];
        for (std::int32_t k : G.touched_self) {
          const std::int32_t q = G.arg_self[k];
          const float occ = kernels::occupancy_from_argmin(G.d2_self[k], q, mode);
          const float inside = occ * s.w_in[q], surface = occ * s.w_surf[q];
          const float nt = kernels::occupancy_from_argmin(G.d2_other[k], G.arg_other[k], mode);
          float impen = other ? other[k] : 0.0f;
          if (fr) impen = std::max(impen, fr[k]);
          const float noentry = std::max(nt, impen);
          S.pos_num += double(inside) * double(noentry);
          S.pos_den += inside;
          S.neg_num += double(surface) * double(self[k]);
        }
      },
      1);

  // 3. Loss and its coefficients.
  double loss = 0;
  std::vector<kernels::LossCoefficients> coef(N);
  if (s.batch_sum) {
    kernels::LossSums T;
    for (int m = 0; m < N; ++m) {
      T.pos_num += ws.grids[m].sums.pos_num;
      T.pos_den += ws.grids[m].sums.pos_den;
      T.neg_num += ws.grids[m].sums.neg_num;
      T.neg_den += ws.grids[m].sums.neg_den;
    }
    kernels::LossCoefficients c;
    if (T.pos_den > 0) {
      loss += T.pos_num / T.pos_den;
      c.a = 1.0 / T.pos_den;
      c.b = -T.pos_num / (T.pos_den * T.pos_den);
    }
    if (T.neg_den > 0) {
      loss -= T.neg_num / T.neg_den;
      c.c = -1.0 / T.neg_den;
    }
    for (int m = 0; m < N; ++m) coef[m] = c;
  } else {
    for (int m = 0; m < N; ++m) {
      const kernels::LossSums& S = ws.grids[m].sums;
      kernels::LossCoefficients& c = coef[m];
      if (S.pos_den > 0) {
        loss += S.pos_num / S.pos_den / N;
        c.a = 1.0 / (S.pos_den * N);
        c.b = -S.pos_num / (S.pos_den * S.pos_den * N);
      }
      if (S.neg_den > 0) {
        loss -= S.neg_num / S.neg_den / N;
        c.c = -1.0 / (S.neg_den * N);
      }
    }
  }
  if (sums)
    for (int m = 0; m < N; ++m) sums[m] = ws.grids[m].sums;
  if (!want_grad) return loss;

  // 4. Backward per grid into its own accumulators.
  parallel_for(
      N,
      [&](std::int64_t mi) {
        const int m = static_cast<int>(mi);
        CollisionWorkspace::Grid& G = ws.grids[m];
        const VoxGrid& g = s.grids[m];
        const kernels::LossCoefficients c = coef[m];
        const float* self = s.self[m];
        const float* other = s.other[m];
        const float* fr = s.free[m];
        for (std::int32_t k : G.touched_self) {
          const std::int32_t q = G.arg_self[k];
          const float occ = kernels::occupancy_from_argmin(G.d2_self[k], q, mode);
          const std::int32_t qo = G.arg_other[k];
          const float nt = kernels::occupancy_from_argmin(G.d2_other[k], qo, mode);
          float impen = other ? other[k] : 0.0f;
          if (fr) impen = std::max(impen, fr[k]);
          const float noentry = std::max(nt, impen);
          const double up_self =
              s.w_in[q] * (c.a * noentry + c.b) + s.w_surf[q] * c.c * double(self[k]);
          float l[3], gp[3] = {0, 0, 0};
          const float* p = &ws.world[3 * q];
          kernels::continuous_index(g, p[0], p[1], p[2], l);
          kernels::occupancy_point_gradient(g, mode, l, k, float(up_self), gp);
          add_point_gradient(&G.acc[12 * m], &s.points[3 * q], gp);
          if (qo != kNoPoint && nt > impen) {
            const double up_nt = c.a * double(occ) * s.w_in[q];
            if (up_nt == 0) continue;
            float lo[3], go[3] = {0, 0, 0};
            const float* po = &ws.world[3 * qo];
            kernels::continuous_index(g, po[0], po[1], po[2], lo);
            kernels::occupancy_point_gradient(g, mode, lo, k, float(up_nt), go);
            add_point_gradient(&G.acc[12 * s.point_object[qo]], &s.points[3 * qo], go);
          }
        }
      },
      1);

  // 5. Sum accumulators over grids (grid order), chain to quaternion and translation.
  for (int n = 0; n < N; ++n) {
    double acc[12] = {0};
    for (int m = 0; m < N; ++m)
      for (int i = 0; i < 12; ++i) acc[i] += ws.grids[m].acc[12 * n + i];
    const double q[4] = {poses[7 * n], poses[7 * n + 1], poses[7 * n + 2], poses[7 * n + 3]};
    double gq[4] = {0, 0, 0, 0};
    kernels::quaternion_gradient(q, acc + 3, gq);
    for (int i = 0; i < 4; ++i) grad[7 * n + i] = gq[i];
    for (int i = 0; i < 3; ++i) grad[7 * n + 4 + i] = acc[i];
  }
  return loss;
}

void voxelize(const float* points, std::int64_t ps, std::int64_t n, const float* w_in,
              const float* w_surf, const VoxGrid& g, kernels::VoxelizeMode mode, float* grid,
              float* surface, float* inside) {
  const std::int64_t nv = voxels(g);
  std::vector<float> d2(nv, kFar);
  std::vector<std::int32_t> arg(nv, kNoPoint);
  for (std::int64_t q = 0; q < n; ++q) {
    float l[3];
    kernels::continuous_index(g, points[q * ps], points[q * ps + 1], points[q * ps + 2], l);
    kernels::for_each_window_voxel(g, mode, l, [&](int k, float dd) {
      kernels::argmin_update(d2.data(), arg.data(), k, dd, static_cast<std::int32_t>(q));
    });
  }
  parallel_for(nv, [&](std::int64_t k) {
    const std::int32_t q = arg[k];
    const float occ = kernels::occupancy_from_argmin(d2[k], q, mode);
    grid[k] = occ;
    if (surface) surface[k] = q == kNoPoint ? 0.0f : occ * w_surf[q];
    if (inside) inside[k] = q == kNoPoint ? 0.0f : occ * w_in[q];
  });
}

void voxelize_backward(const float* points, std::int64_t ps, std::int64_t n, const float* w_in,
                       const float* w_surf, const VoxGrid& g, kernels::VoxelizeMode mode,
                       const float* g_grid, const float* g_surface, const float* g_inside,
                       float* grad, std::int64_t gs) {
  const std::int64_t nv = voxels(g);
  std::vector<float> d2(nv, kFar);
  std::vector<std::int32_t> arg(nv, kNoPoint);
  for (std::int64_t q = 0; q < n; ++q) {
    float l[3];
    kernels::continuous_index(g, points[q * ps], points[q * ps + 1], points[q * ps + 2], l);
    kernels::for_each_window_voxel(g, mode, l, [&](int k, float dd) {
      kernels::argmin_update(d2.data(), arg.data(), k, dd, static_cast<std::int32_t>(q));
    });
  }
  // Gather: each point sums over its own window the voxels whose arg-min it is (no atomics).
  parallel_for(n, [&](std::int64_t q) {
    float l[3], gp[3] = {0, 0, 0};
    kernels::continuous_index(g, points[q * ps], points[q * ps + 1], points[q * ps + 2], l);
    kernels::for_each_window_voxel(g, mode, l, [&](int k, float) {
      if (arg[k] != q) return;
      float up = g_grid ? g_grid[k] : 0.0f;
      if (g_surface) up += g_surface[k] * w_surf[q];
      if (g_inside) up += g_inside[k] * w_in[q];
      kernels::occupancy_point_gradient(g, mode, l, k, up, gp);
    });
    for (int a = 0; a < 3; ++a) grad[q * gs + a] = gp[a];
  });
}

}  // namespace cpu
}  // namespace pilekit
