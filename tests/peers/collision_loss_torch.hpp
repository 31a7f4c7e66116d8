#pragma once
// The collision loss written with LibTorch autograd, the way the original implementation
// composes it: every object is voxelized separately into every target grid (windowed: per point,
// the voxels around its nearest voxel centre), grid = scatter-max of the per-point occupancies,
// nontarget = max over the other objects, loss as in KERNEL_SPEC.md section 3. The surface and
// inside weights come from each voxel's arg-min point (smallest index on ties), gathered without
// gradient. Include only under PILEKIT_HAVE_TORCH (tests/peers and bench).

#include <torch/torch.h>

#include <vector>

#include "reference/collision_loss_reference.hpp"

namespace pilekit {
namespace torch_peer {

/// Constant tensors of a scene (model points, weights, grids), built once.
struct TorchScene {
  int N = 0, G = 0;
  bool dense = false, batch_sum = false;
  std::vector<torch::Tensor> points, w_in, w_surf, self, impen;  // per object
  std::vector<torch::Tensor> origin;                             // (3)
  std::vector<double> pitch;
  torch::Tensor offsets;  // (W, 3) window offsets
  torch::ScalarType dtype = torch::kFloat32;
};

inline TorchScene make_torch_scene(const reference::Scene& s, const CollisionLossOptions& o,
                                   torch::ScalarType dtype = torch::kFloat32) {
  TorchScene t;
  t.N = s.N;
  t.G = s.G;
  t.dtype = dtype;
  t.dense = o.variant == VoxelizeVariant::kDense;
  t.batch_sum = o.normalization == LossNormalization::kBatchSum;
  const auto f32 = torch::TensorOptions().dtype(torch::kFloat32);
  for (int n = 0; n < s.N; ++n) {
    const auto k = static_cast<std::int64_t>(s.sdf[n].size());
    t.points.push_back(
        torch::from_blob(const_cast<float*>(s.points[n].data()), {k, 3}, f32).to(dtype).clone());
    torch::Tensor sdf =
        torch::from_blob(const_cast<float*>(s.sdf[n].data()), {k}, f32).to(dtype) + o.sdf_offset;
    torch::Tensor clamped = torch::relu(sdf);
    torch::Tensor mx = clamped.max();
    torch::Tensor w_in = mx.item<double>() > 0 ? clamped / mx : torch::zeros_like(clamped);
    t.w_in.push_back(w_in);
    t.w_surf.push_back(torch::where(sdf >= 0, 1 - w_in, torch::zeros_like(w_in)));
    const std::int64_t nv = std::int64_t{s.G} * s.G * s.G;
    t.self.push_back(
        torch::from_blob(const_cast<float*>(s.self[n].data()), {nv}, f32).to(dtype).clone());
    torch::Tensor impen = torch::zeros({nv}, torch::TensorOptions().dtype(dtype));
    if (s.use_other)
      impen = torch::maximum(
          impen, torch::from_blob(const_cast<float*>(s.other[n].data()), {nv}, f32).to(dtype));
    if (s.use_free)
      impen = torch::maximum(
          impen, torch::from_blob(const_cast<float*>(s.free[n].data()), {nv}, f32).to(dtype));
    t.impen.push_back(impen);
    t.origin.push_back(
        torch::tensor({s.grids[n].origin[0], s.grids[n].origin[1], s.grids[n].origin[2]})
            .to(dtype));
    t.pitch.push_back(s.grids[n].pitch);
  }
  const int h = t.dense ? 2 : 1;
  std::vector<float> off;
  for (int a = -h; a <= h; ++a)
    for (int b = -h; b <= h; ++b)
      for (int c = -h; c <= h; ++c) off.insert(off.end(), {float(a), float(b), float(c)});
  t.offsets = torch::from_blob(off.data(), {static_cast<std::int64_t>(off.size() / 3), 3}, f32)
                  .to(dtype)
                  .clone();
  return t;
}

inline torch::Tensor rotation(const torch::Tensor& q4) {
  torch::Tensor q = q4 / q4.norm();
  torch::Tensor x = q[0], y = q[1], z = q[2], w = q[3];
  return torch::stack({1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                       2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                       2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)})
      .reshape({3, 3});
}

/// Voxelizes world points (P x 3) into grid m: occupancy grid (G^3, differentiable) and, with
/// `with_arg`, each voxel's arg-min point index (-1 none, no gradient; undefined without: the
/// other objects' voxelizations need only the grid, and a user's port would not compute it).
inline std::pair<torch::Tensor, torch::Tensor> voxelize(const TorchScene& t, int m,
                                                        const torch::Tensor& world,
                                                        bool with_arg = true) {
  const int G = t.G;
  torch::Tensor l = (world - t.origin[m]) / t.pitch[m] - 0.5;  // (P, 3)
  torch::Tensor centre = torch::floor(l.detach() + 0.5);
  torch::Tensor vox = centre.unsqueeze(1) + t.offsets.unsqueeze(0);  // (P, W, 3)
  torch::Tensor d = (l.unsqueeze(1) - vox).norm(2, 2);               // (P, W)
  torch::Tensor inside = (vox >= 0).all(2) & (vox < G).all(2) & (d < 2);
  torch::Tensor occ = t.dense ? torch::clamp(2 - d, 0, 1) : 1 - d / 2;
  torch::Tensor vi = vox.to(torch::kLong);
  torch::Tensor lin = (vi.select(2, 0) * G + vi.select(2, 1)) * G + vi.select(2, 2);
  lin = torch::where(inside, lin, torch::zeros_like(lin));
  occ = torch::where(inside, occ, torch::zeros_like(occ));
  const std::int64_t nv = std::int64_t{G} * G * G;
  torch::Tensor grid = torch::zeros({nv}, occ.options())
                           .scatter_reduce(0, lin.reshape({-1}), occ.reshape({-1}), "amax", true);
  if (!with_arg) return {grid, torch::Tensor()};
  // arg-min point: among entries at the voxel's smallest distance, the smallest point index
  // (the dense occupancy saturates at 1, so the max occupancy would not identify it)
  torch::NoGradGuard ng;
  const std::int64_t P = world.size(0), W = t.offsets.size(0);
  torch::Tensor pid = torch::arange(P, torch::kLong).unsqueeze(1).expand({P, W});
  torch::Tensor dd = torch::where(inside, d.detach(), torch::full_like(d, 1e30));
  torch::Tensor dmin = torch::full({nv}, 1e30, dd.options())
                           .scatter_reduce(0, lin.reshape({-1}), dd.reshape({-1}), "amin", true);
  torch::Tensor at_max = inside & (dd == dmin.index({lin}));
  torch::Tensor key = torch::where(at_max, pid, torch::full_like(pid, P));
  torch::Tensor arg = torch::full({nv}, P, torch::kLong)
                          .scatter_reduce(0, lin.reshape({-1}), key.reshape({-1}), "amin", true);
  arg = torch::where(arg == P, torch::full_like(arg, -1), arg);
  return {grid, arg};
}

/// The loss at poses (N x 7, qx qy qz qw tx ty tz; may require grad).
inline torch::Tensor collision_loss(const TorchScene& t, const torch::Tensor& poses) {
  std::vector<torch::Tensor> world(t.N);
  for (int n = 0; n < t.N; ++n) {
    torch::Tensor R = rotation(poses[n].slice(0, 0, 4));
    world[n] = torch::matmul(t.points[n], R.t()) + poses[n].slice(0, 4, 7);
  }
  std::vector<torch::Tensor> pn, pd, nn, nd;
  for (int m = 0; m < t.N; ++m) {
    auto [grid, arg] = voxelize(t, m, world[m]);
    torch::Tensor safe = torch::clamp(arg, 0);
    torch::Tensor has = arg >= 0;
    torch::Tensor w_in = torch::where(has, t.w_in[m].index({safe}), torch::zeros_like(grid));
    torch::Tensor w_s = torch::where(has, t.w_surf[m].index({safe}), torch::zeros_like(grid));
    torch::Tensor inside = grid * w_in, surface = grid * w_s;
    std::vector<torch::Tensor> others;
    for (int n = 0; n < t.N; ++n)
      if (n != m) others.push_back(voxelize(t, m, world[n], false).first);
    torch::Tensor nontarget =
        others.empty() ? torch::zeros_like(grid) : std::get<0>(torch::stack(others).max(0));
    torch::Tensor noentry = torch::maximum(nontarget, t.impen[m]);
    pn.push_back((inside * noentry).sum());
    pd.push_back(inside.sum());
    nn.push_back((surface * t.self[m]).sum());
    nd.push_back(t.self[m].sum());
  }
  if (t.batch_sum) {
    torch::Tensor A = torch::stack(pn).sum(), B = torch::stack(pd).sum(),
                  C = torch::stack(nn).sum(), D = torch::stack(nd).sum();
    torch::Tensor loss = torch::zeros({}, A.options());
    if (B.item<double>() > 0) loss = loss + A / B;
    if (D.item<double>() > 0) loss = loss - C / D;
    return loss;
  }
  torch::Tensor loss = torch::zeros({}, pn[0].options());
  for (int m = 0; m < t.N; ++m) {
    if (pd[m].item<double>() > 0) loss = loss + pn[m] / pd[m] / t.N;
    if (nd[m].item<double>() > 0) loss = loss - nn[m] / nd[m] / t.N;
  }
  return loss;
}

inline torch::Tensor poses_tensor(const reference::Scene& s, torch::ScalarType dtype) {
  const std::vector<double> p = reference::scene_poses(s);
  return torch::from_blob(const_cast<double*>(p.data()), {s.N, 7}, torch::kFloat64)
      .to(dtype)
      .clone();
}

}  // namespace torch_peer
}  // namespace pilekit
