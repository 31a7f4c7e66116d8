// CUDA backend of the dense TSDF volume: one thread per pixel marks the blocks its truncation
// band touches (plain stores of 1: every writer stores the same value), then one thread per voxel
// of the marked blocks runs kernels::tsdf_update_voxel; one thread per pixel casts rays.
// The phases are functors with PK_HD call operators: a store made with `emulate` runs them on
// the host, one element after the other, on host buffers (tests on machines without a GPU).
#include <algorithm>
#include <memory>
#include <vector>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/parallel_for.cuh"
#include "backends/cuda/tsdf_cuda.hpp"

namespace pilekit {
namespace cuda {

using kernels::kTsdfBlockVoxels;

Device TsdfCudaStore::dev() const { return buffer_device(mode, Device::cuda(device)); }

void tsdf_init(TsdfCudaStore& s, int device, const int nb[3], bool color, bool labels) {
  s.device = device;
  const PhaseDevice scope(s.mode, s.device);
  for (int a = 0; a < 3; ++a) s.nb[a] = nb[a];
  s.with_color = color;
  s.with_labels = labels;
  const std::size_t n = static_cast<std::size_t>(s.blocks());
  const Device dev = s.dev();
  s.tsdf = DeviceBuffer<kernels::TsdfVoxel>(n * kTsdfBlockVoxels, dev);
  if (color) s.color = DeviceBuffer<kernels::TsdfColor>(n * kTsdfBlockVoxels, dev);
  if (labels) s.label = DeviceBuffer<kernels::TsdfLabel>(n * kTsdfBlockVoxels, dev);
  s.flags = DeviceBuffer<std::uint8_t>(std::max<std::size_t>(n, 1), dev);
  tsdf_reset(s);
}

namespace {
// Element = pixel: its label folded into the maximum.
struct MaxLabelPhase {
  const std::uint16_t* l;
  std::int64_t cols, st;
  unsigned int* m;
  PK_HD void operator()(std::int64_t i) const {
    atomic_max_u32(m, static_cast<unsigned int>(l[(i / cols) * st + i % cols]));
  }
};
}  // namespace

std::uint32_t tsdf_max_label(const TsdfCudaStore& s, ImageView<const std::uint16_t> labels) {
  const PhaseDevice scope(s.mode, s.device);
  DeviceBuffer<unsigned int> m(1, s.dev());
  m.zero();
  run_phases(s.mode, labels.shape[0] * labels.shape[1],
             MaxLabelPhase{labels.data, labels.shape[1], labels.strides[0], m.data()});
  unsigned int h = 0;
  m.copy_to_host(&h, 1);  // (waits for the kernel)
  return h;
}

namespace {
// camera pose passed by value into the ray-casting phase
struct RayPose {
  float r[9], t[3];
  float lo[3], hi[3];  // the box the rays are clipped to
};

// The voxel arrays of a store (colour and label null when absent).
struct Voxels {
  kernels::TsdfVoxel* tsdf;
  kernels::TsdfColor* color;
  kernels::TsdfLabel* label;
  int nb1, nb2;
};
Voxels voxels_of(TsdfCudaStore& s) {
  return {s.tsdf.data(), s.with_color ? s.color.data() : nullptr,
          s.with_labels ? s.label.data() : nullptr, s.nb[1], s.nb[2]};
}

// Element = pixel (u, v) with u and v multiples of the block stride: flags the blocks its band
// passes through.
template <typename DepthT>
struct MarkBlocksPhase {
  kernels::TsdfFrameParams p;
  const DepthT* d;
  std::int64_t st, bs, pc;
  int nb0, nb1, nb2;
  std::uint8_t* flags;
  PK_HD void operator()(std::int64_t i) const {
    const int v = static_cast<int>(i / pc * bs), u = static_cast<int>(i % pc * bs);
    const float z = kernels::tsdf_depth_value(d[v * st + u], p.depth_scale);
    if (!kernels::tsdf_depth_usable(z, p.min_depth, p.max_depth, 0.0f)) return;
    kernels::tsdf_pixel_blocks(p, u, v, z, [this](int bx, int by, int bz) {
      if (bx < 0 || by < 0 || bz < 0 || bx >= nb0 || by >= nb1 || bz >= nb2) return;
      flags[(static_cast<std::int64_t>(bx) * nb1 + by) * nb2 + bz] = 1;
    });
  }
};

// Element = voxel of the box: kernels::tsdf_update_voxel where its block is flagged.
template <typename DepthT>
struct UpdatePhase {
  kernels::TsdfFrameParams p;
  kernels::TsdfFrameData<DepthT> fd;
  Voxels vx;
  const std::uint8_t* flags;
  int sign;
  PK_HD void operator()(std::int64_t i) const {
    const std::int64_t blk = i / kTsdfBlockVoxels;
    if (!flags[blk]) return;
    kernels::TsdfBlockRef r;
    const std::int64_t off = blk * kTsdfBlockVoxels;
    r.tsdf = vx.tsdf + off;
    r.color = vx.color ? vx.color + off : nullptr;
    r.label = vx.label ? vx.label + off : nullptr;
    r.b[0] = static_cast<int>(blk / (static_cast<std::int64_t>(vx.nb1) * vx.nb2));
    r.b[1] = static_cast<int>((blk / vx.nb2) % vx.nb1);
    r.b[2] = static_cast<int>(blk % vx.nb2);
    kernels::tsdf_update_voxel(p, fd, r, static_cast<int>(i % kTsdfBlockVoxels), sign);
  }
};

template <typename DepthT>
void update(TsdfCudaStore& s, const kernels::TsdfFrameParams& p, const TsdfFrame& f,
            ImageView<const DepthT> depth, int sign) {
  s.flags.zero();
  // the pixels (u, v) with u and v multiples of the block stride
  const std::int64_t bs = p.block_stride;
  const std::int64_t pr = (depth.shape[0] + bs - 1) / bs, pc = (depth.shape[1] + bs - 1) / bs;
  run_phases(s.mode, pr * pc,
             MarkBlocksPhase<DepthT>{p, depth.data, depth.strides[0], bs, pc, s.nb[0], s.nb[1],
                                     s.nb[2], s.flags.data()});
  run_phases(s.mode, s.blocks() * kTsdfBlockVoxels,
             UpdatePhase<DepthT>{p, kernels::tsdf_frame_data<DepthT>(depth, f.color, f.labels),
                                 voxels_of(s), s.flags.data(), sign});
  sync_phases(s.mode);
}

// Element = voxel of the box: reset where its index lies in the box.
struct ClearBoxPhase {
  Voxels vx;
  kernels::TsdfIndexBox box;
  PK_HD void operator()(std::int64_t i) const {
    const std::int64_t blk = i / kTsdfBlockVoxels;
    const int l = static_cast<int>(i % kTsdfBlockVoxels);
    const int ix =
        static_cast<int>(blk / (static_cast<std::int64_t>(vx.nb1) * vx.nb2)) * 8 + (l >> 6);
    const int iy = static_cast<int>((blk / vx.nb2) % vx.nb1) * 8 + ((l >> 3) & 7);
    const int iz = static_cast<int>(blk % vx.nb2) * 8 + (l & 7);
    if (!kernels::tsdf_voxel_in_box(ix, iy, iz, box)) return;
    vx.tsdf[i] = kernels::TsdfVoxel{0.0f, 0.0f};
    if (vx.color) vx.color[i] = kernels::TsdfColor{0.0f, 0.0f, 0.0f};
    if (vx.label) vx.label[i] = kernels::TsdfLabel{0, 0};
  }
};

// Element = pixel: one ray (cpu::tsdf_raycast's loop body).
struct RaycastPhase {
  kernels::TsdfGridParams g;
  kernels::TsdfDenseAccessor acc;
  const kernels::TsdfColor* vc;
  const kernels::TsdfLabel* vl;
  RayPose pose;
  float fx, fy, cx, cy, min_depth, max_depth;
  int cols;
  float* dp;
  float* np;
  std::uint8_t* cp;
  std::uint16_t* lp;
  PK_HD void operator()(std::int64_t i) const {
    const int v = static_cast<int>(i / cols), u = static_cast<int>(i % cols);
    dp[i] = 0.0f;
    np[3 * i] = np[3 * i + 1] = np[3 * i + 2] = 0.0f;
    if (cp) cp[3 * i] = cp[3 * i + 1] = cp[3 * i + 2] = 0;
    if (lp) lp[i] = 0;
    const float rc[3] = {(static_cast<float>(u) - cx) / fx, (static_cast<float>(v) - cy) / fy,
                         1.0f};
    const float len = sqrtf(rc[0] * rc[0] + rc[1] * rc[1] + 1.0f);
    float d[3];
    for (int a = 0; a < 3; ++a)
      d[a] = (pose.r[3 * a] * rc[0] + pose.r[3 * a + 1] * rc[1] + pose.r[3 * a + 2]) / len;
    kernels::TsdfHit hit;
    float t0 = min_depth * len, t1 = max_depth * len;
    if (!kernels::tsdf_clip_ray(pose.t, d, pose.lo, pose.hi, &t0, &t1) ||
        !kernels::tsdf_cast_ray(g, acc, pose.t, d, t0, t1, &hit))
      return;
    dp[i] = hit.t / len;
    for (int a = 0; a < 3; ++a) np[3 * i + a] = hit.n[a];
    const std::int64_t vi = acc.index(hit.voxel[0], hit.voxel[1], hit.voxel[2]);
    if (vi < 0) return;
    if (cp) {
      const float c3[3] = {vc[vi].r, vc[vi].g, vc[vi].b};
      for (int a = 0; a < 3; ++a)
        cp[3 * i + a] = static_cast<std::uint8_t>(fminf(255.0f, fmaxf(0.0f, c3[a] + 0.5f)));
    }
    if (lp) lp[i] = vl[vi].label;
  }
};

}  // namespace

void tsdf_update(TsdfCudaStore& s, const kernels::TsdfFrameParams& p, const TsdfFrame& f,
                 int sign) {
  const PhaseDevice scope(s.mode, s.device);
  if (!f.depth.u16.empty())
    update(s, p, f, f.depth.u16, sign);
  else
    update(s, p, f, f.depth.f32, sign);
}

void tsdf_reset(TsdfCudaStore& s) {
  const PhaseDevice scope(s.mode, s.device);
  s.tsdf.zero();
  if (s.with_color) s.color.zero();
  if (s.with_labels) s.label.zero();
}

void tsdf_clear_box(TsdfCudaStore& s, const kernels::TsdfIndexBox& box) {
  const PhaseDevice scope(s.mode, s.device);
  run_phases(s.mode, s.blocks() * kTsdfBlockVoxels, ClearBoxPhase{voxels_of(s), box});
  sync_phases(s.mode);
}

void tsdf_download(const TsdfCudaStore& s, kernels::TsdfVoxel* tsdf, kernels::TsdfColor* color,
                   kernels::TsdfLabel* label) {
  const PhaseDevice scope(s.mode, s.device);
  s.tsdf.copy_to_host(tsdf, s.tsdf.size());
  if (s.with_color && color) s.color.copy_to_host(color, s.color.size());
  if (s.with_labels && label) s.label.copy_to_host(label, s.label.size());
}

void tsdf_upload(TsdfCudaStore& s, const kernels::TsdfVoxel* tsdf, const kernels::TsdfColor* color,
                 const kernels::TsdfLabel* label) {
  const PhaseDevice scope(s.mode, s.device);
  s.tsdf.copy_from_host(tsdf, s.tsdf.size());
  if (s.with_color && color) s.color.copy_from_host(color, s.color.size());
  if (s.with_labels && label) s.label.copy_from_host(label, s.label.size());
}

TsdfRendering tsdf_raycast(const TsdfCudaStore& s, const kernels::TsdfGridParams& g,
                           const CameraIntrinsics& K, const float r_wc[9], const float t_wc[3],
                           int rows, int cols, float min_depth, float max_depth) {
  const PhaseDevice scope(s.mode, s.device);
  const Device dev = s.dev();
  const std::size_t n = static_cast<std::size_t>(rows) * cols;
  DeviceBuffer<float> depth(n, dev), normals(n * 3, dev);
  DeviceBuffer<std::uint8_t> colors(s.with_color ? n * 3 : 1, dev);
  DeviceBuffer<std::uint16_t> labels(s.with_labels ? n : 1, dev);
  RaycastPhase ph{};
  ph.g = g;
  ph.acc = kernels::TsdfDenseAccessor{s.tsdf.data(), {0, 0, 0}, {s.nb[0], s.nb[1], s.nb[2]}};
  ph.vc = s.with_color ? s.color.data() : nullptr;
  ph.vl = s.with_labels ? s.label.data() : nullptr;
  ph.fx = static_cast<float>(K.fx);
  ph.fy = static_cast<float>(K.fy);
  ph.cx = static_cast<float>(K.cx);
  ph.cy = static_cast<float>(K.cy);
  ph.min_depth = min_depth;
  ph.max_depth = max_depth;
  ph.cols = cols;
  ph.dp = depth.data();
  ph.np = normals.data();
  ph.cp = s.with_color ? colors.data() : nullptr;
  ph.lp = s.with_labels ? labels.data() : nullptr;
  // the dense box: rays are cast only where it is (as the CPU backend does)
  const int bmin[3] = {0, 0, 0};
  kernels::tsdf_block_box(g, bmin, s.nb, ph.pose.lo, ph.pose.hi);
  for (int i = 0; i < 9; ++i) ph.pose.r[i] = r_wc[i];
  for (int i = 0; i < 3; ++i) ph.pose.t[i] = t_wc[i];
  run_phases(s.mode, static_cast<std::int64_t>(n), ph);
  sync_phases(s.mode);
  TsdfRendering out;
  out.rows = rows;
  out.cols = cols;
  out.depth = depth.to_host();
  out.normals = normals.to_host();
  if (s.with_color) out.colors = colors.to_host();
  if (s.with_labels) out.labels = labels.to_host();
  return out;
}

}  // namespace cuda
}  // namespace pilekit
