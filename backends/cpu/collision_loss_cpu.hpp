#pragma once
// CPU backend of the differentiable voxelization and the collision loss.

#include <atomic>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <new>
#include <vector>

#include "kernels/collision_loss.hpp"

namespace pilekit {
namespace cpu {

/// Allocator of cache-line (64-byte) aligned arrays: the workspace's vector passes read and
/// write whole vectors from the start of each array (or of an object's points), which then split
/// no line when the start is a multiple of the vector width (always for the workspace's lists;
/// for the scene's points when an object starts on a line).
template <class T>
struct LineAllocator {
  using value_type = T;
  LineAllocator() = default;
  template <class U>
  LineAllocator(const LineAllocator<U>&) noexcept {}
  T* allocate(std::size_t n) {
    return static_cast<T*>(::operator new(n * sizeof(T), std::align_val_t(64)));
  }
  void deallocate(T* p, std::size_t) noexcept { ::operator delete(p, std::align_val_t(64)); }
  template <class U>
  bool operator==(const LineAllocator<U>&) const noexcept {
    return true;
  }
  template <class U>
  bool operator!=(const LineAllocator<U>&) const noexcept {
    return false;
  }
};
template <class T>
using LineVector = std::vector<T, LineAllocator<T>>;

/// A scene prepared (validated, weights formed, points packed) by api/src/pose_refinement.cpp.
struct CollisionScene {
  int N = 0;
  kernels::VoxelizeMode mode;
  bool batch_sum = false;
  // model frame: x, y and z of all objects' points, object after object
  LineVector<float> px, py, pz;
  LineVector<float> hom;              // the same points as (1, x, y, z), 4 floats per point
  std::vector<std::int32_t> offsets;  // N + 1
  LineVector<float> w_in, w_surf;       // per point
  // the same as (w_in, w_surf) pairs, each pair's 8 bytes as one double (finish_object)
  LineVector<double> w_pair;
  std::vector<float> radius;            // max |x_M| per object (bounding sphere about the origin)
  std::vector<kernels::VoxGrid> grids;  // per object, in the scene frame (below)
  // The scene frame: world coordinates minus `shift` (the first object's grid origin), formed in
  // double before the cast to float, for the grid origins here and the translations of every
  // evaluation; a pile 10 km from the world's 0 computes as one near it.
  double shift[3] = {0.0, 0.0, 0.0};
  std::vector<const float*> self, other, free;  // contiguous n^3 host grids; other/free nullable
  std::vector<double> self_sum;                 // sum(self) per object (den-)
  // culling blocks: runs of kCullBlock consecutive points of one object, with their model-frame
  // bounding box as centre c, half extent e and |c| + e per axis (double; arrays with slack);
  // object n's blocks are [block_offsets[n], block_offsets[n+1])
  static constexpr int kCullBlock = 32;
  std::vector<std::int32_t> block_offsets;
  LineVector<double> block_c[3], block_e[3], block_m[3];
};

/// Sizes `hom` and the culling blocks of a scene whose offsets and points are sized.
void layout_scene(CollisionScene& s);
/// Fills object n's `hom` and `w_pair` (unless `packed`: pack_points_contiguous and
/// sdf_weights_contiguous wrote them) and its culling blocks, after layout_scene and once its
/// points are set; objects may be finished in parallel.
void finish_object(CollisionScene& s, int n, bool packed = false);

// Vector loops of the scene packing (backends/cpu/collision_scene_cpu.cpp), each with the same
// results, bit for bit, as the scalar loop it stands for:
/// The index of the first of n contiguous floats that is inf or NaN, or -1.
std::int64_t first_non_finite(const float* p, std::int64_t n);
/// The sum in double of n contiguous floats as 16 interleaved partial sums (float i goes to
/// partial i % 16, the last n % 16 to partial 0), then the partials added in order.
double sum_in_16(const float* p, std::int64_t n);
/// The index of the first of n contiguous floats outside [0, 1] (NaN included), or -1.
std::int64_t first_outside_unit(const float* p, std::int64_t n);
/// sum_in_16, and in *in_unit whether every value lies in [0, 1] (NaN does not).
double sum_in_16_unit(const float* p, std::int64_t n, bool* in_unit);
/// max(0, max_i (sdf_i + offset)) of n contiguous finite values.
float max_clamped_sdf(const float* sdf, std::int64_t n, float offset);
/// kernels::sdf_weights of n contiguous values into w_in and w_surf, and their pairs into w_pair
/// (CollisionScene::w_pair's layout).
void sdf_weights_contiguous(const float* sdf, std::int64_t n, float offset, float max_in,
                            float* w_in, float* w_surf, double* w_pair);
/// n contiguous (x, y, z) points into px, py, pz and hom (1, x, y, z); returns the largest
/// (x^2 + y^2) + z^2 in double.
double pack_points_contiguous(const float* xyz, std::int64_t n, float* px, float* py, float* pz,
                              float* hom);

/// Scratch memory reused across evaluations (refinement iterations). Not thread-safe.
/// Per target grid: the continuous indices of the points scattered, the list of touched voxels
/// with the values the backward pass needs, and the grid's own gradient accumulators. The dense
/// per-voxel arrays (two arg-min grids and bit masks) are only needed while one grid is
/// voxelized, so they live in a few scratch sets shared by the grid tasks (one per concurrent
/// task), which keeps them in cache across grids and calls.
class CollisionWorkspace {
 public:
  void prepare(const CollisionScene& s);
  struct Grid {
    LineVector<float> lsx, lsy, lsz;  // this object's points in grid index space
    // the AVX2 backward pass's rows per own point: index space x, y, z, model frame x, y, z,
    // 2 unused
    LineVector<float> rows;
    LineVector<float> lox, loy, loz;  // other objects' points that can matter
    LineVector<std::int32_t> oid;     // their global point index
    LineVector<std::int32_t> oslot;   // their accumulator slot (index into reach + 1)
    LineVector<std::int32_t> reach;   // other objects whose points were scattered
    // touched voxels (arg-min point of this object), in increasing voxel order, and per-voxel
    // values
    std::int32_t count = 0;
    LineVector<std::int32_t> vq, vqo;
    LineVector<float> vc[3];  // voxel coordinates
    LineVector<float> occ, win, wsurf, noentry, selfv, dist;
    LineVector<float> tmpf[9];  // scratch of the SIMD passes
    LineVector<std::int32_t> tmpi;
    std::vector<double> acc;  // (1 + reach) x 12: dL/dt (3), dL/dR (9, row-major); slot 0 = self
    kernels::LossSums sums;
  };
  /// Dense per-voxel arrays of one grid task, kept "empty" between uses (only the rows touched
  /// are reset).
  struct Scratch {
    std::atomic<bool> busy{false};
    int n = 0;           // grid size the arrays are laid out for
    bool dirty = false;  // a use stopped half-way: reinitialise
    // arg-min keys of the n^3 voxels, x slabs padded (collision_detail::key_slab; + slack):
    // squared distance (voxels^2) bits << 32 | local point index (64-byte aligned, and the pad is
    // whole cache lines: a window row's span starts at a multiple of 2 keys, 4 for the dense
    // variant, from its row's start, so for n a multiple of 8 the spans split cache lines less
    // often; see ScatterPoints)
    LineVector<std::uint64_t> key_self, key_other;
    // bit masks, one bit per voxel, (n * n) rows of `words` 32-bit words (z fastest)
    int words = 0;
    LineVector<std::uint32_t> centre_self, touch, inside, need, tmp;
    std::vector<std::uint64_t> block_pass;  // BlocksReach's bits for one other object
    // per-point scratch of the scatter (the other objects' scatter's arrays stay there until
    // their keys are emptied: UnscatterPoints)
    LineVector<std::int32_t> scatter_tmp;
    Grid work;  // a grid task's lists and points, when they are not kept (per-object mean)
  };
  /// A free scratch set laid out for grid size n (never blocks: there are as many sets as grids).
  Scratch& acquire(int n);
  void release(Scratch& s) { s.busy.store(false, std::memory_order_release); }

  std::vector<Grid> grids;
  std::vector<std::unique_ptr<Scratch>> scratch;
  // the grid tasks' order (longest first) and each grid task's time in the last call
  std::vector<int> order;
  std::vector<double> task_seconds;
  // false (tests only): every culling block passes the block test, so the other objects' points
  // are culled point by point only; the points kept, and so the results, must be the same
  bool block_culling = true;
};

/// Loss at `poses` (N x 7: qx qy qz qw tx ty tz). When `grad` is not null, writes dL/dpose
/// (N x 7). `sums` (N) receives each object's loss sums.
double collision_loss(const CollisionScene& s, const double* poses, double* grad,
                      kernels::LossSums* sums, CollisionWorkspace& ws);

/// voxelize_points on host memory (contiguous n^3 outputs; surface/inside may be null).
void voxelize(const float* points, std::int64_t ps, std::int64_t n, const float* w_in,
              const float* w_surf, const kernels::VoxGrid& g, kernels::VoxelizeMode mode,
              float* grid, float* surface, float* inside);
/// Backward: gradients (contiguous n^3, each may be null) to dL/dpoints (n x 3, stride gs).
void voxelize_backward(const float* points, std::int64_t ps, std::int64_t n, const float* w_in,
                       const float* w_surf, const kernels::VoxGrid& g, kernels::VoxelizeMode mode,
                       const float* g_grid, const float* g_surface, const float* g_inside,
                       float* grad, std::int64_t gs);

}  // namespace cpu
}  // namespace pilekit
