// TsdfVolume: validate every argument, convert to float32 kernel parameters, run the backend.
#include "pilekit/tsdf.hpp"

#include <algorithm>
#include <cmath>
#include <new>

#include "api/src/tsdf_cuda_emulated.hpp"
#include "api/src/tsdf_impl.hpp"
#include "api/src/validate.hpp"

namespace pilekit {

using detail::fail;
using detail::str;

namespace detail {

TsdfConfig check_tsdf_config(const TsdfConfig& in, ErrorCode code) {
  TsdfConfig c = in;
  auto bad = [&](const std::string& msg) { fail(code, "config." + msg); };
  if (!(std::isfinite(c.voxel_size) && c.voxel_size >= 1e-5 && c.voxel_size <= 100))
    bad("voxel_size must be in [1e-5, 100] m, got " + str(c.voxel_size));
  if (!(std::isfinite(c.truncation) && c.truncation > 0 && c.truncation <= 1e4))
    bad("truncation must be finite and > 0, got " + str(c.truncation));
  // Each pixel's band is sampled every half block (4 voxels): a band of more than
  // kTsdfMaxTruncationVoxels voxels a side would cost minutes a frame for no use.
  if (c.truncation > kernels::kTsdfMaxTruncationVoxels * c.voxel_size)
    bad("truncation must be at most " + str(kernels::kTsdfMaxTruncationVoxels) +
        " voxel sizes (" + str(kernels::kTsdfMaxTruncationVoxels * c.voxel_size) + " m), got " +
        str(c.truncation));
  if (!(std::isfinite(c.max_weight) && c.max_weight >= 1 && c.max_weight <= 65535))
    bad("max_weight must be in [1, 65535], got " + str(c.max_weight));
  for (int a = 0; a < 3; ++a)
    if (!(std::isfinite(c.origin[a]) && std::fabs(c.origin[a]) <= 1e6))
      bad("origin must be finite with |o| <= 1e6 m");
  if (c.sdf_mode != SdfMode::kAlongRay && c.sdf_mode != SdfMode::kAlongZ)
    bad("sdf_mode is invalid");
  if (c.storage != TsdfStorage::kDense && c.storage != TsdfStorage::kBlockSparse)
    bad("storage is invalid");
  if (!(std::isfinite(c.min_depth) && c.min_depth >= 0))
    bad("min_depth must be finite and >= 0, got " + str(c.min_depth));
  if (!(std::isfinite(c.max_depth) && c.max_depth > c.min_depth && c.max_depth <= 1e4))
    bad("max_depth must be finite, > min_depth and <= 1e4, got " + str(c.max_depth));
  if (!(c.block_stride >= 1 && c.block_stride <= 16))
    bad("block_stride must be in [1, 16], got " + str(c.block_stride));
  if (c.with_labels && !(c.num_labels >= 1 && c.num_labels <= 65536))
    bad("num_labels must be in [1, 65536] with labels, got " + str(c.num_labels));
  if (!c.with_labels) c.num_labels = 0;
  if (c.memory_cap_bytes == 0) bad("memory_cap_bytes must be > 0");
  if (c.storage == TsdfStorage::kDense) {
    double vox = 1;
    for (int a = 0; a < 3; ++a) {
      if (!(c.dims[a] >= 1 && c.dims[a] <= (1 << 20)))
        bad("dims[" + str(a) + "] must be in [1, 2^20], got " + str(c.dims[a]));
      c.dims[a] = (c.dims[a] + 7) / 8 * 8;
      vox *= c.dims[a];
    }
    const double bytes = vox * static_cast<double>(TsdfVolume::bytes_per_voxel(c));
    if (bytes > static_cast<double>(c.memory_cap_bytes))
      fail(ErrorCode::kResourceLimit,  // also for a loaded file: valid, but above the caller's cap
           "config.dims " + str(c.dims[0]) + " x " + str(c.dims[1]) + " x " + str(c.dims[2]) +
               " need " + str(bytes) +
               " bytes, more than config.memory_cap_bytes = " + str(c.memory_cap_bytes));
    for (int a = 0; a < 3; ++a)
      if (std::fabs(c.origin[a]) + c.dims[a] * c.voxel_size > 1e6)
        bad("the dense box must lie within |x| <= 1e6 m");
  }
  return c;
}

// The kernels see the volume in its own frame: world coordinates minus config.origin, taken in
// double on the host (camera translations here, mesh vertices in extract_mesh). In float world
// coordinates, 1e4 m from 0 a voxel centre rounded by up to 0.5 mm, a tenth of a 5 mm voxel (a
// review finding); relative to the origin the rounding is that of the scene's own extent.
kernels::TsdfGridParams tsdf_grid_params(const TsdfConfig& c) {
  kernels::TsdfGridParams g{};
  for (int a = 0; a < 3; ++a) g.origin[a] = 0.0f;
  g.voxel_size = static_cast<float>(c.voxel_size);
  g.inv_voxel = static_cast<float>(1.0 / c.voxel_size);
  g.truncation = static_cast<float>(c.truncation);
  return g;
}

}  // namespace detail

namespace {

void check_camera_pose(const Transform& T, const std::string& name) {
  detail::check_rigid(T, name);
  if (!(T.translation().cwiseAbs().maxCoeff() <= 1e6))
    fail(ErrorCode::kInvalidArgument, name + " translation must satisfy |t| <= 1e6 m");
}

// Validates a frame against the volume; returns the kernel parameters.
kernels::TsdfFrameParams check_frame(const TsdfVolume::Impl& v, const TsdfFrame& f) {
  const TsdfConfig& c = v.config;
  const bool has_u16 = !f.depth.u16.empty(), has_f32 = !f.depth.f32.empty();
  if (has_u16 == has_f32)
    fail(has_u16 ? ErrorCode::kInvalidArgument : ErrorCode::kNullPointer,
         "frame.depth must hold exactly one of a uint16 or a float32 image");
  std::int64_t rows, cols;
  if (has_u16) {
    detail::check_view(f.depth.u16, "frame.depth");
    detail::check_device(f.depth.u16, c.device, "frame.depth");
    if (f.depth.u16.strides[1] != 1)
      fail(ErrorCode::kBadStride, "frame.depth needs strides[1] == 1");
    detail::check_positive(f.depth.depth_scale, "frame.depth.depth_scale");
    if (!(f.depth.depth_scale >= 1e-9 && f.depth.depth_scale <= 1e3))
      fail(ErrorCode::kInvalidArgument, "frame.depth.depth_scale must be in [1e-9, 1e3]");
    rows = f.depth.u16.shape[0];
    cols = f.depth.u16.shape[1];
  } else {
    detail::check_view(f.depth.f32, "frame.depth");
    detail::check_device(f.depth.f32, c.device, "frame.depth");
    if (f.depth.f32.strides[1] != 1)
      fail(ErrorCode::kBadStride, "frame.depth needs strides[1] == 1");
    rows = f.depth.f32.shape[0];
    cols = f.depth.f32.shape[1];
  }
  if (rows > 65535 || cols > 65535)
    fail(ErrorCode::kResourceLimit, "frame.depth is larger than 65535 x 65535");
  if (!f.color.empty()) {
    if (!c.with_color)
      fail(ErrorCode::kInvalidArgument,
           "frame.color given but the volume has no colour (config.with_color = false)");
    detail::check_view(f.color, "frame.color");
    detail::check_device(f.color, c.device, "frame.color");
    if (f.color.shape[0] != rows || f.color.shape[1] != cols || f.color.shape[2] != 3)
      fail(ErrorCode::kShapeMismatch, "frame.color is " + str(f.color.shape[0]) + " x " +
                                          str(f.color.shape[1]) + " x " + str(f.color.shape[2]) +
                                          ", expected " + str(rows) + " x " + str(cols) + " x 3");
  }
  if (!f.labels.empty()) {
    if (!c.with_labels)
      fail(ErrorCode::kInvalidArgument,
           "frame.labels given but the volume has no labels (config.with_labels = false)");
    detail::check_view(f.labels, "frame.labels");
    detail::check_device(f.labels, c.device, "frame.labels");
    detail::check_shape(f.labels, rows, cols, "frame.labels");
    if (f.labels.strides[1] != 1) fail(ErrorCode::kBadStride, "frame.labels needs strides[1] == 1");
    std::uint32_t max_label = 0;
    if (!v.on_gpu()) {
      for (std::int64_t r = 0; r < rows; ++r) {
        const std::uint16_t* row = f.labels.data + r * f.labels.strides[0];
        for (std::int64_t u = 0; u < cols; ++u)
          max_label = std::max<std::uint32_t>(max_label, row[u]);
      }
    } else {
#ifdef PILEKIT_HAS_CUDA
      // (also an emulated CUDA volume's: its phase runs on the host)
      max_label = cuda::tsdf_max_label(*v.gpu, f.labels);
#endif
    }
    if (max_label >= static_cast<std::uint32_t>(c.num_labels))
      fail(ErrorCode::kInvalidArgument, "frame.labels holds label " + str(max_label) +
                                            ", not below config.num_labels = " + str(c.num_labels));
  }
  detail::check_intrinsics(f.intrinsics, "frame.intrinsics");
  for (double k : {f.intrinsics.fx, f.intrinsics.fy})
    if (!(k >= 1e-6 && k <= 1e8))
      fail(ErrorCode::kInvalidArgument, "frame.intrinsics.fx/fy must be in [1e-6, 1e8]");
  for (double k : {f.intrinsics.cx, f.intrinsics.cy})
    if (!(std::fabs(k) <= 1e8))
      fail(ErrorCode::kInvalidArgument, "frame.intrinsics.cx/cy must satisfy |c| <= 1e8");
  check_camera_pose(f.T_W_C, "frame.T_W_C");

  kernels::TsdfFrameParams p{};
  p.fx = static_cast<float>(f.intrinsics.fx);
  p.fy = static_cast<float>(f.intrinsics.fy);
  p.cx = static_cast<float>(f.intrinsics.cx);
  p.cy = static_cast<float>(f.intrinsics.cy);
  p.depth_scale = static_cast<float>(f.depth.depth_scale);
  const Eigen::Matrix3d R = f.T_W_C.linear();
  // the camera in the volume's own frame (see tsdf_grid_params)
  const Eigen::Vector3d t = f.T_W_C.translation() - c.origin;
  const Eigen::Matrix3d Rt = R.transpose();
  const Eigen::Vector3d tc = -(Rt * t);
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) {
      p.r_wc[3 * i + j] = static_cast<float>(R(i, j));
      p.r_cw[3 * i + j] = static_cast<float>(Rt(i, j));
    }
    p.t_wc[i] = static_cast<float>(t[i]);
    p.t_cw[i] = static_cast<float>(tc[i]);
    p.origin[i] = 0.0f;
  }
  p.rows = static_cast<int>(rows);
  p.cols = static_cast<int>(cols);
  p.voxel_size = static_cast<float>(c.voxel_size);
  p.inv_voxel = static_cast<float>(1.0 / c.voxel_size);
  p.inv_block = static_cast<float>(1.0 / (8.0 * c.voxel_size));
  p.truncation = static_cast<float>(c.truncation);
  p.inv_truncation = static_cast<float>(1.0 / c.truncation);
  p.max_weight = static_cast<float>(c.max_weight);
  p.min_depth = static_cast<float>(c.min_depth);
  p.max_depth = static_cast<float>(c.max_depth);
  p.along_ray = c.sdf_mode == SdfMode::kAlongRay ? 1 : 0;
  p.block_stride = c.block_stride;
  return p;
}

}  // namespace

std::size_t detail::tsdf_sparse_bytes(const TsdfVolume::Impl& v, std::size_t blocks) {
  const std::size_t chunk = v.store.chunk_blocks();
  const std::size_t cap_blocks = (blocks + chunk - 1) / chunk * chunk;
  return cap_blocks * kernels::kTsdfBlockVoxels * TsdfVolume::bytes_per_voxel(v.config);
}

TsdfVolume::TsdfVolume(const TsdfConfig& config) {
  const TsdfConfig c = detail::check_tsdf_config(config);
  // Before the availability check, so that the refusal does not depend on the machine (as the
  // occupancy map's).
  if (c.device.is_cuda() && built_with_cuda() && c.storage != TsdfStorage::kDense)
    fail(ErrorCode::kUnsupported,
         "config.storage: block-sparse TSDF volumes have no CUDA backend; use "
         "TsdfStorage::kDense on config.device = " +
             c.device.str());
  detail::check_device_usable(Op::kTsdfIntegrate, c.device, "config.device");
  auto impl = std::make_unique<Impl>();
  impl->config = c;
  const int nb[3] = {c.dims[0] / 8, c.dims[1] / 8, c.dims[2] / 8};
  try {
    if (c.device.is_cuda()) {
#ifdef PILEKIT_HAS_CUDA
      impl->gpu = std::make_unique<cuda::TsdfCudaStore>();
      cuda::tsdf_init(*impl->gpu, c.device.index(), nb, c.with_color, c.with_labels);
#endif
      const int none[3] = {0, 0, 0};
      impl->store.init(false, none, c.with_color, c.with_labels);
    } else {
      impl->store.init(c.storage == TsdfStorage::kDense, nb, c.with_color, c.with_labels);
    }
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory, "allocating the dense TSDF volume failed");
  }
  impl_ = std::move(impl);
}

TsdfVolume::TsdfVolume(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

TsdfVolume detail::tsdf_volume_cuda_emulated(const TsdfConfig& config, bool reverse) {
#ifndef PILEKIT_HAS_CUDA
  (void)config;
  (void)reverse;
  fail(ErrorCode::kUnsupported, "tsdf_volume_cuda_emulated: pilekit was built without CUDA");
#else
  TsdfConfig cpu_config = config;
  cpu_config.device = Device::cpu();
  const TsdfConfig c = detail::check_tsdf_config(cpu_config);
  if (c.storage != TsdfStorage::kDense)
    fail(ErrorCode::kUnsupported, "config.storage: emulated CUDA volumes are dense");
  auto impl = std::make_unique<TsdfVolume::Impl>();
  impl->config = c;
  const int nb[3] = {c.dims[0] / 8, c.dims[1] / 8, c.dims[2] / 8};
  impl->gpu = std::make_unique<cuda::TsdfCudaStore>();
  impl->gpu->mode.emulate = true;
  impl->gpu->mode.reverse = reverse;
  cuda::tsdf_init(*impl->gpu, 0, nb, c.with_color, c.with_labels);
  const int none[3] = {0, 0, 0};
  impl->store.init(false, none, c.with_color, c.with_labels);
  return TsdfVolume(std::move(impl));
#endif
}
TsdfVolume::~TsdfVolume() = default;
TsdfVolume::TsdfVolume(TsdfVolume&&) noexcept = default;
TsdfVolume& TsdfVolume::operator=(TsdfVolume&&) noexcept = default;

std::size_t TsdfVolume::bytes_per_voxel(const TsdfConfig& c) {
  return sizeof(kernels::TsdfVoxel) + (c.with_color ? sizeof(kernels::TsdfColor) : 0) +
         (c.with_labels ? sizeof(kernels::TsdfLabel) : 0);
}
std::size_t TsdfVolume::bytes_per_voxel() const {
  detail::check_tsdf_live(impl_.get());
  return bytes_per_voxel(impl_->config);
}
const TsdfConfig& TsdfVolume::config() const {
  detail::check_tsdf_live(impl_.get());
  return impl_->config;
}
std::size_t TsdfVolume::memory_bytes() const {
  detail::check_tsdf_live(impl_.get());
#ifdef PILEKIT_HAS_CUDA
  if (impl_->gpu)
    return static_cast<std::size_t>(impl_->gpu->blocks()) * kernels::kTsdfBlockVoxels *
           bytes_per_voxel();
#endif
  return impl_->store.capacity_blocks() * kernels::kTsdfBlockVoxels * bytes_per_voxel();
}
std::int64_t TsdfVolume::block_count() const {
  detail::check_tsdf_live(impl_.get());
#ifdef PILEKIT_HAS_CUDA
  if (impl_->gpu) return impl_->gpu->blocks();
#endif
  return impl_->store.block_count();
}

namespace {
void integrate_impl(TsdfVolume::Impl& v, const TsdfFrame& frame, int sign) {
  const kernels::TsdfFrameParams p = check_frame(v, frame);
#ifdef PILEKIT_HAS_CUDA
  if (v.gpu) {
    v.device_changed();
    cuda::tsdf_update(*v.gpu, p, frame, sign);
    return;
  }
#endif
  std::vector<std::uint64_t> keys;
  std::vector<std::int64_t> ids;
  std::int64_t missing = 0;
  try {  // nothing has changed yet
    keys = cpu::tsdf_touched_blocks(v.store, p, frame);
    missing = cpu::tsdf_find_blocks(v.store, keys, ids);
  } catch (const std::bad_alloc&) {
    fail(ErrorCode::kOutOfMemory,
         "listing the frame's TSDF blocks ran out of memory; the volume is unchanged");
  }
  const cpu::TsdfStoreMark mark = cpu::tsdf_mark(v.store);
  if (sign > 0 && !v.store.dense) {
    if (missing > 0) {
      const std::size_t total = static_cast<std::size_t>(v.store.block_count() + missing);
      const std::size_t need = detail::tsdf_sparse_bytes(v, total);
      if (need > v.config.memory_cap_bytes || total > (std::size_t{1} << 31) - 1)
        fail(ErrorCode::kResourceLimit,
             "integrate would grow the sparse volume to " + str(total) + " blocks (" + str(need) +
                 " bytes), more than config.memory_cap_bytes = " + str(v.config.memory_cap_bytes) +
                 "; the volume is unchanged");
      try {
        cpu::tsdf_allocate(v.store, keys, ids, missing);
      } catch (const std::bad_alloc&) {
        fail(ErrorCode::kOutOfMemory, "allocating TSDF blocks failed");
      }
    }
  }
  try {
    cpu::tsdf_update(v.store, p, frame, ids, sign);
  } catch (const std::bad_alloc&) {  // before any voxel is written (its lists and images)
    if (!v.store.dense) cpu::tsdf_give_back(v.store, mark);  // the frame's new blocks go
    fail(ErrorCode::kOutOfMemory, "integrate ran out of memory; the volume is unchanged");
  }
}
}  // namespace

void TsdfVolume::integrate(const TsdfFrame& frame) {
  detail::check_tsdf_live(impl_.get());
  integrate_impl(*impl_, frame, 1);
}
void TsdfVolume::deintegrate(const TsdfFrame& frame) {
  detail::check_tsdf_live(impl_.get());
  integrate_impl(*impl_, frame, -1);
}

void TsdfVolume::reset() {
  detail::check_tsdf_live(impl_.get());
  const TsdfConfig& c = impl_->config;
#ifdef PILEKIT_HAS_CUDA
  if (impl_->gpu) {
    impl_->device_changed();
    return cuda::tsdf_reset(*impl_->gpu);
  }
#endif
  if (c.storage == TsdfStorage::kDense) {
    const std::int64_t n = impl_->store.block_count();
    for (std::int64_t id = 0; id < n; ++id) {
      kernels::TsdfBlockRef r = impl_->store.ref(id);
      std::fill(r.tsdf, r.tsdf + kernels::kTsdfBlockVoxels, kernels::TsdfVoxel{0, 0});
      if (r.color)
        std::fill(r.color, r.color + kernels::kTsdfBlockVoxels, kernels::TsdfColor{0, 0, 0});
      if (r.label)
        std::fill(r.label, r.label + kernels::kTsdfBlockVoxels, kernels::TsdfLabel{0, 0});
    }
  } else {
    const int nb[3] = {0, 0, 0};
    impl_->store.init(false, nb, c.with_color, c.with_labels);
  }
}

void TsdfVolume::clear_box(const Eigen::Vector3d& lo, const Eigen::Vector3d& hi) {
  detail::check_tsdf_live(impl_.get());
  for (int a = 0; a < 3; ++a) {
    if (!std::isfinite(lo[a]) || !std::isfinite(hi[a]))
      fail(ErrorCode::kInvalidArgument, "clear_box: lo and hi must be finite");
    if (!(lo[a] <= hi[a])) fail(ErrorCode::kInvalidArgument, "clear_box: need lo <= hi per axis");
  }
  // The box as inclusive voxel index ranges, in double: voxel i's centre is o + (i + 0.5) s
  // (the config's origin and voxel size), and the ranges hold exactly the centres c with
  // lo <= c <= hi (the first estimate is moved until the boundary tests hold). The kernels then
  // compare integers, with no float rounding of the centres (which at origins far from 0 moved
  // a face by up to a voxel).
  const TsdfConfig& c = impl_->config;
  constexpr double kLimit = 1 << 30;  // beyond every block a volume can hold
  kernels::TsdfIndexBox box;
  for (int a = 0; a < 3; ++a) {
    const double o = c.origin[a], s = c.voxel_size;
    auto centre = [&](double i) { return o + (i + 0.5) * s; };
    double il = std::ceil((lo[a] - o) / s - 0.5), ih = std::floor((hi[a] - o) / s - 0.5);
    if (il > -kLimit && il < kLimit)
      for (int k = 0; k < 4; ++k) {
        if (centre(il - 1) >= lo[a])
          il -= 1;
        else if (centre(il) < lo[a])
          il += 1;
        else
          break;
      }
    if (ih > -kLimit && ih < kLimit)
      for (int k = 0; k < 4; ++k) {
        if (centre(ih + 1) <= hi[a])
          ih += 1;
        else if (centre(ih) > hi[a])
          ih -= 1;
        else
          break;
      }
    if (!(il <= ih)) return;  // no voxel centre in the box (this also catches NaN: none here)
    // both ends clamped (a box wholly beyond one side becomes [2^30, 2^30] or [-2^30, -2^30],
    // which holds no voxel; a range outside int would be undefined as a cast)
    box.lo[a] = static_cast<int>(std::clamp(il, -kLimit, kLimit));
    box.hi[a] = static_cast<int>(std::clamp(ih, -kLimit, kLimit));
  }
#ifdef PILEKIT_HAS_CUDA
  if (impl_->gpu) {
    impl_->device_changed();
    return cuda::tsdf_clear_box(*impl_->gpu, box);
  }
#endif
  cpu::tsdf_clear_box(impl_->store, box);
}

bool TsdfVolume::voxel(const Eigen::Vector3i& i, TsdfVoxelValue* out) const {
  detail::check_tsdf_live(impl_.get());
  if (out == nullptr) fail(ErrorCode::kNullPointer, "voxel: out is null");
  const int bx = i[0] >> 3, by = i[1] >> 3, bz = i[2] >> 3;
  const cpu::TsdfStore& s = impl_->host();
  const std::int64_t id = s.find(bx, by, bz);
  if (id < 0) return false;
  const int l = ((i[0] & 7) << 6) | ((i[1] & 7) << 3) | (i[2] & 7);
  const kernels::TsdfVoxel& v = s.tsdf.block(static_cast<std::size_t>(id))[l];
  TsdfVoxelValue r;
  r.tsdf = v.tsdf;
  r.weight = v.weight;
  if (s.with_color) {
    const kernels::TsdfColor& c = s.color.block(static_cast<std::size_t>(id))[l];
    r.r = c.r;
    r.g = c.g;
    r.b = c.b;
  }
  if (s.with_labels) {
    const kernels::TsdfLabel& lb = s.label.block(static_cast<std::size_t>(id))[l];
    r.label = lb.label;
    r.confidence = lb.confidence;
  }
  *out = r;
  return true;
}

TsdfMesh TsdfVolume::extract_mesh() const {
  detail::check_tsdf_live(impl_.get());
  // the vertices from the volume's own frame to the world, in double (one rounding to float)
  const Eigen::Vector3d& o = impl_->config.origin;
  const double world_origin[3] = {o[0], o[1], o[2]};
  return detail::out_of_memory_as_error("extract_mesh", [&] {
    return cpu::tsdf_extract_mesh(impl_->host(), detail::tsdf_grid_params(impl_->config),
                                  world_origin);
  });
}

// 2^26 pixels (e.g. 8192 x 8192): about 1.3 GB of output images, refused beyond.
constexpr std::int64_t kMaxRaycastPixels = std::int64_t{1} << 26;

TsdfRendering TsdfVolume::raycast(const CameraIntrinsics& K, const Transform& T_W_C, int rows,
                                  int cols, double min_depth, double max_depth) const {
  detail::check_tsdf_live(impl_.get());
  detail::check_intrinsics(K, "intrinsics");
  check_camera_pose(T_W_C, "T_W_C");
  if (rows < 1 || cols < 1 || rows > 65535 || cols > 65535)
    fail(ErrorCode::kInvalidArgument, "rows and cols must be in [1, 65535]");
  if (static_cast<std::int64_t>(rows) * cols > kMaxRaycastPixels)
    fail(ErrorCode::kResourceLimit, "rows x cols = " + str(rows) + " x " + str(cols) +
                                        " exceeds the ray-cast limit of 2^26 pixels");
  if (!(std::isfinite(min_depth) && min_depth >= 0 && std::isfinite(max_depth) &&
        max_depth > min_depth && max_depth <= 1e4))
    fail(ErrorCode::kInvalidArgument, "need 0 <= min_depth < max_depth <= 1e4");
  float r[9], t[3];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) r[3 * i + j] = static_cast<float>(T_W_C.linear()(i, j));
    // the camera in the volume's own frame (see tsdf_grid_params)
    t[i] = static_cast<float>(T_W_C.translation()[i] - impl_->config.origin[i]);
  }
  return detail::out_of_memory_as_error("raycast", [&] {
#ifdef PILEKIT_HAS_CUDA
    if (impl_->gpu)
      return cuda::tsdf_raycast(*impl_->gpu, detail::tsdf_grid_params(impl_->config), K, r, t, rows,
                                cols, static_cast<float>(min_depth), static_cast<float>(max_depth));
#endif
    return cpu::tsdf_raycast(impl_->store, detail::tsdf_grid_params(impl_->config), K, r, t, rows,
                             cols, static_cast<float>(min_depth), static_cast<float>(max_depth));
  });
}

}  // namespace pilekit
